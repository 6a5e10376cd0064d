# tiny: CPU tests and `make demo`. 32x32 frames, small nets, small batches (on these frames the
# number of updates, not the batch, limits how fast the model picks up the small carts).
steps: 20000
threads: 1  # these small nets gain little from a second thread and lose a lot on shared cores
log_every: 1000
ckpt_every: 5000
eval: {every: 0, episodes: 2}
env: {image_size: 32}
model:
  deter: 128
  stoch: 16
  classes: 8
  hidden: 128
  cnn_depth: 16
  cnn_min_res: 8
  mlp_units: 128
  mlp_layers: 1
  info: {units: 64, layers: 1}
actor_critic:
  units: 128
  layers: 1
  starts: 128
  discount: 0.99
  actor_lr: 1.0e-4
  critic_lr: 1.0e-4
train:
  prefill: 2000
  pretrain: 200
  train_ratio: 0.06
  batch_size: 8
  batch_length: 32
  model_lr: 1.0e-3
  replay_capacity: 100000
agents:
  ecl:  # ECL's stages (env steps): Step 1 to 8K, Step 2 (pi_e) to 12K, then Step 3
    pipeline: {step1_steps: 8000, step2_steps: 4000}
