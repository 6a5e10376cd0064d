"""Evaluation checks of the pixel agents: which latent block holds which true factor.

`identifiability`: `ident_episodes` episodes with uniformly random actions (so controllable
factors are not tied to one policy); each step's block features are [h^k, posterior of z^k] after
observing that frame; held-out R² per block and factor (`eval/identifiability.py`), also from the
posterior alone (`r2_posterior_only`), and the per-factor targets where the env declares factor
categories.
"""

from __future__ import annotations

import numpy as np
import torch

from latent_ecl.eval.identifiability import check_targets, identifiability

ID_SEED_OFFSET = 2_000_000
IDENT_EPISODES = 8  # random-action episodes for identifiability: 6 to fit, 2 held out


def collect_factors(agent, env, episodes: int, seed: int, max_steps: int | None = None) -> dict:
    """Random-action episodes: per-step block features, true factors and episode ids."""
    rng = np.random.default_rng(seed)
    feats, factors, groups = {}, {}, []

    def add(state, info, episode):
        for k, v in agent.block_features(state).items():
            feats.setdefault(k, []).append(v)
        for k, v in info["factors"].items():
            factors.setdefault(k, []).append(np.asarray(v, np.float32).reshape(-1))
        groups.append(episode)

    for ep in range(episodes):
        obs, info = env.reset(seed=seed + ep)
        state = agent.observe_step(obs, agent.initial_state(1), is_first=True)
        add(state, info, ep)
        done, steps = False, 0
        while not done and (max_steps is None or steps < max_steps):
            action = rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32)
            obs, _, terminated, truncated, info = env.step(action)
            state["action"] = torch.as_tensor(action, device=agent.device)[None]
            state = agent.observe_step(obs, state)
            add(state, info, ep)
            done, steps = terminated or truncated, steps + 1
    return {"features": {k: np.stack(v) for k, v in feats.items()},
            "factors": {k: np.stack(v) for k, v in factors.items()}, "groups": np.asarray(groups)}


def identifiability_check(agent, env, episodes: int, seed: int) -> dict | None:
    """eval.json's `identifiability`, or None for an env without ground-truth factors."""
    _, info = env.reset(seed=ID_SEED_OFFSET)
    if "factors" not in info:
        return None
    categories = getattr(env.unwrapped, "factor_categories", None)
    # its own torch seed: the posterior samples of these episodes do not depend on what ran before
    # (e.g. on how many return episodes were evaluated)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(ID_SEED_OFFSET + seed)
        data = collect_factors(agent, env, episodes, ID_SEED_OFFSET)
    ident = identifiability(data["features"], data["factors"], data["groups"], seed=seed)
    ident["policy"], ident["episodes"] = "random", episodes
    # The same regression from the posterior of z^k alone (no GRU memory h^k): shows whether a
    # factor sits in the block's stochastic state or only in what its recurrence remembers.
    ident["r2_posterior_only"] = identifiability(agent.posterior_features(data["features"]),
                                                 data["factors"], data["groups"], seed=seed)["r2"]
    if categories:
        ident["categories"] = dict(categories)
        ident["targets"] = check_targets(ident, categories)
    return ident
