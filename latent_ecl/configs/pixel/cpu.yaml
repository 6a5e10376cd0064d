# cpu: a 2-core CPU run of about an hour; 64x64 frames, medium nets.
steps: 50000
model:
  deter: 256
  stoch: 32
  classes: 16
  hidden: 256
  cnn_depth: 16
  mlp_units: 256
  mlp_layers: 2
  info: {units: 128, layers: 2}
actor_critic:
  units: 256
  layers: 2
  discount: 0.99
  actor_lr: 1.0e-4
  critic_lr: 1.0e-4
train:
  prefill: 5000
  pretrain: 200
  train_ratio: 0.05
  batch_size: 16
  batch_length: 32
  model_lr: 3.0e-4
  replay_capacity: 250000
  log_every: 1000
  eval_every: 10000
  eval_episodes: 2
  ckpt_every: 5000
