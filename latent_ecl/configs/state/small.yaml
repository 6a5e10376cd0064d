# small: one GPU, hours. CDL's network sizes at a larger learning rate than the paper's, one update
# per env step, 100K env steps.
steps: 100000
device: auto
log_every: 2000
ckpt_every: 20000
dynamics:
  feature_dims: [64, 64]
  head_dims: [64, 64]
  lr: 3.0e-4
  batch_size: 64
  pred_steps: 2
  updates_per_step: 1.0
mask:
  ema: 0.995
  every: 10
  batch: 64
  sco_warmup: 5000
pipeline:
  num_envs: 8
  init_random_steps: 5000
  step1_steps: 60000
  step2_steps: 20000
