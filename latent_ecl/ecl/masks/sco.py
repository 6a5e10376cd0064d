"""`sco`: score-based mask (REG / ASR recipe, Huang et al. 2022).

Learned edge logits. Every training sample draws its own mask (Bernoulli(sigma(logits)), the
diagonal on) for the model's `causal` mode, and an L1 penalty lambda_M * sum sigma(logits)
switches on after a warm-up. Edge iff sigma(logit) > 0.5.

Gradient of the logits: REG back-propagates through straight-through Gumbel samples, but for
max-aggregated features the local derivative of the loss along a feature says little about
whether *dropping* the input helps (measured here: true edges were switched off). We use the
score-function (REINFORCE) gradient of E_m[NLL] instead: grad_ij = mean_b A_bi (m_bij - sigma_ij)
with advantage A_bi = gap_bi - mean_b gap_bi, gap_bi = NLL_causal_bi - NLL_full_bi. It is unbiased,
and compares samples that kept edge j->i with those that dropped it; subtracting the same
sample's dense NLL removes the noise of the target itself (how unlikely its realised value is),
which otherwise swamps the signal for noisy continuous variables. With this gradient the L1
weight acts as a threshold in nats: an edge stays iff dropping it costs its target more than
lambda_M, like CMI's threshold for `con`.

The logits are the state of an optimiser, not an estimate with a sampling distribution, so no null
distribution exists for them. With `mask.decision=test` the hard mask is the edge test of the model
they train (`edge_test.py`, on its full mode, as for `con`); the logits keep drawing the causal
mode's training masks.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from latent_ecl.ecl.masks.base import MaskLearner
from latent_ecl.ecl.masks.edge_test import EdgeTestSettings


class ScoMask(MaskLearner):
    kind = "sco"

    def __init__(self, d: int, l1: float = 0.002, warmup: int = 1000, init_prob: float = 0.7,
                 action_init_prob: float = 0.9, device="cpu", test: EdgeTestSettings | None = None):
        super().__init__(d, device, test)
        self.l1, self.warmup = float(l1), int(warmup)
        init = torch.full((d, d + 1), math.log(init_prob / (1 - init_prob)))
        init[:, d] = math.log(action_init_prob / (1 - action_init_prob))
        self.logits = nn.Parameter(init.to(self.device))
        # the off-diagonal entries in row-major order, as indices: a bool-mask index waits for the GPU
        off_diagonal = np.flatnonzero(~np.eye(d, d + 1, dtype=bool))
        self._off_diagonal = torch.as_tensor(off_diagonal, device=self.device)
        self._sample: Tensor | None = None

    def probs(self) -> Tensor:
        return torch.sigmoid(self.logits.detach())

    def _mask_source(self) -> Tensor:
        return self.logits

    def _hard_mask(self) -> Tensor:
        return (self.probs() > 0.5) | self.eye

    def scores(self) -> Tensor:
        return self.probs().clone()

    def training_mask(self, batch_size: int) -> Tensor:
        """A Bernoulli mask per sample, bool (B, d, d+1), diagonal on; kept for `mask_loss`."""
        p = self.probs().expand(batch_size, self.d, self.d + 1)
        self._sample = (torch.rand_like(p) < p) | self.eye
        return self._sample

    def mask_loss(self, causal_nll: Tensor, full_nll: Tensor) -> Tensor:
        """Surrogate whose gradient is the score-function estimate: per-sample one-step NLL (B, d)
        of the causal mode under the last `training_mask` sample and of the full mode."""
        m = self._sample.float()  # (B, d, J)
        gap = causal_nll - full_nll
        advantage = (gap - gap.mean(0, keepdim=True)).detach()  # (B, d)
        log_p = m * F.logsigmoid(self.logits) + (1 - m) * F.logsigmoid(-self.logits)  # (B, d, J)
        return ((advantage[..., None] * log_p).mean(0) * (~self.eye)).sum()

    def penalty(self, update: int) -> Tensor:
        if update < self.warmup:
            return torch.zeros((), device=self.device)
        return self.l1 * torch.sigmoid(self.logits).flatten()[self._off_diagonal].sum()

    def parameters(self) -> list[nn.Parameter]:
        return [self.logits]

    def state_dict(self) -> dict:
        return {"logits": self.logits.detach().clone(), "test": self.test_state()}

    def load_state_dict(self, state: dict) -> None:
        with torch.no_grad():
            self.logits.copy_(state["logits"].to(self.device))
        self.load_test_state(state.get("test"))
