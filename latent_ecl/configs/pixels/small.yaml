# small: one GPU, hours. DreamerV3 "S"-like sizes at 64x64; 500K env steps.
steps: 500000
log_every: 5000
ckpt_every: 25000
eval: {every: 10000, episodes: 10}
device: auto
model:
  deter: 512
  stoch: 32
  classes: 32
  hidden: 512
  cnn_depth: 32
  mlp_units: 512
  mlp_layers: 2
  info: {units: 256, layers: 2}
actor_critic:
  units: 512
  layers: 2
train:
  prefill: 5000
  train_ratio: 0.25
  batch_size: 16
  batch_length: 64
  model_lr: 1.0e-4
  replay_capacity: 500000
agents:
  ecl:  # ECL's stages (env steps): Step 1 to 150K, Step 2 (pi_e) to 250K, then Step 3
    pipeline: {step1_steps: 150000, step2_steps: 100000}
