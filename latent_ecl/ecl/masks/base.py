"""The interface every mask learner implements: con, sco and cit are plug-ins.

A mask is (d, d+1) [target, input]: inputs are the d variables at t, then the action. The diagonal
(a variable's own past) is always on. Learners update from data in one of two ways:
- `update(model, batch)` on held-out transitions every `update_every` model updates (con, cit);
- gradients of `mask_loss` (on the per-sample causal NLL under `training_mask`) and `penalty`
  in the model loss (sco; its `parameters()`).
"""

from __future__ import annotations

import torch
from torch import Tensor


class MaskLearner:
    kind = ""
    update_every = 0  # model updates between `update` calls (0: never)
    update_batch = 0  # held-out transitions per `update`
    # True: `update` gets distinct transitions (no resampling), at most update_batch, drawn from the
    # training data as well -- for learners whose statistics count samples (cit's p-values)
    distinct_samples = False

    def __init__(self, d: int, device: torch.device | str = "cpu"):
        self.d = d
        self.device = torch.device(device)
        self.eye = torch.eye(d, d + 1, dtype=torch.bool, device=self.device)
        self._mask_cache: tuple[Tensor, int, Tensor] | None = None

    def mask(self) -> Tensor:
        """Current hard mask, bool (d, d+1), diagonal on. The same tensor until the learner's state
        changes, so what callers derive from it (the factored model's sparse plan, the planner's
        rollout model) can be kept as long as they hold that tensor, with no host sync to compare."""
        source = self._mask_source()
        cached = self._mask_cache
        if cached is None or cached[0] is not source or cached[1] != source._version:
            cached = self._mask_cache = (source, source._version, self._hard_mask())
        return cached[2]

    def _mask_source(self) -> Tensor:
        """The tensor the hard mask is a function of (it changes whenever the mask may)."""
        raise NotImplementedError

    def _hard_mask(self) -> Tensor:
        raise NotImplementedError

    def scores(self) -> Tensor:
        """Continuous edge scores (d, d+1) for ROC curves; higher = more likely an edge."""
        raise NotImplementedError

    def training_mask(self, batch_size: int) -> Tensor:
        """Mask of the model's `causal` mode during training: bool (d, d+1) or (B, d, d+1)."""
        return self.mask()

    def mask_loss(self, causal_nll: Tensor, full_nll: Tensor) -> Tensor:
        """Loss for the learner's parameters from per-sample causal and full NLLs (B, d)."""
        return torch.zeros((), device=self.device)

    def penalty(self, update: int) -> Tensor:
        """Extra term of the model loss at model update `update`."""
        return torch.zeros((), device=self.device)

    def parameters(self) -> list[torch.nn.Parameter]:
        return []

    def update(self, model, batch: dict[str, Tensor]) -> dict[str, float]:
        """batch: x (N, d, P), action (N, A), x_next (N, d, P) encodings."""
        return {}

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass
