"""Intervention test: which latent block's posterior responds when one true factor is changed.

Two observation sequences share the actions and everything the env does, except that in the second
one true factor was overwritten at step `start`. The world model's posterior is run on both (same
actions, same random numbers). A block's response is the summed squared change of its posterior
mean over steps start .. start + window − 1; its share is its response over the total of all blocks
(responses summed over pairs first, so a pair with a large change weighs more). A regression can
credit a block with a factor that it only predicts from a correlated one; an intervention moves
that factor alone, so the shares say where the model puts the factor itself.

Shape legend: T steps, A action dims, F_k posterior-mean features of block k.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

# (obs (T, ...), actions (T, A), actions[t] taken before obs[t]) -> {block: posterior means (T, F_k)}
Posterior = Callable[[np.ndarray, np.ndarray], dict[str, np.ndarray]]


def block_responses(posterior: Posterior, obs: np.ndarray, obs_changed: np.ndarray, actions: np.ndarray,
                    start: int, window: int) -> dict[str, float]:
    """Per block, Σ over steps start .. start + window − 1 of ‖Δ posterior mean‖² between the two runs."""
    if obs.shape != obs_changed.shape or len(actions) != len(obs):
        raise ValueError(f"two observation sequences and their actions must have one length; got "
                         f"{obs.shape}, {obs_changed.shape}, {len(actions)} actions")
    if not 0 <= start < len(obs):
        raise ValueError(f"the intervention step {start} is outside the {len(obs)} steps")
    base, changed = posterior(obs, actions), posterior(obs_changed, actions)
    after = slice(start, start + window)
    return {k: float(((np.asarray(changed[k])[after] - np.asarray(base[k])[after]) ** 2).sum()) for k in base}


def response_shares(responses: list[dict[str, float]]) -> dict[str, float]:
    """Each block's share of the total response over all pairs (all 0 when nothing responded)."""
    total = {k: sum(r[k] for r in responses) for k in responses[0]}
    overall = sum(total.values())
    return {k: (v / overall if overall > 0 else 0.0) for k, v in total.items()}
