# Physical (the paper's CMI threshold 0.01; CEM 128 candidates x 10 iterations).
# sco_l1 = the CMI threshold (a threshold in nats under sco's score-function gradient, masks/sco.py).
common:
  mask: {threshold: 0.01, sco_l1: 0.01}
  planner: {candidates: 128, iterations: 10, top: 32, horizon: 3}
# cpu: nearly every Physical edge is a rare event (envs/physical.py `edge_information`), so the
# model needs more updates than Chemical's: measured F1 vs true_graph 0.165 at 10K steps / 2.5K
# updates, 0.47 at 20K / 10K (the ceiling at threshold 0.01 is 0.53; README).
cpu:
  steps: 20000
  dynamics: {updates_per_step: 0.5}
  pipeline: {step1_steps: 16000}
