# CPU preset (2 cores): graph recovery on Chemical/Physical within minutes.
steps: 10000
# one torch thread: on a shared 2-core machine two threads contend badly (measured 1.6x slower
# per update under load); on an idle machine threads=2 speeds the model update up
threads: 1
log_every: 1000
ckpt_every: 5000
dynamics:
  feature_dims: [32, 64]
  head_dims: [64]
  lr: 1.0e-3
  batch_size: 128
  pred_steps: 2
  updates_per_step: 0.25
mask:
  ema: 0.99
  every: 10
  batch: 128
  sco_warmup: 300
  sco_lr: 0.05
  cit_every: 500
  cit_samples: 10000
pipeline:
  num_envs: 8
  init_random_steps: 2000
  step1_steps: 7000
  step2_steps: 2000
