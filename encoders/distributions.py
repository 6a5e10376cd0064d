"""Distributions of the world model and the actor-critic (DreamerV3 recipe).

Shape legend: B batch, T time, S stochastic variables, C classes per variable, K two-hot bins,
A action dims, "..." any leading dims.

- `symlog` / `symexp`: the squashing DreamerV3 applies to targets of unknown scale.
- `TwoHot`: a categorical over bins placed uniformly in symlog space; its mean is symexp of the
  expected bin, its log-prob is the two-hot cross-entropy (reward and value heads).
- `unimix_logits` + `OneHotST`: discrete latents with 1% uniform mixing, sampled with
  straight-through gradients.
- `Gaussian`: the Gaussian-latent option (std = softplus + min_std).
- `BoundedNormal`: the continuous policy, mean in [-1, 1], std in [min_std, max_std], samples
  clipped to [-1, 1] with a straight-through gradient.
- `Bernoulli` with logits: the continue head.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor


def symlog(x: Tensor) -> Tensor:
    return torch.sign(x) * torch.log1p(torch.abs(x))


def symexp(x: Tensor) -> Tensor:
    return torch.sign(x) * torch.expm1(torch.abs(x))


def twohot_bins(num_bins: int = 255, low: float = -20.0, high: float = 20.0) -> Tensor:
    """(K,) bin positions in symlog space."""
    return torch.linspace(low, high, num_bins)


def twohot_encode(x: Tensor, bins: Tensor) -> Tensor:
    """(...) values already in bin space -> (..., K) weights on the two nearest bins (sum 1)."""
    x = x.clamp(bins[0], bins[-1])
    upper = torch.searchsorted(bins, x.detach().contiguous(), right=True).clamp(1, len(bins) - 1)  # (...)
    lower = upper - 1
    lo, hi = bins[lower], bins[upper]
    w_hi = ((x - lo) / (hi - lo)).clamp(0, 1)
    out = torch.zeros(*x.shape, len(bins), dtype=x.dtype, device=x.device)
    out.scatter_(-1, lower.unsqueeze(-1), (1 - w_hi).unsqueeze(-1))
    out.scatter_add_(-1, upper.unsqueeze(-1), w_hi.unsqueeze(-1))
    return out


class TwoHot:
    """Categorical over `bins` (symlog space). logits: (..., K)."""

    def __init__(self, logits: Tensor, bins: Tensor):
        self.logits = logits
        self.bins = bins

    @property
    def mean(self) -> Tensor:  # (...)
        return symexp((torch.softmax(self.logits, -1) * self.bins).sum(-1))

    def log_prob(self, target: Tensor) -> Tensor:  # target (...) in raw space -> (...)
        weights = twohot_encode(symlog(target), self.bins)
        return (weights * torch.log_softmax(self.logits, -1)).sum(-1)


def unimix_logits(logits: Tensor, unimix: float) -> Tensor:
    """Mix the softmax of (..., C) logits with a uniform: log((1-u)·softmax + u/C)."""
    if unimix <= 0:
        return logits
    probs = torch.softmax(logits, -1)
    probs = (1 - unimix) * probs + unimix / logits.shape[-1]
    return torch.log(probs)


class OneHotST:
    """S independent one-hot categoricals, logits (..., S, C); samples carry straight-through grads."""

    def __init__(self, logits: Tensor):
        self.logits = logits
        self.probs = torch.softmax(logits, -1)

    def sample(self) -> Tensor:  # (..., S, C)
        probs = self.probs.detach()
        # inverse-CDF sampling: first class whose cumulative probability exceeds a uniform draw
        u = torch.rand(probs.shape[:-1] + (1,), device=probs.device, dtype=probs.dtype)
        index = (probs.cumsum(-1) < u).sum(-1).clamp(max=probs.shape[-1] - 1)
        onehot = F.one_hot(index, probs.shape[-1]).to(probs.dtype)
        return onehot + self.probs - probs

    def mode(self) -> Tensor:
        onehot = F.one_hot(self.probs.argmax(-1), self.probs.shape[-1]).to(self.probs.dtype)
        return onehot + self.probs - self.probs.detach()

    def entropy(self) -> Tensor:  # (...) summed over S
        return -(self.probs * torch.log_softmax(self.logits, -1)).sum((-1, -2))


def categorical_kl(p_logits: Tensor, q_logits: Tensor) -> Tensor:
    """KL(p || q) per variable for (..., S, C) logits, summed over C -> (..., S)."""
    p_log = torch.log_softmax(p_logits, -1)
    q_log = torch.log_softmax(q_logits, -1)
    return (p_log.exp() * (p_log - q_log)).sum(-1)


class Gaussian:
    """Diagonal Gaussian latent, mean/std (..., S)."""

    def __init__(self, mean: Tensor, std: Tensor):
        self.mean, self.std = mean, std

    @staticmethod
    def from_params(params: Tensor, min_std: float = 0.1) -> Gaussian:
        mean, raw = params.chunk(2, -1)
        return Gaussian(mean, F.softplus(raw) + min_std)

    def sample(self) -> Tensor:
        return self.mean + self.std * torch.randn_like(self.std)

    def mode(self) -> Tensor:
        return self.mean

    def entropy(self) -> Tensor:
        return (0.5 * math.log(2 * math.pi * math.e) + torch.log(self.std)).sum(-1)


def gaussian_kl(p_mean: Tensor, p_std: Tensor, q_mean: Tensor, q_std: Tensor) -> Tensor:
    """KL(N(p) || N(q)) per dimension, (..., S) -> (..., S)."""
    var_ratio = (p_std / q_std) ** 2
    return 0.5 * (var_ratio + ((p_mean - q_mean) / q_std) ** 2 - 1 - torch.log(var_ratio))


class BoundedNormal:
    """Continuous policy over [-1, 1]^A (DreamerV3): Normal(tanh(mu), std), std in [lo, hi].

    The Normal's formulas written out (the same arithmetic as `torch.distributions.Normal`, so the
    same numbers): its constructor validates its arguments, two host syncs on a GPU per policy."""

    def __init__(self, params: Tensor, min_std: float = 0.1, max_std: float = 1.0):
        mu, raw_std = params.chunk(2, -1)  # (..., A) each
        self.mean = torch.tanh(mu)
        self.std = (max_std - min_std) * torch.sigmoid(raw_std + 2.0) + min_std

    def rsample(self) -> Tensor:  # (..., A), clipped with a straight-through gradient
        eps = torch.empty(self.mean.shape, dtype=self.mean.dtype, device=self.mean.device).normal_()
        x = self.mean + eps * self.std
        return x + (x.clamp(-1, 1) - x).detach()

    def mode(self) -> Tensor:
        return self.mean

    def log_prob(self, action: Tensor) -> Tensor:  # (..., A) -> (...)
        var = self.std ** 2
        log_p = -((action - self.mean) ** 2) / (2 * var) - self.std.log() - math.log(math.sqrt(2 * math.pi))
        return log_p.sum(-1)

    def entropy(self) -> Tensor:
        return (0.5 + 0.5 * math.log(2 * math.pi) + torch.log(self.std)).sum(-1)


class Bernoulli:
    """Bernoulli with logits (...)."""

    def __init__(self, logits: Tensor):
        self.logits = logits

    @property
    def mean(self) -> Tensor:
        return torch.sigmoid(self.logits)

    def log_prob(self, target: Tensor) -> Tensor:
        return -F.binary_cross_entropy_with_logits(self.logits, target, reduction="none")
