# blocks-synthetic: vector observations of four latent blocks (envs/blocks_synthetic.py).
# The presets' frame size does not apply; the world model encodes the vector with MLPs.
common:
  env: {image_size: null}
# cpu: the ablation's budget (docs/results/blocks-synthetic), one core: 100 episodes of random
# actions (the prefill), 1500 world-model updates on them, then 2K env steps of the agent's policy at
# one update every 4 steps: 2K updates of batch 8 x 32 in all. The nets are tiny's: the world has 8
# latent dims and a 16-dim observation.
cpu:
  steps: 12000
  ckpt_every: 2000
  eval: {every: 0, episodes: 2}
  model: {deter: 128, stoch: 16, classes: 8, hidden: 128, mlp_units: 128}
  actor_critic: {units: 128}
  train: {prefill: 10000, pretrain: 1500, train_ratio: 0.25, batch_size: 8, batch_length: 32}
