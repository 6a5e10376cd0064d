"""A calibrated edge test: is input j's CMI onto target i above the estimator's own noise?

The statistic is the permuted CMI estimate (`con.permuted_information`) over a pool of transitions
the model has not trained on: T_ij = mean_b [mean_k nll_i(b; input j from sample pi_k(b)) -
nll_i(b)], the NLL the target gains when the input is shuffled, averaged over K permutations.
Its null distribution is the one where the input carries no information: then the sample's own
value of the input is exchangeable with the K shuffled ones, so each sample's K shuffled NLLs are
draws of what its original NLL would be under the null. Their spread s_b^2 (the variance across the
K draws) gives the variance of T under the null, Var(T) = (1 + 1/K) mean_b s_b^2 / N, and T / sd
is standard normal there (the mean of N per-sample terms). The one-sided p-values are corrected
over the d x d off-diagonal edges (the diagonal is always on) by Holm's step-down (family-wise
error at alpha) or Benjamini-Hochberg (false discovery rate at alpha).

An edge needs both: significance (the pool is large enough to tell it from noise) and a CMI of at
least `min_cmi` nats (a floor on the effect, 0 for none), so that an input the model uses only a
little cannot become an edge merely because the pool is large.

Permutations are drawn within chunks of the (shuffled) pool: a random chunk carries the pool's
marginal of every input, and memory stays bounded by the chunk.

Shape legend: N pool transitions, d variables, J = d + 1 inputs, K permutation draws.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from latent_ecl.ecl import distributions as D
from latent_ecl.ecl.factored_model import FactoredView

CORRECTIONS = ("holm", "bh")
DECISIONS = ("threshold", "test")
ROUNDING = 1e-6  # nats: per-sample NLL changes below this are float rounding
CHUNK_BYTES = 64 * 2**20  # memory of one chunk's features (about four such tensors are alive)


def check_decision(decision: str, correction: str, alpha: float, draws: int) -> None:
    """Clear errors for a bad test configuration (`mask.decision`, `mask.correction`, ...)."""
    if decision not in DECISIONS:
        raise ValueError(f"unknown mask decision {decision!r}; valid: {', '.join(DECISIONS)}")
    if correction not in CORRECTIONS:
        raise ValueError(f"unknown multiple-testing correction {correction!r}; "
                         f"valid: {', '.join(CORRECTIONS)}")
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"mask.alpha must be in (0, 1); got {alpha}")
    if int(draws) < 2:
        raise ValueError(f"mask.test_draws must be >= 2 (the null's variance comes from the spread of the "
                         f"draws); got {draws}")


@dataclass
class EdgeTestSettings:
    """`mask.decision=test`: level, correction, draws and effect floor; how often and on how many
    transitions an agent tests (state agents: every `every` model updates on up to `samples`
    held-out transitions)."""

    alpha: float = 0.05
    correction: str = "bh"
    draws: int = 4
    min_cmi: float = 0.002
    every: int = 500
    samples: int = 5000

    def __post_init__(self):
        check_decision("test", self.correction, self.alpha, self.draws)
        if self.every < 1 or self.samples < 2:
            raise ValueError(f"mask.test_every must be >= 1 and mask.test_samples >= 2; got {self.every} and "
                             f"{self.samples}")


@dataclass
class EdgeTest:
    """One test's outcome, all (d, J) [target, input] on the model's device; the diagonal is NaN in
    the statistics, and an edge (always on) in `edges`."""

    estimate: Tensor  # the permuted CMI estimate T (nats)
    stderr: Tensor  # its standard deviation under the null
    pvalue: Tensor  # one-sided p-value of T under the null (1 where the input changes nothing)
    edges: Tensor  # bool: significant after the correction and at least min_cmi
    samples: Tensor  # 0-d: transitions behind the statistics (the effective count where older ones fade)


@dataclass
class PermutationSums:
    """Sums over transitions, (d, J) float64: of each sample's gain (mean shuffled NLL - its own)
    and of the spread (variance) of its K shuffled NLLs; `weight` counts the transitions. Sums of
    several pools merge with a weight `keep` on the older ones (an EMA of the statistics)."""

    gain: Tensor
    spread: Tensor
    weight: Tensor  # 0-d
    spread_weight: Tensor  # 0-d: the sum of squared weights, per transition
    draws: int

    def merged(self, new: PermutationSums, keep: float) -> PermutationSums:
        """keep * self + new (spread and squared weights with keep^2: Var of the weighted mean)."""
        k2 = keep ** 2
        return PermutationSums(keep * self.gain + new.gain, k2 * self.spread + new.spread,
                               keep * self.weight + new.weight, k2 * self.spread_weight + new.spread_weight,
                               new.draws)

    def estimate(self) -> Tensor:
        return (self.gain / self.weight.clamp_min(1e-12)).float()

    def null_var(self) -> Tensor:
        """Var(T) under the null: sum_b w_b^2 (1 + 1/K) s_b^2 / (sum_b w_b)^2."""
        return ((1 + 1 / self.draws) * self.spread / self.weight.clamp_min(1e-12) ** 2).float()

    def state_dict(self) -> dict:
        return {"gain": self.gain, "spread": self.spread, "weight": self.weight,
                "spread_weight": self.spread_weight, "draws": self.draws}

    @classmethod
    def from_state(cls, state: dict, device) -> PermutationSums:
        return cls(*(state[k].to(device) for k in ("gain", "spread", "weight", "spread_weight")),
                   int(state["draws"]))


def shuffled_nll(view: FactoredView, x: Tensor, a: Tensor, x_next: Tensor, perms: Tensor
                 ) -> tuple[Tensor, Tensor, Tensor]:
    """NLL of the view's targets with every input, and with one input at a time shuffled across the
    batch. x (B, d, P), a (B, A), x_next (B, d, P), perms (K, B) permutations of the batch ->
    (cols (J',) the view's input columns, base (B, t), shuffled (K, J', B, t)): shuffled[k, j] has
    input cols[j] of sample b taken from sample perms[k, b], every other input its own.

    Shuffling input j changes only j's features, and a target's aggregate is a max: the max over
    the other inputs (the top-1 over inputs, or the top-2 where j holds the max) against j's
    feature of the other sample. Features are computed once; only the heads run 1 + K J' times."""
    t, B = view.t, x.shape[0]
    groups = view.groups(x, a)
    cols = torch.cat([c for c, _ in groups])
    feats = torch.cat([f for _, f in groups])  # (J', t, B, H)
    if feats.shape[0] > 1:
        top, where = feats.topk(2, dim=0)
        others = torch.where(where[0][None] == torch.arange(len(cols), device=x.device)[:, None, None, None],
                             top[1][None], top[0][None])  # (J', t, B, H): the max without input j
        agg = top[0]
    else:  # a single input: without it nothing is left
        others = torch.full_like(feats, float("-inf"))
        agg = feats[0]
    H = feats.shape[-1]
    target = x_next[:, view.targets]
    nlls = []
    for k, perm in enumerate(perms):
        mixed = torch.maximum(others, feats[:, :, perm])  # (J', t, B, H)
        if k == 0:  # the unshuffled aggregate in the same head pass: equal inputs, equal rounding
            mixed = torch.cat([agg[None], mixed])
        n = mixed.shape[0]
        raw = view.heads(mixed.transpose(0, 1).reshape(t, n * B, H))  # (n B, t, O)
        params = view.params(raw, x.repeat(n, 1, 1))
        nlls.append(D.nll(params, target.repeat(n, 1, 1), view.layout).view(n, B, t))
    first = nlls[0]
    return cols, first[0], torch.stack([first[1:], *nlls[1:]])


@torch.no_grad()
def permutation_sums(view, x: Tensor, a: Tensor, x_next: Tensor, draws: int, chunk: int | None = None
                     ) -> PermutationSums:
    """x (N, d, P), a (N, A), x_next (N, d, P) -> the sums of the test's statistics over the pool;
    the diagonal NaN. The pool is shuffled, then cut into chunks that each draw K permutations."""
    d, N = view.model.d, x.shape[0]
    J = d + 1
    if chunk is None:
        per_sample = J * view.t * view.model.feature_width * 4
        chunk = int(min(max(CHUNK_BYTES // per_sample, 64), 2048))
    order = torch.randperm(N, device=x.device)
    gain = torch.full((d, J), float("nan"), device=x.device, dtype=torch.float64)
    spread = gain.clone()
    gain[view.targets] = 0.0
    spread[view.targets] = 0.0
    for start in range(0, N, chunk):
        idx = order[start:start + chunk]
        B = len(idx)
        perms = torch.stack([torch.randperm(B, device=x.device) for _ in range(draws)])
        cols, base, shuffled = shuffled_nll(view, x[idx], a[idx], x_next[idx], perms)
        gain[view.targets[:, None], cols[None]] += (shuffled.mean(0) - base[None]).sum(1).T.double()
        spread[view.targets[:, None], cols[None]] += shuffled.var(0).sum(1).T.double()
    gain[view.targets, view.targets] = float("nan")
    spread[view.targets, view.targets] = float("nan")
    n = torch.tensor(float(N), device=x.device, dtype=torch.float64)
    return PermutationSums(gain, spread, n, n.clone(), int(draws))


def pvalues(estimate: Tensor, null_var: Tensor, moves: Tensor | None = None) -> Tensor:
    """One-sided p-values P(T >= estimate) under N(0, null_var); NaN on the diagonal, and 1 where
    shuffling the input moves no prediction (`moves` False, or no spread at all)."""
    sd = null_var.clamp_min(0).sqrt()
    moves = sd > 0 if moves is None else moves & (sd > 0)
    z = torch.where(moves, estimate / sd.clamp_min(1e-30), torch.full_like(estimate, -math.inf))
    p = torch.special.ndtr(-z)
    return torch.where(torch.isnan(estimate), estimate, p)


def reject(p: Tensor, alpha: float, correction: str) -> Tensor:
    """bool, p's shape: the hypotheses rejected at family level alpha over the finite p-values (NaN
    ones are not tested). holm: family-wise error; bh: false discovery rate."""
    flat = p.flatten()
    tested = ~torch.isnan(flat)
    m = tested.sum().clamp_min(1)
    values = torch.where(tested, flat, torch.full_like(flat, math.inf))
    order = torch.argsort(values)
    ranked = values[order]
    k = torch.arange(1, len(flat) + 1, device=p.device, dtype=ranked.dtype)
    if correction == "holm":
        passes = ranked <= alpha / (m - k + 1).clamp_min(1)
        accepted = torch.cumprod(passes.to(torch.int64), 0).bool()  # step-down: stop at the first failure
    elif correction == "bh":
        passes = ranked <= alpha * k / m
        last = torch.where(passes, k, torch.zeros_like(k)).max()  # step-up: up to the largest passing rank
        accepted = k <= last
    else:
        raise ValueError(f"unknown multiple-testing correction {correction!r}; "
                         f"valid: {', '.join(CORRECTIONS)}")
    out = torch.zeros_like(flat, dtype=torch.bool)
    out[order] = accepted & torch.isfinite(ranked)
    return out.view(p.shape)


def decide(sums: PermutationSums, settings: EdgeTestSettings) -> EdgeTest:
    """The test's outcome from the statistics: p-values, the correction, the effect floor."""
    estimate, null_var = sums.estimate(), sums.null_var()
    # a per-sample spread under 1e-6 nats is float rounding (the same prediction, computed in
    # another row of a matmul): the input moves nothing
    moves = sums.spread / sums.spread_weight.clamp_min(1e-12) > ROUNDING ** 2
    p = pvalues(estimate, null_var, moves)
    d = estimate.shape[0]
    eye = torch.eye(d, d + 1, dtype=torch.bool, device=estimate.device)
    large = torch.nan_to_num(estimate, nan=-math.inf) >= settings.min_cmi
    edges = (reject(p, settings.alpha, settings.correction) & large) | eye
    samples = sums.weight ** 2 / sums.spread_weight.clamp_min(1e-12)  # the effective count
    return EdgeTest(estimate, null_var.clamp_min(0).sqrt(), torch.nan_to_num(p, nan=1.0), edges, samples)


def edge_test(model, x: Tensor, a: Tensor, x_next: Tensor, settings: EdgeTestSettings | None = None,
              chunk: int | None = None) -> EdgeTest:
    """The calibrated test of every edge of the factored `model` on transitions x (N, d, P),
    a (N, A), x_next (N, d, P) that it has not trained on."""
    settings = settings or EdgeTestSettings()
    return decide(permutation_sums(model.view(), x, a, x_next, settings.draws, chunk), settings)
