# Chemical (the paper's CMI threshold 0.02; CEM 64 candidates x 5 iterations).
# sco_l1: the paper's lambda_M 0.002 is for REG's straight-through gradient. Our sco uses the
# score-function gradient, under which lambda_M is a threshold in nats on the loss an edge saves
# (see masks/sco.py), so it takes the CMI threshold's value.
common:
  mask: {threshold: 0.02, sco_l1: 0.02}
  planner: {candidates: 64, iterations: 5, top: 32, horizon: 3}
