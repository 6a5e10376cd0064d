"""`cit`: mask from explicit conditional-independence tests with causal-learn (ECL's FCIT variant).

For every target i and input j (the d variables at t and the action) test
s^i_{t+1} ⟂ s^j_t | s^i_t, S for growing conditioning sets S drawn from i's remaining candidate
parents (a PC-style search on the one-step bipartite graph: the inputs at t cannot be caused by the
targets at t+1, so a non-parent is independent of s^i_{t+1} given the true parents). An input is
dropped as soon as one test has p > alpha. Score = 1 - the largest p-value seen. With
`mask.decision=test` an edge's p-value (the largest of its tests') is corrected over the d x d edges
(Holm or Benjamini-Hochberg at `mask.alpha`) instead of each test standing at `cit_alpha` alone.

Tests: G² on discrete data (continuous columns are cut into `bins` quantile bins when the data is
mixed), Fisher-z when every variable is continuous, or any causal-learn method by name. A variable
with several values (a continuous vector) is tested per component with a Bonferroni correction.
The loops here are over statistical tests, each a causal-learn call, not over tensor compute.
"""

from __future__ import annotations

import itertools

import numpy as np
import torch
from torch import Tensor

from encoders.variables import Variable, Variables
from latent_ecl.ecl.masks.base import MaskLearner
from latent_ecl.ecl.masks.edge_test import EdgeTestSettings, reject
from latent_ecl.runtime.device import to_device

METHODS = ("auto", "gsq", "chisq", "fisherz", "kci")


def _columns(enc: np.ndarray, variables: Variables) -> tuple[np.ndarray, list[list[int]]]:
    """Encodings (N, d, P) -> raw columns (N, R) and each variable's column indices."""
    cols, owner = [], []
    for i, v in enumerate(variables):
        if v.categorical:
            cols.append(enc[:, i, :v.classes].argmax(-1)[:, None].astype(np.float64))
        else:
            cols.append(enc[:, i, :v.dim].astype(np.float64))
        owner.append(cols[-1].shape[1])
    starts = np.concatenate([[0], np.cumsum(owner)[:-1]])
    return np.concatenate(cols, 1), [list(range(s, s + n)) for s, n in zip(starts, owner)]


def _discretise(col: np.ndarray, bins: int) -> np.ndarray:
    edges = np.quantile(col, np.linspace(0, 1, bins + 1)[1:-1])
    return np.searchsorted(edges, col).astype(np.float64)


