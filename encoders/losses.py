"""Pure loss functions of the world model (and the two-hot value loss the critic shares).

Shape legend: B batch, T time, K two-hot bins; "..." any leading dims. Every function returns per-element
losses (no reduction) unless its name says otherwise, so callers choose masks and means.
"""

from __future__ import annotations

import torch
from torch import Tensor

from encoders.distributions import TwoHot


def kl_balance(dyn_kl: Tensor, rep_kl: Tensor, dyn_scale: float, rep_scale: float,
               free_nats: float) -> Tensor:
    """DreamerV3 KL balancing with free bits.

    dyn_kl = KL(sg(posterior) || prior) trains the prior; rep_kl = KL(posterior || sg(prior))
    trains the representation. Each is clipped below at `free_nats` (no gradient there).
    """
    return dyn_scale * torch.clamp(dyn_kl, min=free_nats) + rep_scale * torch.clamp(rep_kl, min=free_nats)


def squared_error(pred: Tensor, target: Tensor, event_dims: int) -> Tensor:
    """Squared error summed over the last `event_dims` dims (one observation's values)."""
    return ((pred - target) ** 2).sum(tuple(range(-event_dims, 0)))


def image_mse(pred: Tensor, target: Tensor) -> Tensor:
    """Squared error summed over (H, W, C): (..., H, W, C) -> (...)."""
    return squared_error(pred, target, 3)


def twohot_nll(logits: Tensor, target: Tensor, bins: Tensor) -> Tensor:
    """Two-hot cross-entropy of raw-space targets (...) under logits (..., K)."""
    return -TwoHot(logits, bins).log_prob(target)


def gaussian_nll(mean: Tensor, log_std: Tensor, target: Tensor) -> Tensor:
    """−log N(target; mean, exp(log_std)) summed over the last dim."""
    z = (target - mean) * torch.exp(-log_std)
    return (0.5 * z ** 2 + log_std + 0.5 * torch.log(torch.tensor(2 * torch.pi))).sum(-1)
