"""Return computations of the imagination actor-critic: TD(lambda) returns and the percentile
range that normalises them (DreamerV3).

Shape legend: H imagination horizon, N imagined start states.
"""

from __future__ import annotations

import torch
from torch import Tensor


def lambda_returns(rewards: Tensor, values: Tensor, continues: Tensor, discount: float,
                   lam: float) -> Tensor:
    """TD(λ) returns over an imagined trajectory.

    rewards, continues: (H, N) for the transitions into states 1..H; values: (H+1, N) for states
    0..H. Returns (H, N): R_t = r_{t+1} + γ c_{t+1} [(1 − λ) v_{t+1} + λ R_{t+1}], R_H = v_H.
    """
    horizon = rewards.shape[0]
    out = []
    last = values[-1]
    for t in reversed(range(horizon)):
        last = rewards[t] + discount * continues[t] * ((1 - lam) * values[t + 1] + lam * last)
        out.append(last)
    return torch.stack(out[::-1])


_LEVELS: dict[tuple, Tensor] = {}  # (low, high, device) -> the quantile levels, uploaded once


def percentile_range(x: Tensor, low: float = 0.05, high: float = 0.95) -> Tensor:
    """P_high − P_low of all entries of x (a scalar tensor)."""
    flat = x.detach().reshape(-1).float()
    key = (low, high, flat.device)
    if key not in _LEVELS:
        _LEVELS[key] = torch.tensor([low, high], device=flat.device)
    q = torch.quantile(flat, _LEVELS[key])
    return q[1] - q[0]
