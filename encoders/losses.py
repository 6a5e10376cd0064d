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


def window_return(reward: Tensor, is_first: Tensor, horizon: int, discount: float) -> tuple[Tensor, Tensor]:
    """R_t = Σ_{k<H} discount^k · reward[t+k] over a (B, T) batch, and where it is defined: (B, T) each.

    `reward[t]` is the reward of arriving at step t (the replay convention). R_t is defined where the
    window t .. t+H-1 lies inside the batch and inside one episode (no episode start after t in it);
    elsewhere it is 0 and `valid` False. With H = 1, R_t = reward[t] everywhere.
    """
    B, T = reward.shape
    if horizon == 1:
        return reward, torch.ones_like(reward, dtype=torch.bool)
    kernel = discount ** torch.arange(horizon, dtype=reward.dtype, device=reward.device)
    n = max(0, T - horizon + 1)
    sums = torch.nn.functional.conv1d(reward.reshape(B, 1, T), kernel.view(1, 1, -1)).reshape(B, n)
    starts = torch.cat([torch.zeros_like(is_first[:, :1], dtype=torch.long),
                        is_first.long().cumsum(1)], 1)  # (B, T+1): episode starts before each step
    t = torch.arange(n, device=reward.device)
    inside = starts[:, t + horizon] - starts[:, t + 1] == 0  # no start among steps t+1 .. t+H-1
    out = torch.zeros_like(reward)
    valid = torch.zeros_like(reward, dtype=torch.bool)
    out[:, :n], valid[:, :n] = sums * inside, inside
    return out, valid


def twohot_nll(logits: Tensor, target: Tensor, bins: Tensor) -> Tensor:
    """Two-hot cross-entropy of raw-space targets (...) under logits (..., K)."""
    return -TwoHot(logits, bins).log_prob(target)


def gaussian_nll(mean: Tensor, log_std: Tensor, target: Tensor) -> Tensor:
    """−log N(target; mean, exp(log_std)) summed over the last dim."""
    z = (target - mean) * torch.exp(-log_std)
    return (0.5 * z ** 2 + log_std + 0.5 * torch.log(torch.tensor(2 * torch.pi))).sum(-1)
