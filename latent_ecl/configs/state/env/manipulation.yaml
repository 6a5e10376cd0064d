# Manipulation (SPEC §6.2: CMI 0.002, lambda_M 0.001; CEM 128 candidates x 10 iterations).
common:
  mask: {threshold: 0.002, sco_l1: 0.001}
  planner: {candidates: 128, iterations: 10, top: 32, horizon: 3}
  pipeline: {num_envs: 4}
