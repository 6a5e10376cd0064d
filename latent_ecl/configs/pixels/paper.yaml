# paper: published settings. 64x64 frames, action repeat 2 (env default), 1M env steps.
# Dreamer: DreamerV3 2023 recipe (16x64 batch, train ratio 512 = 0.25 updates per env step).
# IFactor: Denoised MDP protocol it builds on (50x50 batch, 100 updates per 1000 env steps,
# 5000 prefill steps, model lr 6e-4, actor/value lr 8e-5, gamma 0.99).
steps: 1000000
log_every: 10000
ckpt_every: 50000
eval: {every: 10000, episodes: 10}
device: auto
env: {image_size: 64, action_repeat: 2}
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
  replay_capacity: 1000000
agents:
  dreamer:
    train: {batch_size: 16, batch_length: 64, train_ratio: 0.25, model_lr: 1.0e-4}
    actor_critic: {discount: 0.997, actor_lr: 3.0e-5, critic_lr: 3.0e-5}
  ifactor:
    train: {batch_size: 50, batch_length: 50, train_ratio: 0.1, model_lr: 6.0e-4}
    actor_critic: {discount: 0.99, actor_lr: 8.0e-5, critic_lr: 8.0e-5}
  ecl:  # ECL's stages (env steps): Step 1 to 300K, Step 2 (pi_e) to 500K, then Step 3
    pipeline: {step1_steps: 300000, step2_steps: 200000}
