"""A synthetic world with IFactor's four latent blocks, seen through an invertible nonlinear mixing.

The setting of IFactor's synthetic experiments and of the nonlinear-ICA literature: the latent state
is known, so whether a world model puts each block where it belongs can be measured exactly.

    ar  controllable, reward-relevant      reads ar,     a_t
    an  controllable, reward-irrelevant    reads an, ar, a_t
    nr  uncontrollable, reward-relevant    reads nr
    nn  uncontrollable, reward-irrelevant  reads nn, nr

Each parent set is a strict subset of what the IFactor layout lets the model's prior read (ar:
ar, nr; nr: ar, nr; an and nn: every block), so a learned graph can show the edges the layout
allows and the world lacks. `true_block_graph` (4, 5) is this table: rows and columns in the order
`blocks`, the last column the action.

Transition of block k:

    s'_k = rho s_k + A_k tanh(W_k s_k) + C_k cos(2 s_parent) + B_k a + noise_scale · eps

with random matrices drawn from `world_seed`. A block's own dynamics are odd and the action is
symmetric, so every parent's stationary distribution is symmetric about 0; the cross-block input is
an even function of its parent, so a block carries information about its parent's magnitude but not
its sign: the true blocks predict each other little (`factor_cross_r2` of the evaluation stays
near 0) while the edge's conditional mutual information is large. The action enters linearly
through B_k with the largest effect of any input, so a one-step controllability signal exists.

Reward r_t = c exp(-|[ar_t, nr_t] - g|² / (2 d_r)) in standardised units (each dim's stationary mean 0
and std 1; d_r the dims of ar and nr, g a goal drawn from `world_seed`, c = `reward_scale`, 1 by
default): every dim of ar and nr, and nothing else, matters. A larger c spreads the reward over more
of a two-hot reward head's bins, so knowing ar and nr is worth more nats per step.

Observation: x = M(s), M = Q_L ∘ leaky_relu ∘ ... ∘ Q_1 ∘ leaky_relu ∘ W_0 applied to the standardised
state: W_0 (obs_dim × D) with orthonormal columns, Q_l square orthogonal (condition number 1), leaky
slope 0.2, then a per-dim affine map to unit variance. Every observation dim mixes every block,
and M is injective, so the state is a function of one observation.

`info["factors"]` holds each block's state (raw units), `factor_categories` maps each to its
block, and `intervene(block, rng)` moves one block's state to the other side of its mean (1.5
stationary stds per dim) without touching the others, for the evaluation's intervention test.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np

from envs.base import SeededEnv, positive_float, positive_int

BLOCKS = ("ar", "an", "nr", "nn")
CONTROLLABLE = ("ar", "an")
REWARD_RELEVANT = ("ar", "nr")
PARENTS = {"ar": ("ar",), "an": ("an", "ar"), "nr": ("nr",), "nn": ("nn", "nr")}
RHO = 0.6  # persistence of every block
OWN_GAIN, CROSS_GAIN, ACTION_GAIN = 0.4, 0.5, 0.7
LEAKY_SLOPE = 0.2
INTERVENTION_STDS = 1.5
STATS_EPISODES, STATS_STEPS = 16, 200  # the simulation that standardises states and observations


def _orthogonal(rng: np.random.Generator, rows: int, cols: int) -> np.ndarray:
    """(rows, cols) with orthonormal columns (rows >= cols) or rows (rows < cols)."""
    q, r = np.linalg.qr(rng.standard_normal((max(rows, cols), min(rows, cols))))
    q = q * np.sign(np.diag(r))  # a uniformly random orthogonal matrix (Mezzadri 2007)
    return q if rows >= cols else q.T


def _block_dims(value: Any) -> dict[str, int]:
    if isinstance(value, dict):
        unknown = [k for k in value if k not in BLOCKS]
        if unknown:
            raise ValueError(f"block_dims: unknown block(s) {unknown}; blocks: {', '.join(BLOCKS)}")
        dims = {b: positive_int(f"block_dims.{b}", value.get(b, 2)) for b in BLOCKS}
    else:
        dims = dict.fromkeys(BLOCKS, positive_int("block_dims", value))
    return dims


class BlockWorldEnv(SeededEnv):
    """Vector observations (obs_dim,) float32 of four latent blocks; action (action_dim,) in [-1, 1].

    Keywords: `block_dims` (dims of every block, or a mapping block -> dims), `action_dim`,
    `obs_dim` (>= the total latent dims), `mixing_layers` (leaky-ReLU layers of the mixing, >= 1),
    `noise_scale` (transition noise in stationary stds), `episode_length` (agent steps),
    `world_seed` (the mixing, the transitions and the goal; `seed` draws episodes).
    """

    metadata = {"render_modes": []}
    blocks = BLOCKS
    intervenable_factors = BLOCKS

    def __init__(self, seed: int | None = None, block_dims: Any = 2, action_dim: int = 2, obs_dim: int = 16,
                 mixing_layers: int = 2, noise_scale: float = 0.3, episode_length: int = 100,
                 world_seed: int = 0, reward_scale: float = 1.0):
        super().__init__(seed)
        self.block_dims = _block_dims(block_dims)
        self.action_dim = positive_int("action_dim", action_dim)
        total = sum(self.block_dims.values())
        self.obs_dim = positive_int("obs_dim", obs_dim, total)
        self.mixing_layers = positive_int("mixing_layers", mixing_layers)
        self.episode_length = positive_int("episode_length", episode_length)
        self.world_seed = positive_int("world_seed", world_seed, 0)
        self.noise_scale = positive_float("noise_scale", noise_scale)
        self.reward_scale = positive_float("reward_scale", reward_scale)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (self.obs_dim,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (self.action_dim,), np.float32)
        self.factor_categories = {b: b for b in BLOCKS}
        self.true_block_graph = np.zeros((len(BLOCKS), len(BLOCKS) + 1), np.int64)
        for i, b in enumerate(BLOCKS):
            for p in PARENTS[b]:
                self.true_block_graph[i, BLOCKS.index(p)] = 1
            self.true_block_graph[i, -1] = int(b in CONTROLLABLE)
        offsets = np.cumsum([0] + [self.block_dims[b] for b in BLOCKS])
        self._slices = {b: slice(offsets[i], offsets[i + 1]) for i, b in enumerate(BLOCKS)}
        self._build_world(np.random.default_rng(np.random.SeedSequence([self.world_seed, 0x5EED])))
        self._state: np.ndarray | None = None
        self._t = 0

    # ------------------------------------------------------------------ the world
    def _build_world(self, rng: np.random.Generator) -> None:
        dims, A = self.block_dims, self.action_dim
        self._own, self._cross, self._action = {}, {}, {}
        for b in BLOCKS:
            d = dims[b]
            self._own[b] = (rng.standard_normal((d, d)) * 1.5 / math.sqrt(d),
                            _orthogonal(rng, d, d) * OWN_GAIN)
            cross = [p for p in PARENTS[b] if p != b]
            if cross:
                dp = dims[cross[0]]
                self._cross[b] = (cross[0], rng.standard_normal((d, dp)) * CROSS_GAIN / math.sqrt(dp))
            if b in CONTROLLABLE:
                self._action[b] = _orthogonal(rng, d, A) * ACTION_GAIN * math.sqrt(max(1.0, d / A))
        d_r = sum(dims[b] for b in REWARD_RELEVANT)
        self._goal = rng.uniform(-1.0, 1.0, d_r)
        D = sum(dims.values())
        self._mix_in = _orthogonal(rng, self.obs_dim, D)
        self._mix = [_orthogonal(rng, self.obs_dim, self.obs_dim) for _ in range(self.mixing_layers)]
        # standardisation of the states (for the mixing, the reward and interventions) and of the
        # observations, from a fixed simulation
        self._mean, self._std = np.zeros(D), np.ones(D)
        self._obs_mean, self._obs_std = np.zeros(self.obs_dim), np.ones(self.obs_dim)
        states = self._simulate(rng)
        self._mean, self._std = states.mean(0), states.std(0) + 1e-6
        raw_obs = self._mix_raw(self._standard(states))
        self._obs_mean, self._obs_std = raw_obs.mean(0), raw_obs.std(0) + 1e-6
        self._stationary = states  # the states episodes start from

    def _standard(self, s: np.ndarray) -> np.ndarray:
        return (s - self._mean) / self._std

    def _simulate(self, rng: np.random.Generator) -> np.ndarray:
        z = rng.standard_normal((STATS_EPISODES, sum(self.block_dims.values())))
        out = []
        for _ in range(STATS_STEPS):
            a = rng.uniform(-1, 1, (STATS_EPISODES, self.action_dim))
            z = self._next(z, a, rng)
            out.append(z)
        return np.concatenate(out[STATS_STEPS // 4:])  # burn-in dropped

    def _next(self, z: np.ndarray, a: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """States (N, D) and actions (N, A) -> next states (N, D)."""
        out = np.empty_like(z)
        for b in BLOCKS:
            s = z[:, self._slices[b]]
            w, gain = self._own[b]
            nxt = RHO * s + np.tanh(s @ w.T) @ gain.T
            if b in self._cross:
                parent, c = self._cross[b]
                nxt = nxt + np.cos(2.0 * z[:, self._slices[parent]]) @ c.T
            if b in self._action:
                nxt = nxt + a @ self._action[b].T
            out[:, self._slices[b]] = nxt + self.noise_scale * rng.standard_normal(s.shape)
        return out

    def _mix_raw(self, z: np.ndarray) -> np.ndarray:
        h = z @ self._mix_in.T
        for q in self._mix:
            h = np.where(h > 0, h, LEAKY_SLOPE * h) @ q.T
        return h

    def _reward(self, s: np.ndarray) -> float:
        u = self._standard(s)
        rel = np.concatenate([u[self._slices[b]] for b in REWARD_RELEVANT])
        return float(self.reward_scale * np.exp(-np.sum((rel - self._goal) ** 2) / (2 * len(rel))))

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self._seed_reset(seed)
        self._state = self._stationary[self.np_random.integers(len(self._stationary))].copy()
        self._t = 0
        return self._observe(), {"factors": self.factors()}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        if self._t >= self.episode_length:
            raise RuntimeError(f"the episode ended after {self.episode_length} steps; call reset()")
        a = np.asarray(action, dtype=np.float64)
        if a.size != self.action_dim:
            raise ValueError(f"action must have shape ({self.action_dim},), got shape {a.shape}")
        a = np.clip(a.reshape(1, -1), -1.0, 1.0)
        self._state = self._next(self._state[None], a, self.np_random)[0]
        self._t += 1
        return (self._observe(), self._reward(self._state), False, self._t >= self.episode_length,
                {"factors": self.factors()})

    # ------------------------------------------------------------------ factors and interventions
    def factors(self) -> dict[str, np.ndarray]:
        """Each block's current state in raw units, float32 (d_k,)."""
        return {b: self._state[self._slices[b]].astype(np.float32) for b in BLOCKS}

    def intervene(self, factor: str, rng: np.random.Generator) -> np.ndarray:
        """Move block `factor` to INTERVENTION_STDS stationary stds on the other side of its mean, per
        dim (the other blocks, and the env's own random stream, untouched); the observation now."""
        if factor not in BLOCKS:
            raise ValueError(f"cannot intervene on {factor!r}; valid: {', '.join(BLOCKS)}")
        if self._state is None:
            raise RuntimeError("call reset() before intervene()")
        s = self._slices[factor]
        side = -np.sign(self._standard(self._state)[s] + 1e-12)
        self._state[s] = self._mean[s] + side * INTERVENTION_STDS * self._std[s]
        return self._observe()

    def _observe(self) -> np.ndarray:
        x = (self._mix_raw(self._standard(self._state)[None])[0] - self._obs_mean) / self._obs_std
        return x.astype(np.float32)
