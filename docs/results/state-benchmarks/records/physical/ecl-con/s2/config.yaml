env_id: physical
agent: ecl-con
family: state
preset: cpu
seed: 2
steps: 20000
device: auto
threads: 1
log_every: 1000
ckpt_every: 5000
env: {}
eval:
  every: 0
  episodes: 5
  prediction_transitions: 2000
  ood_scale: 5.0
  tolerance: 0.05
dynamics:
  kind: factored
  feature_dims:
  - 32
  - 64
  head_dims:
  - 64
  mlp_dims:
  - 256
  - 256
  - 256
  gnn_dim: 128
  gnn_layers: 2
  lr: 0.001
  lr_final: 0.0001
  lr_decay_updates: 0
  batch_size: 128
  pred_steps: 2
  drop_action: false
  grad_clip: 20.0
  logstd_min: -10.0
  logstd_max: 2.0
  updates_per_step: 0.5
  heldout_fraction: 0.1
mask:
  kind: con
  threshold: 0.01
  ema: 0.99
  every: 10
  batch: 128
  estimate: drop
  sco_l1: 0.01
  sco_warmup: 300
  sco_init_prob: 0.7
  sco_action_init_prob: 0.9
  sco_lr: 0.05
  cit_alpha: 0.001
  cit_max_depth: 2
  cit_max_subsets: 8
  cit_method: auto
  cit_bins: 5
  cit_every: 500
  cit_samples: 10000
reward:
  hidden:
  - 64
  - 64
  lr: 0.001
  batch_size: 128
  loss: mse
  updates_per_step: 0.25
planner:
  candidates: 128
  iterations: 10
  top: 32
  horizon: 3
  action_noise: 0.03
  eps: 0.05
  std_scale: 1.0
pipeline:
  num_envs: 8
  init_random_steps: 2000
  step1_steps: 16000
  collection: pred
  scripted_prob: 1.0
  step2: true
  step2_steps: 2000
  empowerment: gap
  empowerment_samples: 16
  step2_horizon: 1
  shaping: cur
  curiosity_lambda: 1.0
  simultaneous: false
  step3_train_model: false
