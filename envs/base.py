"""Shared pieces for env implementations: seeding and the variable description of state envs."""

from __future__ import annotations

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
