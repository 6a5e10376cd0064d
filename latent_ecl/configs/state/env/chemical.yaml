# Chemical (SPEC §6.2 thresholds: CMI 0.02, lambda_M 0.002; CEM 64 candidates x 5 iterations).
common:
  mask: {threshold: 0.02, sco_l1: 0.002}
  planner: {candidates: 64, iterations: 5, top: 32, horizon: 3}
