"""Learning: a `tiny` IFactor world model's reconstruction and reward losses fall clearly on
cartpole-distractor (held-out episodes, random actions). About a minute on one CPU core."""

import numpy as np
import pytest
import torch

import envs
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
    cfg = resolve("ifactor", "pixels").config("cartpole-distractor", "tiny")
    size = cfg.env["image_size"]
    train, held_out = Replay(10_000), Replay(10_000)
    _fill(train, 0, 6, size)
    _fill(held_out, 100, 2, size)
    agent = PixelAgent(cfg, size, 1, torch.device("cpu"))
    t = cfg.train
    test_batch = batch_to_torch(held_out.sample(32, t.batch_length, np.random.default_rng(1)), agent.device)

    def held_out_losses():
        with torch.no_grad():
            _, metrics, _ = agent.world_model.loss(test_batch)
        return metrics["wm/image_loss"].item(), metrics["wm/reward_loss"].item()

    image0, reward0 = held_out_losses()
    rng = np.random.default_rng(0)
    for _ in range(150):
        agent.update(batch_to_torch(train.sample(t.batch_size, t.batch_length, rng), agent.device),
                     train_policy=False)
    image1, reward1 = held_out_losses()
    print(f"held-out image loss {image0:.1f} -> {image1:.1f}, reward loss {reward0:.2f} -> {reward1:.2f}")
    assert image1 < 0.3 * image0, (image0, image1)
    assert reward1 < 0.6 * reward0, (reward0, reward1)
