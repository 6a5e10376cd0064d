"""Intervention test: which latent block's posterior responds when one true factor is changed.

Two observation sequences share the actions and everything the env does, except that in the second
one true factor was overwritten at step `start`. The world model's posterior is run on both (same
actions, same random numbers). A block's response at a step is the squared change of its posterior
mean; over the window, steps start .. start + window − 1, they are summed. Its share is its response
over the total of all blocks (responses summed over pairs first, so a pair with a large change
weighs more). A regression can credit a block with a factor that it only predicts from a correlated
one; an intervention moves that factor alone, so the shares say where the model puts the factor itself.

The share at the change's own step (the onset) reads the frame alone: there the blocks' memories
and priors have not yet seen the change, so a block responds only through what its posterior takes
from the new frame. Later steps add what the priors pass on, e.g. a block whose prior reads another
block moves with it even when it holds none of the factor.

Shape legend: T steps, W window steps, A action dims, F_k posterior-mean features of block k.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

# (obs (T, ...), actions (T, A), actions[t] taken before obs[t]) -> {block: posterior means (T, F_k)}
Posterior = Callable[[np.ndarray, np.ndarray], dict[str, np.ndarray]]


def block_responses(posterior: Posterior, obs: np.ndarray, obs_changed: np.ndarray, actions: np.ndarray,
                    start: int, window: int) -> dict[str, np.ndarray]:
    """Per block, ‖Δ posterior mean‖² between the two runs at each step start .. start + window − 1:
    (window,), fewer where the sequence ends first."""
    if obs.shape != obs_changed.shape or len(actions) != len(obs):
        raise ValueError(f"two observation sequences and their actions must have one length; got "
                         f"{obs.shape}, {obs_changed.shape}, {len(actions)} actions")
    if not 0 <= start < len(obs):
        raise ValueError(f"the intervention step {start} is outside the {len(obs)} steps")
    base, changed = posterior(obs, actions), posterior(obs_changed, actions)
    after = slice(start, start + window)
    change = {k: np.asarray(changed[k])[after] - np.asarray(base[k])[after] for k in base}  # (W, F_k)
    return {k: (d ** 2).reshape(len(d), -1).sum(1) for k, d in change.items()}


def response_shares(responses: list[dict[str, np.ndarray]], steps: slice = slice(None)) -> dict[str, float]:
    """Each block's share of the total response over all pairs, within `steps` of each pair's window
    (all of it by default; `slice(0, 1)` for the onset). All 0 when nothing responded."""
    total = {k: sum(float(np.atleast_1d(r[k])[steps].sum()) for r in responses) for k in responses[0]}
    overall = sum(total.values())
    return {k: (v / overall if overall > 0 else 0.0) for k, v in total.items()}
