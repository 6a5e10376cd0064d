# CPU preset (2 cores): graph recovery on Chemical/Physical within minutes.
steps: 12000
log_every: 1000
ckpt_every: 5000
model:
  feature_dims: [32, 64]
  head_dims: [64]
  lr: 1.0e-3
  batch_size: 128
  pred_steps: 2
  updates_per_step: 0.25
mask:
  ema: 0.99
  every: 10
  batch: 256
pipeline:
  num_envs: 8
  init_random_steps: 2000
  step1_steps: 9000
  step2_steps: 2000
