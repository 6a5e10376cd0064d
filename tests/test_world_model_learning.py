"""Learning: a `tiny` IFactor world model on cartpole-distractor (held-out episodes, random actions)
beats the constant predictor (the mean training frame) and uses its latent: decoding another
sequence's latent is far worse than decoding its own. A model that ignores its latent reaches the
mean frame and no further; on these frames that plateau lasts ~500 updates, hence 1,000 updates
(on 16-step windows; measured at seed 0: own 7.4, another sequence's latent 13.2, constant 10.7; at
150 updates all three ~12)."""

import numpy as np
import pytest
import torch

import envs
from encoders.losses import image_mse
from latent_ecl.agents.pixel import PixelAgent, batch_to_torch
from latent_ecl.agents.registry import resolve
from latent_ecl.runtime.replay import Replay


def _fill(replay, seed, episodes, image_size):
    env = envs.make("cartpole-distractor", seed=seed, image_size=image_size, episode_length=400)
    rng = np.random.default_rng(seed)
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        replay.add({"obs": obs, "action": np.zeros(1, np.float32), "reward": np.float32(0),
                    "is_first": np.bool_(True), "is_terminal": np.bool_(False)})
        done = False
        while not done:
            action = rng.uniform(-1, 1, 1).astype(np.float32)
            obs, reward, terminated, truncated, _ = env.step(action)
            replay.add({"obs": obs, "action": action, "reward": np.float32(reward),
                        "is_first": np.bool_(False), "is_terminal": np.bool_(terminated)})
            done = terminated or truncated
    env.close()


@pytest.mark.learning
def test_tiny_world_model_learns_cartpole_distractor():
    torch.manual_seed(0)
    torch.set_num_threads(1)
    # 16-step windows: half the cost of the preset's 32 per update, the same margins (measured at seed 0:
    # own 7.4, another sequence's latent 13.2, constant 10.7 at both lengths)
    cfg = resolve("ifactor", "pixels").config("cartpole-distractor", "tiny", ["train.batch_length=16"])
    size = cfg.env["image_size"]
    train, held_out = Replay(10_000), Replay(10_000)
    _fill(train, 0, 6, size)
    _fill(held_out, 100, 2, size)
    agent = PixelAgent(cfg, size, 1, torch.device("cpu"))
    t = cfg.train
    test_batch = batch_to_torch(held_out.sample(32, t.batch_length, np.random.default_rng(1)), agent.device)

    target = test_batch["obs"].float() / 255.0 - 0.5  # the decoder's image scale
    frames = batch_to_torch(train.sample(256, t.batch_length, np.random.default_rng(2)), agent.device)["obs"]
    mean_frame = (frames.float() / 255.0 - 0.5).mean((0, 1))
    constant = image_mse(mean_frame.expand_as(target), target).mean().item()

    def held_out_losses():
        """(own latent's image loss, another sequence's latent's image loss, reward loss)."""
        wm = agent.world_model
        with torch.no_grad():
            _, metrics, post = wm.loss(test_batch)
            feat = wm.rssm.features(post)
            shifted = image_mse(wm.decoder(feat.roll(1, dims=0)), target).mean().item()
        return metrics["wm/image_loss"].item(), shifted, metrics["wm/reward_loss"].item()

    image0, _, reward0 = held_out_losses()
    rng = np.random.default_rng(0)
    for _ in range(1000):
        agent.update(batch_to_torch(train.sample(t.batch_size, t.batch_length, rng), agent.device),
                     train_policy=False)
    image1, shifted1, reward1 = held_out_losses()
    print(f"held-out image loss {image0:.1f} -> {image1:.1f} (another sequence's latent {shifted1:.1f}, "
          f"constant predictor {constant:.1f}), reward loss {reward0:.2f} -> {reward1:.2f}")
    assert image1 < 0.85 * constant, (image1, constant)  # better than the mean frame
    assert image1 < 0.75 * shifted1, (image1, shifted1)  # the reconstruction comes from the latent
    # random actions keep the pole down, so the reward is near-constant and a marginal predictor is
    # close to optimal: the reward head is only checked to have learned from its initial state
    assert reward1 < 0.6 * reward0, (reward0, reward1)
