"""The interface every mask learner implements: con, sco and cit are plug-ins.

A mask is (d, d+1) [target, input]: inputs are the d variables at t, then the action. The diagonal
(a variable's own past) is always on. Learners update from data in one of two ways:
- `update(model, batch)` on held-out transitions every `update_every` model updates (con, cit);
- gradients of `mask_loss` (on the per-sample causal NLL under `training_mask`) and `penalty`
  in the model loss (sco; its `parameters()`).

With an edge test (`test`: `EdgeTestSettings`, `mask.decision=test`) the hard mask is the last
test's significant edges (`edge_test.py`) once a test has run, the learner's own rule before;
`run_test(model, batch)` tests on transitions the model has not trained on (con, sco).
"""

from __future__ import annotations

import torch
from torch import Tensor

from latent_ecl.ecl.masks import edge_test as T
from latent_ecl.ecl.masks.edge_test import EdgeTest, EdgeTestSettings, PermutationSums


class MaskLearner:
    kind = ""
    update_every = 0  # model updates between `update` calls (0: never)
    update_batch = 0  # held-out transitions per `update`
    # True: `update` gets distinct transitions (no resampling), at most update_batch, drawn from the
    # training data as well -- for learners whose statistics count samples (cit's p-values)
    distinct_samples = False

    def __init__(self, d: int, device: torch.device | str = "cpu", test: EdgeTestSettings | None = None):
        self.d = d
        self.device = torch.device(device)
        self.eye = torch.eye(d, d + 1, dtype=torch.bool, device=self.device)
        self._mask_cache: tuple[Tensor, int, Tensor] | None = None
        self.test_settings = test
        self.last_test: EdgeTest | None = None
        self._test_sums: PermutationSums | None = None
        self.n_tests = 0

    @property
    def test_every(self) -> int:
        """Model updates between edge tests on held-out transitions (0: no test)."""
        return self.test_settings.every if self.test_settings is not None else 0

    def mask(self) -> Tensor:
        """Current hard mask, bool (d, d+1), diagonal on. The same tensor until the learner's state
        changes, so what callers derive from it (the factored model's sparse plan, the planner's
        rollout model) can be kept as long as they hold that tensor, with no host sync to compare."""
        tested = self.last_test is not None
        source = self.last_test.edges if tested else self._mask_source()
        cached = self._mask_cache
        if cached is None or cached[0] is not source or cached[1] != source._version:
            hard = source | self.eye if tested else self._hard_mask()
            cached = self._mask_cache = (source, source._version, hard)
        return cached[2]

    def run_test(self, model, batch: dict[str, Tensor], keep: float = 0.0) -> dict[str, Tensor]:
        """The edge test on transitions x (N, d, P), action (N, A), x_next (N, d, P) the model has
        not trained on; its edges become the hard mask. keep > 0 merges the statistics with the
        earlier tests' at that weight (an EMA; for fresh batches, not for one pool tested again)."""
        if self.test_settings is None:
            raise ValueError(f"the {self.kind} mask has no edge test (mask.decision=threshold)")
        sums = T.permutation_sums(model.view(), batch["x"], batch["action"], batch["x_next"],
                                self.test_settings.draws)
        if keep > 0 and self._test_sums is not None:
            sums = self._test_sums.merged(sums, keep)
        self._test_sums = sums
        self.last_test = T.decide(sums, self.test_settings)
        self.n_tests += 1
        edges = self.last_test.edges & ~self.eye
        return {"mask_test_edges": edges.sum().float(), "mask_test_samples": self.last_test.samples.float()}

    def test_state(self) -> dict:
        """The edge test's part of the learner's checkpoint."""
        if self.last_test is None:
            return {"n_tests": self.n_tests}
        t = self.last_test
        return {"n_tests": self.n_tests, "sums": self._test_sums.state_dict(),
                "last": {"estimate": t.estimate, "stderr": t.stderr, "pvalue": t.pvalue, "edges": t.edges,
                         "samples": t.samples}}

    def load_test_state(self, state: dict | None) -> None:
        state = state or {}
        self.n_tests = int(state.get("n_tests", 0))
        self._test_sums = self.last_test = None
        if "last" in state:
            self._test_sums = PermutationSums.from_state(state["sums"], self.device)
            last = state["last"]
            self.last_test = EdgeTest(*(last[k].to(self.device) for k in
                                        ("estimate", "stderr", "pvalue", "edges", "samples")))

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
