# cpu: a CPU run of 1-2 hours on one or two cores (about 7700 updates, ~0.7 s each). 32x32 frames and small batches: on
# a CPU the number of updates is the budget, and per update the batch size matters little.
steps: 50000
log_every: 1000
ckpt_every: 5000
eval: {every: 10000, episodes: 2}
env: {image_size: 32}
model:
  deter: 256
  stoch: 32
  classes: 16
  hidden: 256
  cnn_depth: 16
  cnn_min_res: 8
  mlp_units: 256
  mlp_layers: 1
  info: {units: 64, layers: 1}
actor_critic:
  units: 256
  layers: 1
  starts: 128
  discount: 0.99
  actor_lr: 1.0e-4
  critic_lr: 1.0e-4
train:
  prefill: 5000
  pretrain: 500
  train_ratio: 0.16
  batch_size: 8
  batch_length: 32
  model_lr: 1.0e-3
  replay_capacity: 250000
agents:
  ecl:  # ECL's stages (env steps): Step 1 to 20K, Step 2 (pi_e) to 30K, then Step 3
    pipeline: {step1_steps: 20000, step2_steps: 10000}
