# Manipulation (the paper's CMI threshold 0.002; CEM 128 candidates x 10 iterations).
# sco_l1 = the CMI threshold (a threshold in nats under sco's score-function gradient, masks/sco.py).
common:
  mask: {threshold: 0.002, sco_l1: 0.002}
  planner: {candidates: 128, iterations: 10, top: 32, horizon: 3}
  pipeline: {num_envs: 4}
