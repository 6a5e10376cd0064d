# blocks-synthetic: vector observations of four latent blocks (envs/blocks_synthetic.py).
# The presets' frame size does not apply; the world model encodes the vector with MLPs.
common:
  env: {image_size: null}
