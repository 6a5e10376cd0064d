"""Random-action episodes of the envs, as frames (for a quick look at what each env renders)."""

from __future__ import annotations

import numpy as np

from envs.registry import make


def render_episode(env_id: str, steps: int, seed: int = 0) -> np.ndarray:
    """(T, S, S, 3) uint8 frames of `steps` uniformly random agent steps (the reset frame first;
    an episode that ends is reset). Actions come from a generator seeded by `seed`."""
    env = make(env_id, seed=seed)
    try:
        rng = np.random.default_rng(seed)
        low, high = env.action_space.low, env.action_space.high
        obs, _ = env.reset()
        frames = [obs]
        for _ in range(steps):
            obs, _, terminated, truncated, _ = env.step(rng.uniform(low, high).astype(np.float32))
            frames.append(obs)
            if terminated or truncated:
                obs, _ = env.reset()
    finally:
        env.close()
    return np.stack(frames)
