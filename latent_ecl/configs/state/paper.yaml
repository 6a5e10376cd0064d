# Paper scale (CDL/ECL settings; one GPU): CDL's network sizes, lr 1e-4, batch 64, one update per
# env step, 10k random steps, CMI every 10 updates with EMA 0.999.
steps: 500000
log_every: 5000
ckpt_every: 50000
dynamics:
  feature_dims: [64, 64]
  head_dims: [64, 64]
  lr: 1.0e-4
  batch_size: 64
  pred_steps: 2
  updates_per_step: 1.0
mask:
  ema: 0.999
  every: 10
  batch: 64
  sco_warmup: 10000
pipeline:
  num_envs: 8
  init_random_steps: 10000
  step1_steps: 300000
  step2_steps: 100000
planner:
  candidates: 64
  iterations: 5
