"""Evaluation checks of the pixel agents: which latent block holds which true factor.

`identifiability`: `ident_episodes` episodes with uniformly random actions (so controllable
factors are not tied to one policy); each step's block features are [h^k, posterior of z^k] after
observing that frame; held-out R² per block and factor (`eval/identifiability.py`), also from the
posterior alone (`r2_posterior_only`) and from every block joined (`r2_joined`); the separation
targets (`targets`) where the env declares factor categories, and `gain` (block -> factor): R² of
the block with the last `ACTION_HISTORY` actions minus R² of those actions alone.

`intervention` (factor -> block -> share), for an env that can change a factor on its own
(`intervenable_factors`): `INTERVENTION_PAIRS` random-action episode prefixes run twice, the second
time with that factor changed at step `INTERVENTION_START`; the share of each block in the
change of the posterior means over the next `INTERVENTION_WINDOW` steps, and at the change's own
step alone (`intervention_onset`: what the posteriors read from the frame, before the priors pass
the change between blocks; `eval/intervention.py`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from latent_ecl.errors import ConfigError
from latent_ecl.eval.identifiability import (
    action_gain,
    identifiability,
    joined_r2,
    kernel_fits,
    separation_targets,
    single_block_r2,
)
from latent_ecl.eval.intervention import block_responses, response_shares
from latent_ecl.eval.progress import QUIET, Progress

ID_SEED_OFFSET = 2_000_000
INTERVENTION_SEED_OFFSET = 2_100_000  # env seeds, actions and posterior samples of the intervention test
IDENT_EPISODES = 8  # random-action episodes for identifiability: 6 to fit, 2 held out
ACTION_HISTORY = 8  # the light is a filter of the actions: the last 8 give it an R² of ~.96
INTERVENTION_PAIRS = 4
INTERVENTION_START = 20  # agent steps of context before the change: the posterior has settled
INTERVENTION_WINDOW = 10  # the light's change decays by 0.81 per agent step: ~1/8 left after 10


def collect_factors(agent, env, episodes: int, seed: int, max_steps: int | None = None,
                    history: int = ACTION_HISTORY, on_step: Callable[[int], None] | None = None) -> dict:
    """Random-action episodes: per-step block features, true factors, episode ids, and the last
    `history` actions before each step (most recent first, zeros before the episode's start).
    `on_step(1)` after each env step (a progress bar)."""
    rng = np.random.default_rng(seed)
    action_dim = env.action_space.shape[0]
    feats, factors, groups, actions = {}, {}, [], []

    def add(state, info, episode, past):
        for k, v in agent.block_features(state).items():
            feats.setdefault(k, []).append(v)
        for k, v in info["factors"].items():
            factors.setdefault(k, []).append(np.asarray(v, np.float32).reshape(-1))
        groups.append(episode)
        actions.append(past.reshape(-1))

    for ep in range(episodes):
        obs, info = env.reset(seed=seed + ep)
        past = np.zeros((history, action_dim), np.float32)  # (K, A)
        state = agent.observe_step(obs, agent.initial_state(1), is_first=True)
        add(state, info, ep, past)
        done, steps = False, 0
        while not done and (max_steps is None or steps < max_steps):
            action = rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32)
            obs, _, terminated, truncated, info = env.step(action)
            past = np.concatenate([action[None], past[:-1]])
            state["action"] = torch.as_tensor(action, device=agent.device)[None]
            state = agent.observe_step(obs, state)
            add(state, info, ep, past)
            done, steps = terminated or truncated, steps + 1
            if on_step:
                on_step(1)
    return {"features": {k: np.stack(v) for k, v in feats.items()},
            "factors": {k: np.stack(v) for k, v in factors.items()}, "groups": np.asarray(groups),
            "actions": np.stack(actions).reshape(len(groups), history * action_dim)}


def posterior_run(agent, seed: int):
    """The agent's posterior as an `eval/intervention.py` Posterior: obs (T, H, W, 3) and actions
    (T, A) -> per block the posterior means (T, F_k). Each call draws the same random numbers, so
    two runs differ only by what their observations differ by."""
    def run(obs: np.ndarray, actions: np.ndarray) -> dict[str, np.ndarray]:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            state, means = agent.initial_state(1), []
            for t in range(len(obs)):
                if t > 0:
                    state["action"] = torch.as_tensor(actions[t], device=agent.device)[None]
                state = agent.observe_step(obs[t], state, is_first=t == 0)
                means.append(agent.posterior_means(agent.block_features(state)))
        return {k: np.stack([m[k] for m in means]) for k in means[0]}
    return run


def _episode_frames(env, actions: np.ndarray, seed: int, change: tuple[str, int, np.random.Generator] | None
                    ) -> tuple[np.ndarray, float | None]:
    """Frames (T, H, W, 3) of one episode prefix under `actions` (actions[0] unused), optionally with
    `change` = (factor, step, rng): the env changes that factor at that step, its frame included. Also
    the size of that change: the L2 norm of the factor's step (None without a change)."""
    obs, _ = env.reset(seed=seed)
    frames, size = [obs], None
    for t in range(1, len(actions)):
        obs, _, terminated, truncated, info = env.step(actions[t])
        if change is not None and t == change[1]:
            obs = env.unwrapped.intervene(change[0], change[2])
            size = float(np.linalg.norm(env.unwrapped.factors()[change[0]] - info["factors"][change[0]]))
        frames.append(obs)
        if (terminated or truncated) and t < len(actions) - 1:
            raise ConfigError(f"the intervention test needs episodes of at least {len(actions)} steps (its "
                              f"window's end) but the episode ended after {t}: train and evaluate with "
                              f"longer episodes (the env's episode length)")
    return np.stack(frames), size


def intervention_check(agent, env, seed: int = INTERVENTION_SEED_OFFSET, pairs: int = INTERVENTION_PAIRS,
                       start: int = INTERVENTION_START, window: int = INTERVENTION_WINDOW,
                       on_pair: Callable[[], None] | None = None) -> dict:
    """{"intervention": factor -> block -> share, "intervention_onset": factor -> block -> share at
    the change's own step (the frame alone, before any prior passes the change on),
    "intervention_response": factor -> block -> the mean response per pair (summed squared change of
    the posterior means), "intervention_size": factor -> the mean size of the change (L2 norm of the
    factor's step), "intervention_steps": ...}. The size tells two evaluations of the same factor
    apart when the env's intervention changed.
    Pair p is episode seed `seed + p`; `seed` also seeds the actions and the posterior samples.
    `on_pair()` after each pair (a progress bar)."""
    rng = np.random.default_rng(seed)
    posterior = posterior_run(agent, seed)
    low, high = env.action_space.low, env.action_space.high
    shares, onset, raw, sizes = {}, {}, {}, {}
    for factor in env.unwrapped.intervenable_factors:
        responses, factor_sizes = [], []
        for pair in range(pairs):
            actions = rng.uniform(low, high, (start + window, len(low))).astype(np.float32)
            actions[0] = 0.0  # no action precedes the first frame
            episode_seed = seed + pair
            base, _ = _episode_frames(env, actions, episode_seed, None)
            changed, size = _episode_frames(env, actions, episode_seed, (factor, start, rng))
            responses.append(block_responses(posterior, base, changed, actions, start, window))
            factor_sizes.append(size)
            if on_pair:
                on_pair()
        shares[factor] = response_shares(responses)
        onset[factor] = response_shares(responses, slice(0, 1))
        raw[factor] = {k: float(np.mean([r[k].sum() for r in responses])) for k in responses[0]}
        sizes[factor] = float(np.mean(factor_sizes))
    return {"intervention": shares, "intervention_onset": onset, "intervention_response": raw,
            "intervention_size": sizes,
            "intervention_steps": {"pairs": pairs, "start": start, "window": window}}


def identifiability_check(agent, env, episodes: int, seed: int, progress: Progress = QUIET,
                          on_fitted: Callable[[dict], None] | None = None) -> dict | None:
    """eval.json's `identifiability`, or None for an env without ground-truth factors. `progress`
    shows a bar per stage (the random-action episodes, the regressions, the intervention test);
    `on_fitted(ident)` sees the regressions' results before the intervention test starts."""
    _, info = env.reset(seed=ID_SEED_OFFSET)
    if "factors" not in info:
        return None
    categories = getattr(env.unwrapped, "factor_categories", None)
    length = getattr(env.unwrapped, "episode_length", None)
    # its own torch seed: the posterior samples of these episodes do not depend on what ran before
    # (e.g. on how many return episodes were evaluated)
    with progress.stage("identifiability data", episodes * length if length else None) as bar, \
            torch.random.fork_rng(devices=[]):
        torch.manual_seed(ID_SEED_OFFSET + seed)
        data = collect_factors(agent, env, episodes, ID_SEED_OFFSET, on_step=bar.update)
    n_blocks, n_factors = len(data["features"]), len(data["factors"])
    fits = kernel_fits(n_blocks, n_factors)
    total = 2 * fits["identifiability"] + (fits["joined_r2"] if n_blocks > 1 else 0) + fits["action_gain"]
    with progress.stage("identifiability fits", total, unit="fit") as bar:
        ident = identifiability(data["features"], data["factors"], data["groups"], seed=seed,
                                progress=bar.update)
        ident["policy"], ident["episodes"] = "random", episodes
        # The same regression from the posterior of z^k alone (no GRU memory h^k): shows whether a
        # factor sits in the block's stochastic state or only in what its recurrence remembers.
        ident["r2_posterior_only"] = identifiability(agent.posterior_features(data["features"]),
                                                     data["factors"], data["groups"], seed=seed,
                                                     progress=bar.update)["r2"]
        # every block joined: what the model as a whole holds, beside a single-block model's R² (with
        # one block, the fit above)
        ident["r2_joined"] = (single_block_r2(ident) if n_blocks == 1
                              else joined_r2(data["features"], data["factors"], data["groups"],
                                             progress=bar.update))
        gain = action_gain(data["features"], data["factors"], data["actions"], data["groups"], seed=seed,
                           progress=bar.update)
    ident["gain"], ident["r2_actions"] = gain["gain"], gain["r2_actions"]
    ident["action_history"] = ACTION_HISTORY
    if on_fitted:
        on_fitted(ident)
    intervenable = getattr(env.unwrapped, "intervenable_factors", ())
    if intervenable:
        with progress.stage("intervention", len(intervenable) * INTERVENTION_PAIRS, unit="pair") as bar:
            ident.update(intervention_check(agent, env, on_pair=bar.update))
    if categories:
        ident["categories"] = dict(categories)
        # the fixed own-block floor here; the comparison report applies a single-block model's ceiling
        ident["targets"] = separation_targets(ident, categories)
    return ident
