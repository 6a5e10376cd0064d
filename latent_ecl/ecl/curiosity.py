"""Curiosity of Step 3 and the Step-1 collection reward, as pure functions, and their normalisation.

r_cur = KL(P_env || P_causal) - KL(P_env || P_dense). With the observed s' this is
NLL_causal(s') - NLL_dense(s') (`observed_curiosity`); before s' is known (planning), its expectation
under the dense model is KL(P_dense || P_causal) (`expected_curiosity`, kind "cur"). The "w/ Cau"
ablation rewards the causal model's own expected surprise instead, H(P_dense, P_causal) (kind
"cau"). The Step-1 collection reward tanh(sum_j log p(s^j'|s,a) - log p(s^j'|PA_j)) is the same
prediction gap. Values are squashed by tanh(x / running scale) (`RunningScale`). The functions are
differentiable in x and a; planners call them under `torch.no_grad()`.
"""

from __future__ import annotations

import torch
from torch import Tensor

from latent_ecl.ecl import distributions as D
from latent_ecl.ecl.factored_model import FactoredView

KINDS = ("cur", "cau")


def expected_curiosity(view: FactoredView, x: Tensor, a: Tensor, mask: Tensor, kind: str = "cur") -> Tensor:
    """x (*, d, P), a (*, A) broadcasting -> (*batch) raw bonus."""
    if kind not in KINDS:
        raise ValueError(f"curiosity kind {kind!r} is not one of {', '.join(KINDS)}")
    causal, dense = view.predict_many(x, a, [mask, None])
    if kind == "cur":
        return D.kl(dense, causal, view.layout).sum(-1)
    return D.cross_entropy(dense, causal, view.layout).sum(-1)


@torch.no_grad()
def observed_curiosity(view: FactoredView, x: Tensor, a: Tensor, x_next: Tensor, mask: Tensor) -> Tensor:
    """NLL_causal(s') - NLL_dense(s') for observed transitions -> (B,)."""
    causal, dense = view.predict_many(x, a, [mask, None])
    target = x_next[..., view.targets, :]
    return (D.nll(causal, target, view.layout) - D.nll(dense, target, view.layout)).sum(-1)


class RunningScale:
    """tanh(x / s) with s an EMA of mean |x| (CDL normalises its prediction-gap reward alike).

    s is a float64 0-d tensor on x's device (a Python float would be read back every update: a host
    sync on a GPU); the same arithmetic as in Python floats, so the same values."""

    def __init__(self, tau: float = 0.99, eps: float = 1e-6):
        self.tau, self.eps = tau, eps
        self.scale: Tensor | None = None

    def update(self, x: Tensor) -> None:
        m = x.detach().abs().mean().double()
        self.scale = m if self.scale is None else self.tau * self.scale.to(m.device) + (1 - self.tau) * m

    def __call__(self, x: Tensor, update: bool = True) -> Tensor:
        if update:
            self.update(x)
        return torch.tanh(x / (self.scale.to(x.device) + self.eps))

    def state_dict(self) -> dict:
        return {"scale": self.scale}

    def load_state_dict(self, state: dict) -> None:
        scale = state["scale"]  # older checkpoints hold a float
        self.scale = None if scale is None else torch.as_tensor(scale, dtype=torch.float64)
