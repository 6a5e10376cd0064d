"""Shared pieces for env implementations: seeding and the variable description of state envs."""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np


def categorical(name: str, classes: int, group: str | None = None) -> dict[str, Any]:
    """Description of one categorical state/action variable (stored in obs as its class index)."""
    return {"name": name, "kind": "categorical", "classes": int(classes), "dim": 1, "group": group or name}


def continuous(name: str, dim: int = 1, group: str | None = None) -> dict[str, Any]:
    """Description of one continuous variable of `dim` consecutive obs entries."""
    return {"name": name, "kind": "continuous", "classes": 0, "dim": int(dim), "group": group or name}


class SeededEnv(gym.Env):
    """Base for project envs: `seed` given at construction seeds the first reset.

    Subclasses draw every random number from `self.np_random` (or generators spawned from
    `self.seed_sequence`) so the same seed gives the same episode for the same actions.
    """

    def __init__(self, seed: int | None = None):
        self._construct_seed = seed
        self._seeded_once = False
        self.seed_sequence = np.random.SeedSequence(seed)

    def _seed_reset(self, seed: int | None) -> bool:
        """Call at the top of reset(); returns True when the generators were (re)seeded."""
        if seed is None and not self._seeded_once:
            seed = self._construct_seed
        self._seeded_once = True
        super().reset(seed=seed)
        if seed is not None:
            self.seed_sequence = np.random.SeedSequence(seed)
            return True
        return False

    def spawn_rng(self, index: int) -> np.random.Generator:
        """A generator for one named random source, derived from the current seed."""
        return np.random.default_rng(np.random.SeedSequence(self.seed_sequence.entropy, spawn_key=(index,)))


def positive_int(name: str, value: Any, low: int = 1) -> int:
    """Validate an integer keyword argument (bools and fractions rejected)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)


def positive_float(name: str, value: Any) -> float:
    """Validate a number keyword argument > 0 (bools, infinities and NaN rejected)."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) or \
            not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a number > 0, got {value!r}")
    return float(value)


class PixelEnv(SeededEnv):
    """Base for pixel envs: validated common kwargs, uint8 (S, S, 3) observation space, the last
    rendered frame as `render()`, and renderer cleanup in `close()`.

    Subclasses set `self._renderer` (an `envs.rendering.Renderer`) and store every observation they
    return in `self._frame`.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(self, seed: int | None, image_size: int, render_profile: str | None, action_repeat: int,
                 episode_length: int, min_image_size: int = 1):
        from envs import rendering  # late: keeps envs.base importable without a GL backend

        super().__init__(seed)
        self.image_size = positive_int("image_size", image_size, min_image_size)
        self.action_repeat = positive_int("action_repeat", action_repeat)
        self.episode_length = positive_int("episode_length", episode_length)
        self.render_profile = rendering.check_profile(
            rendering.default_profile() if render_profile is None else render_profile)
        self.render_mode = "rgb_array"
        s = self.image_size
        self.observation_space = gym.spaces.Box(0, 255, (s, s, 3), np.uint8)
        self._renderer = None
        self._frame: np.ndarray | None = None

    def render(self) -> np.ndarray:
        if self._frame is None:
            raise RuntimeError("call reset() before render()")
        return self._frame.copy()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
