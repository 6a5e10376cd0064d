# Physical (SPEC §6.2: CMI 0.01, lambda_M 0.02; CEM 128 candidates x 10 iterations).
common:
  mask: {threshold: 0.01, sco_l1: 0.02}
  planner: {candidates: 128, iterations: 10, top: 32, horizon: 3}
