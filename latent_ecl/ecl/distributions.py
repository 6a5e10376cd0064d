"""Per-variable predictive distributions of a factored model, in closed form.

Every variable i of a `Variables` description gets one distribution over its padded encoding:
categorical -> Categorical(logits over its classes); continuous -> diagonal Normal over its values.
All d variables live in one parameter tensor (..., d, 2P) so every function is vectorised over
variables (no Python loop over them):

    categorical i: params[..., i, :P] = logits (slots >= classes[i] hold NEG), params[..., i, P:] unused
    continuous  i: params[..., i, :P] = mean, params[..., i, P:] = log std (slots >= dims[i] unused)

Functions are pure: `nll`, `kl`, `cross_entropy`, `sample`, `expected`, `mode`.
Shape legend: ... leading dims, d variables, P padded width.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from encoders.variables import Variables

NEG = -1e9  # logit of a class a variable does not have: probability exactly 0 in float32
_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


class VariableLayout:
    """Index masks (torch) of a `Variables` description, on one device."""

    def __init__(self, variables: Variables, logstd_min: float = -10.0, logstd_max: float = 2.0,
                 device: torch.device | str = "cpu"):
        self.variables = variables
        self.d, self.P = len(variables), variables.width
        self.logstd_min, self.logstd_max = float(logstd_min), float(logstd_max)
        slots = torch.arange(self.P)
        self.is_cat = torch.as_tensor(variables.is_categorical)  # (d,)
        self.cat_valid = self.is_cat[:, None] & (slots[None] < torch.as_tensor(variables.classes)[:, None])
        self.cont_valid = ~self.is_cat[:, None] & (slots[None] < torch.as_tensor(variables.dims)[:, None])
        self.to(device)

    def to(self, device) -> VariableLayout:
        self.device = torch.device(device)
        self.is_cat = self.is_cat.to(self.device)
        self.cat_valid = self.cat_valid.to(self.device)
        self.cont_valid = self.cont_valid.to(self.device)
        return self

    def mean_from_raw(self, raw: Tensor, prev: Tensor) -> Tensor:
        """Head output (..., d, 2P) -> mean encoding (..., d, P), the same as
        expected(make_params(raw, prev)) in fewer ops (the planner's rollouts)."""
        first = raw[..., :self.P]
        probs = torch.softmax(first.masked_fill(~self.cat_valid, NEG), -1)
        return torch.where(self.cat_valid, probs, torch.where(self.cont_valid, first + prev, 0.0))

    def select(self, idx: Tensor) -> VariableLayout:
        """The layout of the variables `idx` (same padded width)."""
        idx = torch.as_tensor(idx, device=self.device)
        out = VariableLayout.__new__(VariableLayout)
        out.variables, out.d, out.P = None, len(idx), self.P
        out.logstd_min, out.logstd_max = self.logstd_min, self.logstd_max
        out.device = self.device
        out.is_cat, out.cat_valid = self.is_cat[idx], self.cat_valid[idx]
        out.cont_valid = self.cont_valid[idx]
        return out

    @property
    def param_width(self) -> int:
        return 2 * self.P

    def make_params(self, raw: Tensor, prev: Tensor | None) -> Tensor:
        """Head output (..., d, 2P) -> params: invalid logits -> NEG, residual mean (+ prev value),
        log std clamped. `prev` (..., d, P) is the encoding at t (None: no residual)."""
        first, second = raw[..., :self.P], raw[..., self.P:]
        mean = first if prev is None else first + prev
        first = torch.where(self.cat_valid, first, torch.where(self.is_cat[:, None], NEG, mean))
        second = torch.where(self.cont_valid, second.clamp(self.logstd_min, self.logstd_max), 0.0)
        return torch.cat([first, second], -1)


def _split(params: Tensor, layout: VariableLayout):
    return params[..., :layout.P], params[..., layout.P:]


def nll(params: Tensor, target: Tensor, layout: VariableLayout) -> Tensor:
    """-log p(target) per variable: params (..., d, 2P), target encoding (..., d, P) -> (..., d)."""
    first, logstd = _split(params, layout)
    cat = -(target * F.log_softmax(first, -1)).sum(-1)
    z = (target - first) * torch.exp(-logstd)
    cont = torch.where(layout.cont_valid, 0.5 * z * z + logstd + _HALF_LOG_2PI, 0.0).sum(-1)
    return torch.where(layout.is_cat, cat, cont)


def kl(p: Tensor, q: Tensor, layout: VariableLayout) -> Tensor:
    """KL(p || q) per variable, closed form: (..., d, 2P) x2 -> (..., d)."""
    p_first, p_logstd = _split(p, layout)
    q_first, q_logstd = _split(q, layout)
    p_logp = F.log_softmax(p_first, -1)
    cat = (p_logp.exp() * (p_logp - F.log_softmax(q_first, -1))).sum(-1)
    var_ratio = torch.exp(2 * (p_logstd - q_logstd))
    mean_term = (p_first - q_first) ** 2 * torch.exp(-2 * q_logstd)
    cont = 0.5 * (var_ratio + mean_term - 1) + q_logstd - p_logstd
    cont = torch.where(layout.cont_valid, cont, 0.0).sum(-1)
    return torch.where(layout.is_cat, cat, cont)


def cross_entropy(p: Tensor, q: Tensor, layout: VariableLayout) -> Tensor:
    """H(p, q) = E_p[-log q] per variable, closed form: (..., d)."""
    p_first, p_logstd = _split(p, layout)
    q_first, q_logstd = _split(q, layout)
    cat = -(F.softmax(p_first, -1) * F.log_softmax(q_first, -1)).sum(-1)
    cont = (0.5 * (torch.exp(2 * p_logstd) + (p_first - q_first) ** 2) * torch.exp(-2 * q_logstd)
            + q_logstd + _HALF_LOG_2PI)
    cont = torch.where(layout.cont_valid, cont, 0.0).sum(-1)
    return torch.where(layout.is_cat, cat, cont)


def sample(params: Tensor, layout: VariableLayout, straight_through: bool = True) -> Tensor:
    """One draw as an encoding (..., d, P): categorical one-hot (straight-through Gumbel-softmax
    so gradients flow through multi-step rollouts), continuous reparameterised Normal."""
    first, logstd = _split(params, layout)
    if straight_through:
        cat = F.gumbel_softmax(first, tau=1.0, hard=True)
    else:
        # no argument validation: it reads the logits back (a host sync on a GPU) at every call
        idx = torch.distributions.Categorical(logits=first.detach(), validate_args=False).sample()
        cat = F.one_hot(idx, layout.P).to(first.dtype)
    cont = first + torch.exp(logstd) * torch.randn_like(first)
    return torch.where(layout.cat_valid, cat, torch.where(layout.cont_valid, cont, 0.0))


def expected(params: Tensor, layout: VariableLayout) -> Tensor:
    """Mean encoding (..., d, P): class probabilities / Normal means (deterministic rollouts)."""
    first, _ = _split(params, layout)
    return torch.where(layout.cat_valid, F.softmax(first, -1), torch.where(layout.cont_valid, first, 0.0))


def mode(params: Tensor, layout: VariableLayout) -> Tensor:
    """Most likely encoding (..., d, P): one-hot argmax / Normal means."""
    first, _ = _split(params, layout)
    onehot = F.one_hot(first.argmax(-1), layout.P).to(first.dtype)
    return torch.where(layout.cat_valid, onehot, torch.where(layout.cont_valid, first, 0.0))
