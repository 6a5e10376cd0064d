"""`sco`: score-based mask (REG / ASR recipe, SPEC §6.2).

Learned edge logits; the model's `causal` mode is trained through hard Gumbel-sigmoid samples with
straight-through gradients, and an L1 penalty lambda_M * sum sigma(logits) switches on after a
warm-up. Edge iff sigma(logit) > 0.5. The diagonal is always on.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from latent_ecl.masks.base import MaskLearner


def gumbel_sigmoid_st(logits: Tensor, tau: float = 1.0) -> Tensor:
    """Hard 0/1 sample of sigma((logits + logistic noise) / tau), straight-through gradient."""
    u = torch.rand_like(logits).clamp(1e-6, 1 - 1e-6)
    soft = torch.sigmoid((logits + torch.log(u) - torch.log1p(-u)) / tau)
    hard = (soft > 0.5).to(soft.dtype)
    return hard + soft - soft.detach()


class ScoMask(MaskLearner):
    kind = "sco"

    def __init__(self, d: int, l1: float = 0.002, warmup: int = 1000, init_prob: float = 0.7,
                 action_init_prob: float = 0.9, tau: float = 1.0, device="cpu"):
        super().__init__(d, device)
        self.l1, self.warmup, self.tau = float(l1), int(warmup), float(tau)
        init = torch.full((d, d + 1), math.log(init_prob / (1 - init_prob)))
        init[:, d] = math.log(action_init_prob / (1 - action_init_prob))
        self.logits = nn.Parameter(init.to(self.device))

    def probs(self) -> Tensor:
        return torch.sigmoid(self.logits.detach())

    def mask(self) -> Tensor:
        return (self.probs() > 0.5) | self.eye

    def scores(self) -> Tensor:
        return self.probs().clone()

    def training_mask(self, batch_size: int) -> Tensor:
        sample = gumbel_sigmoid_st(self.logits.expand(batch_size, self.d, self.d + 1), self.tau)
        return torch.where(self.eye, torch.ones_like(sample), sample)  # (B, d, d+1) float

    def penalty(self, update: int) -> Tensor:
        if update < self.warmup:
            return torch.zeros((), device=self.device)
        return self.l1 * torch.sigmoid(self.logits)[~self.eye].sum()

    def parameters(self) -> list[nn.Parameter]:
        return [self.logits]

    def state_dict(self) -> dict:
        return {"logits": self.logits.detach().cpu()}

    def load_state_dict(self, state: dict) -> None:
        with torch.no_grad():
            self.logits.copy_(state["logits"].to(self.device))
