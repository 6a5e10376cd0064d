# Agent entries (applied first; presets and env files refine them).
# dreamer: one block that sees everything, DreamerV3 recipe, no information terms.
# ifactor: four blocks ar/an/nr/nn (SPEC §5.1) + the information terms of SPEC §5.2 and the
#   minimality decoder. As in Denoised MDP, the reward-irrelevant blocks pay a smaller KL weight (nn
#   the smallest), so content the reward does not need is cheaper to keep in an/nn than in ar/nr.
#   The controllable reward-relevant block gets DreamerV3's 1 free nat, the others 0.25: with 0 they
#   collapsed onto their priors early and the model stalled at the mean image (world model alone on
#   random cartpole-distractor data, 32x32: image loss 10.4 after 3000 updates, vs 4.2-4.5 with
#   0.25). The adversarial reward term runs at scale 1 (it was 5 in the stalled run).
dreamer:
  model:
    layout: dreamer
    info: {action_max: false, action_min: false, reward_min: false, irrelevant_recon: false}
ifactor:
  model:
    layout: ifactor
    strict: false
    block_kl_scale: {ar: 1.0, nr: 1.0, an: 0.5, nn: 0.25}
    block_free_nats: {ar: 1.0, nr: 0.25, an: 0.25, nn: 0.25}
    info:
      action_max: true
      action_min: true
      reward_min: true
      irrelevant_recon: true
      action_min_estimator: adversarial
      reward_min_estimator: adversarial
      action_max_scale: 1.0
      action_min_scale: 1.0
      reward_min_scale: 1.0
      irrelevant_recon_scale: 0.5
      irrelevant_recon_fraction: 0.25  # decode a random quarter of the frames: same mean loss, 1/4 the cost