class CitMask(MaskLearner):
    kind = "cit"
    distinct_samples = True  # p-values: duplicated transitions would inflate every test statistic

    def __init__(self, variables: Variables, action: Variable, alpha: float = 0.01, max_depth: int = 2,
                 max_subsets: int = 8, method: str = "auto", bins: int = 5, update_every: int = 2000,
                 update_batch: int = 5000, device="cpu", test: EdgeTestSettings | None = None):
        # its tests are its own: the edge test's level and correction apply to their p-values (the
        # permutation test of con and sco, which needs a model, does not run: test_every is 0)
        super().__init__(len(variables), device)
        self.correction = test
        if method not in METHODS:
            raise ValueError(f"cit method {method!r} is not one of {', '.join(METHODS)}")
        self.variables, self.action = variables, action
        self.alpha, self.max_depth, self.max_subsets = float(alpha), int(max_depth), int(max_subsets)
        self.method, self.bins = method, int(bins)
        self.update_every, self.update_batch = int(update_every), int(update_batch)
        d = self.d
        self._scores = torch.ones(d, d + 1, device=self.device)  # untested: fully connected
        self._mask = torch.ones(d, d + 1, dtype=torch.bool, device=self.device)
        self.n_tests = 0

    def _mask_source(self) -> Tensor:
        return self._mask

    def _hard_mask(self) -> Tensor:
        return self._mask | self.eye

    def scores(self) -> Tensor:
        return self._scores.clone()

    def _data(self, batch: dict[str, Tensor]):
        x, x_next, a = batch["x"].detach(), batch["x_next"].detach(), batch["action"].detach().float()
        n, shape, w = len(x), x.shape[1:], x[0].numel()  # read back at once: the tests run on the host
        host = torch.cat([x.reshape(n, w), x_next.reshape(n, w), a.reshape(n, -1)], 1).cpu().numpy()
        x, x_next, a = host[:, :w].reshape(n, *shape), host[:, w:2 * w].reshape(n, *shape), host[:, 2 * w:]
        now, owner = _columns(x, self.variables)
        nxt, _ = _columns(x_next, self.variables)
        act = a.argmax(-1)[:, None].astype(np.float64) if self.action.categorical else a.astype(np.float64)
        data = np.concatenate([now, act, nxt], 1)
        r = now.shape[1]
        inputs = owner + [list(range(r, r + act.shape[1]))]  # columns of the d variables and the action
        targets = [[c + r + act.shape[1] for c in cs] for cs in owner]
        continuous = np.concatenate([np.repeat(~self.variables.is_categorical, [len(c) for c in owner]),
                                     np.full(act.shape[1], not self.action.categorical),
                                     np.repeat(~self.variables.is_categorical, [len(c) for c in owner])])
        method = self.method
        if method == "auto":
            method = "fisherz" if continuous.all() else "gsq"
        if method in ("gsq", "chisq"):
            for c in np.flatnonzero(continuous):
                data[:, c] = _discretise(data[:, c], self.bins)
        return data, inputs, targets, method

    def update(self, model, batch: dict[str, Tensor]) -> dict[str, float]:
        data, inputs, targets, method = self._data(batch)
        from causallearn.utils.cit import CIT  # imports scipy.stats and more: seconds, for this mask only

        test = CIT(data, method)
        d = self.d
        pmax = np.zeros((d, d + 1))
        keep = np.ones((d, d + 1), bool)
        # the search drops an input at the first p above its level: with a correction, the family's
        # level (every corrected threshold is below it, so a dropped input could not have been kept)
        level = self.alpha if self.correction is None else self.correction.alpha
        n_tests = 0

        def pvalue(i: int, j: int, cond: tuple[int, ...]) -> float:
            nonlocal n_tests
            s = [c for k in (i, *cond) for c in inputs[k]]  # own past is always conditioned on
            ps = [test(x, y, s) for x in inputs[j] for y in targets[i]]
            n_tests += len(ps)
            return min(1.0, len(ps) * min(ps))

        for i in range(d):
            alive = [j for j in range(d + 1) if j != i]
            for depth in range(self.max_depth + 1):
                for j in list(alive):
                    others = [k for k in alive if k != j]
                    subsets = itertools.islice(itertools.combinations(others, depth), self.max_subsets)
                    for cond in subsets:
                        p = pvalue(i, j, cond)
                        pmax[i, j] = max(pmax[i, j], p)
                        if p > level:
                            keep[i, j] = False
                            alive.remove(j)
                            break
                if len(alive) <= depth:
                    break
        self.n_tests += n_tests
        if self.correction is not None:
            # an edge's p-value is the largest of its tests' (it stays only if every test rejects
            # independence), corrected over the d x d edges
            p_edges = np.where(np.eye(d, d + 1, dtype=bool), np.nan, pmax)
            keep = reject(torch.as_tensor(p_edges), self.correction.alpha, self.correction.correction).numpy()
        self._scores = to_device((1.0 - pmax).astype(np.float32), self.device)
        self._mask = to_device(keep, self.device)
        return {"cit_tests": float(n_tests)}

    def state_dict(self) -> dict:
        return {"scores": self._scores.clone(), "mask": self._mask.clone(), "n_tests": self.n_tests}

    def load_state_dict(self, state: dict) -> None:
        self._scores = state["scores"].to(self.device)
        self._mask = state["mask"].to(self.device)
        self.n_tests = int(state["n_tests"])
