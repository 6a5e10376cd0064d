"""`con`: constraint-based mask from conditional mutual information (CDL, Wang et al. 2022).

CMI^{j->i} = E[log p(s^i' | all inputs) - log p(s^i' | all inputs but j)] on held-out transitions,
EMA-smoothed; edge iff >= threshold. All d "drop one input" predictions come from ONE batched call:
features are computed once, and because the aggregation is a max, dropping input j changes a
target's aggregate only where j holds the maximum, where it becomes the second largest value.
So the top-2 over inputs gives every drop at once; only the heads run (1 + d) times as wide.
`estimate="permute"` takes an input away by shuffling it across the batch instead
(`permuted_information`): it lacks the drop's upward bias on noise targets (Chemical's noise positions).
With an edge test (`mask.decision=test`, `edge_test.py`) the hard mask is the test's instead of the
threshold's, and the test's estimates are the continuous scores; the EMA estimates (every
`update_every` model updates; 0 for none) only stand in before the first test.

Shape legend: B batch, d variables, J = d + 1 inputs, t targets, H feature width, P padded width.
"""

from __future__ import annotations

import torch
from torch import Tensor

from latent_ecl.ecl import distributions as D
from latent_ecl.ecl.factored_model import FactoredView
from latent_ecl.ecl.masks.base import MaskLearner
from latent_ecl.ecl.masks.edge_test import EdgeTestSettings, shuffled_nll


def drop_columns(targets: Tensor, d: int) -> Tensor:
    """(t, d): for target i the k-th dropped input column k + [k >= i]; the diagonal is skipped
    and k = d - 1 is the action column (d) for every target."""
    k = torch.arange(d, device=targets.device)[None, :]
    return k + (k >= targets[:, None]).long()


@torch.no_grad()
def conditional_mutual_information(view: FactoredView, x: Tensor, a: Tensor, x_next: Tensor) -> Tensor:
    """x (B, d, P), a (B, A), x_next (B, d, P) -> CMI estimate (d, J) [target, input]; diagonal NaN."""
    model = view.model
    d, t, B = model.d, view.t, x.shape[0]
    values, columns = [], []
    for cols, feats in view.groups(x, a):
        k = min(2, feats.shape[0])
        v, i = feats.topk(k, dim=0)  # (k, t, B, H)
        values.append(v)
        columns.append(cols[i])
    v, i = torch.cat(values).topk(2, dim=0)
    top1, top2 = v[0], v[1]  # (t, B, H)
    arg1 = torch.cat(columns).gather(0, i[:1])[0]  # column holding the max, (t, B, H)
    drops = drop_columns(view.targets, d)  # (t, d)
    dropped = torch.where(arg1[None] == drops.T[:, :, None, None], top2[None], top1[None])  # (d, t, B, H)
    agg = torch.cat([top1[None], dropped], 0)  # (1 + d, t, B, H): all inputs, then each drop
    H = agg.shape[-1]
    raw = view.heads(agg.transpose(0, 1).reshape(t, (1 + d) * B, H))  # ((1+d) B, t, O)
    params = view.params(raw, x.repeat(1 + d, 1, 1))
    target = x_next[:, view.targets].repeat(1 + d, 1, 1)
    nll = D.nll(params, target, view.layout).view(1 + d, B, t)
    gap = (nll[1:] - nll[:1]).mean(1)  # (d drops, t)
    out = torch.full((d, d + 1), float("nan"), device=x.device)
    out[view.targets[:, None], drops] = gap.T
    return out


@torch.no_grad()
def permuted_information(view: FactoredView, x: Tensor, a: Tensor, x_next: Tensor) -> Tensor:
    """x (B, d, P), a (B, A), x_next (B, d, P) -> (d, J) [target, input]; diagonal NaN.

    E[log p(s^i' | all inputs) - log p(s^i' | all inputs, input j shuffled across the batch)]: input j
    keeps its marginal but loses its link to the rest. Unlike a drop from the max-aggregation, the
    features stay in the distribution the model was trained on, so an input that does not matter
    scores ~0 even for a noise target the model has overfitted (measured on Chemical's noise
    positions: false edges 0.003-0.011 nats against 0.007-0.044 for the drop). One permutation is
    shared by every input; it costs what the drop estimate costs (`shuffled_nll`)."""
    d, B = view.model.d, x.shape[0]
    perm = torch.randperm(B, device=x.device)
    cols, base, shuffled = shuffled_nll(view, x, a, x_next, perm[None])
    gain = (shuffled[0] - base[None]).mean(1)  # (J', t)
    out = torch.full((d, d + 1), float("nan"), device=x.device)
    out[view.targets[:, None], cols[None, :]] = gain.T
    out[view.targets, view.targets] = float("nan")
    return out


ESTIMATES = ("drop", "permute")


def estimator(name: str):
    """The CMI estimate called `name` (`mask.estimate`): drop -> conditional_mutual_information,
    permute -> permuted_information."""
    if name not in ESTIMATES:
        raise ValueError(f"unknown CMI estimate {name!r}; valid: {', '.join(ESTIMATES)}")
    return conditional_mutual_information if name == "drop" else permuted_information


class ConMask(MaskLearner):
    kind = "con"

    def __init__(self, d: int, threshold: float = 0.02, ema: float = 0.99, update_every: int = 10,
                 update_batch: int = 256, device="cpu", estimate: str = "drop",
                 test: EdgeTestSettings | None = None):
        super().__init__(d, device, test)
        estimator(estimate)  # a clear error now for an unknown name
        self.estimate = estimate
        self.threshold, self.ema = float(threshold), float(ema)
        self.update_every, self.update_batch = int(update_every), int(update_batch)
        if self.update_every <= 0 and test is None:
            raise ValueError("the con mask's threshold needs CMI estimates: mask.every >= 1 (mask.every=0 "
                             "leaves only the edge test, mask.decision=test)")
        # start at the threshold: the graph starts fully connected (CDL)
        self.cmi = torch.full((d, d + 1), self.threshold, device=self.device)
        self.n_updates = 0

    def _mask_source(self) -> Tensor:
        return self.cmi

    def _hard_mask(self) -> Tensor:
        return (self.cmi >= self.threshold) | self.eye

    def scores(self) -> Tensor:
        """The EMA of the CMI estimates; once an edge test has run, its estimates (the permuted CMI
        over its whole pool) where defined."""
        if self.last_test is None:
            return self.cmi.clone()
        return torch.where(torch.isnan(self.last_test.estimate), self.cmi, self.last_test.estimate)

    def update(self, model, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        est = estimator(self.estimate)(model.view(), batch["x"], batch["action"], batch["x_next"])
        est = torch.where(torch.isnan(est), self.cmi, est)
        self.cmi.mul_(self.ema).add_((1 - self.ema) * est)
        self.n_updates += 1
        return {"cmi_batch_max_off": est.masked_fill(self.eye, float("-inf")).amax()}

    def state_dict(self) -> dict:
        return {"cmi": self.cmi.detach().clone(), "n_updates": self.n_updates,  # where it is: a GPU's stays
                "test": self.test_state()}

    def load_state_dict(self, state: dict) -> None:
        self.cmi = state["cmi"].to(self.device)
        self.n_updates = int(state["n_updates"])
        self.load_test_state(state.get("test"))
