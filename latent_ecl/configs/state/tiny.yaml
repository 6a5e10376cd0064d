# tiny: tests and a first look (about a minute on Chemical on one core). Small extractors and
# planner, short stages; graphs are not expected to be recovered at this budget.
steps: 3000
threads: 1
log_every: 500
ckpt_every: 1000
dynamics:
  feature_dims: [16]
  head_dims: [32]
  lr: 1.0e-3
  batch_size: 64
  pred_steps: 2
  updates_per_step: 0.5
mask:
  ema: 0.9
  every: 5
  batch: 64
  sco_warmup: 200
  cit_every: 400
  cit_samples: 2000
reward:
  hidden: [32]
planner:
  candidates: 32
  iterations: 3
  top: 8
  horizon: 2
pipeline:
  num_envs: 4
  init_random_steps: 500
  step1_steps: 2000
  step2_steps: 500
