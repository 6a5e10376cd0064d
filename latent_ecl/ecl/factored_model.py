"""Factored dynamics p(s'^i | M_i ⊙ (s, a)) with one set of weights for every parent set (CDL).

CDL's network: one small feature extractor per (target i, input j) pair and per (target i, action),
an element-wise max over the inputs a target may see (a dropped input is -inf before the max), and a
per-target head giving the variable's distribution (`latent_ecl.ecl.distributions`). Everything runs as
batched matmuls over stacked weights; there is no Python loop over variables.

- A categorical input's extractor is a table (one feature vector per class): any function of a
  finite input is one, so it is as expressive as CDL's one-hot MLP and costs a lookup.
- A continuous input's extractor is an MLP (`feature_dims`), weights stacked (inputs, targets, in, out).
- Inputs come in up to three groups (categorical state, continuous state, action); the max over all
  inputs is the max of each group's masked max, so groups are never concatenated.

Modes: `full` (mask None), `masked` (one random state input dropped per sample and target; training)
and `causal` (the current mask M). `FactoredView` restricts the model to some targets and inputs
(CDL's state abstraction), which is what the planner rolls out.

Shape legend: B batch (any leading batch dims where noted), d state variables, J = d + 1 input
columns (the d variables, then the action), t targets of a view, n inputs of a group, P padded
encoding width, C the most classes of a categorical input (<= P), A action width, H feature
width, O = 2P head output width.
A mask is bool (d, d+1) [target, input] shared by the batch, or (B, d, d+1) per sample.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from encoders.variables import Variable, Variables
from latent_ecl.ecl import distributions as D


def _init_stack(shape: tuple[int, ...], fan_in: int) -> nn.Parameter:
    bound = 1.0 / math.sqrt(max(fan_in, 1))
    return nn.Parameter(torch.empty(shape).uniform_(-bound, bound))


def _mlp_stack(n: int, sizes: list[int]) -> tuple[nn.ParameterList, nn.ParameterList]:
    """n independent MLPs sizes[0] -> ... -> sizes[-1]: weights (n, in, out), biases (n, 1, out)."""
    ws, bs = nn.ParameterList(), nn.ParameterList()
    for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
        ws.append(_init_stack((n, fan_in, fan_out), fan_in))
        bs.append(_init_stack((n, 1, fan_out), fan_in))
    return ws, bs


def _run_stack(x: Tensor, ws: list[Tensor], bs: list[Tensor]) -> Tensor:
    """(n, B, in) through n stacked MLPs -> (n, B, out); ReLU between layers, last layer linear."""
    for k, (w, b) in enumerate(zip(ws, bs)):
        x = torch.baddbmm(b, x, w)
        if k < len(ws) - 1:
            x = F.relu(x)
    return x


class _MaxOverInputs(torch.autograd.Function):
    """amax over dim 0 with a cheap backward: the gradient goes to the entries equal to the max.

    torch's amax backward also counts ties to split the gradient (a sum and a division over the
    whole input), and max(dim) computes indices in a slow forward; here both passes are one read of
    the input. Ties between distinct inputs do not occur for real-valued features."""

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:
        out = x.amax(0)
        ctx.save_for_backward(x, out)
        return out

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:
        x, out = ctx.saved_tensors
        return (x == out.unsqueeze(0)) * grad.unsqueeze(0)


def _neg_inf_where_dropped(m: Tensor, dtype) -> Tensor:
    return torch.zeros(m.shape, dtype=dtype, device=m.device).masked_fill_(~m, float("-inf"))


def sparse_plan(mask: Tensor, K: int | None = None, all_kept: bool | None = None
                ) -> tuple[int, Tensor | None, bool]:
    """How `_masked_max` reduces a group under the bool mask (n, t): (K, slots, all_kept) with K the
    most inputs a target keeps and all_kept whether every target keeps one. `slots` (K, t), each
    target's kept inputs in order padded with its first one (a repeated input leaves a max
    unchanged), where 0 < K <= n // 2 (sparse enough to gather), else None. K and all_kept are
    host values: pass them when known (`FactoredView` reads them once per mask), else they are read
    here (a host sync on a GPU)."""
    n = mask.shape[0]
    kept = mask.sum(0)  # (t,) inputs each target keeps
    if K is None or all_kept is None:
        K, any_empty = torch.stack([kept.max(), (kept == 0).any().long()]).tolist()
        all_kept = not any_empty
    if not 0 < K <= n // 2:
        return K, None, all_kept
    order = torch.argsort((~mask).to(torch.uint8), dim=0, stable=True)  # (n, t): kept inputs first
    k = torch.arange(K, device=mask.device)[:, None]
    slots = order[:K]
    return K, torch.where(k < kept[None], slots, slots[:1]), all_kept


def _masked_max(feats: Tensor, mask: Tensor | None, plan: tuple[int, Tensor | None, bool] | None = None
                ) -> Tensor:
    """Max over the group axis of feats (n, t, *batch, H); bool mask None | (n, t) | (n, t, B)
    drops inputs by adding -inf. Features stored input-major, batch, then target (what the
    extractors write, `_by_target`) are reduced in that memory order: a contiguous reduction.
    A shared (n, t) mask sparse enough gathers each target's kept inputs instead (`sparse_plan`,
    found here unless given)."""
    nat = feats.movedim(1, -2)  # (n, *batch, t, H)
    if nat.is_contiguous():
        if mask is not None and mask.dim() == 2 and mask.shape[0] >= 2:
            K, slots, all_kept = plan if plan is not None else sparse_plan(mask)
            if slots is not None:  # sparse: gather each target's kept inputs, no full copy
                # rows of nat viewed as (n * B * t, H): input i, sample b, target j -> (i B + b) t + j
                n, t, H = nat.shape[0], nat.shape[-2], nat.shape[-1]
                batch = nat.shape[1:-2]
                B = nat[0, ..., 0, 0].numel()
                b = torch.arange(B, device=mask.device)
                j = torch.arange(t, device=mask.device)
                rows = (slots[:, :, None] * B + b[None, None]) * t + j[None, :, None]  # (K, t, B)
                picked = nat.reshape(-1, H).index_select(0, rows.reshape(-1)).view(K, t, *batch, H)
                out = _MaxOverInputs.apply(picked)
                return out if all_kept else out.masked_fill(
                    (mask.sum(0) == 0).view(-1, *([1] * (out.dim() - 1))), float("-inf"))
        if mask is not None:
            n, t = mask.shape[:2]
            m = mask.view(n, *([1] * (nat.dim() - 3)), t, 1) if mask.dim() == 2 else \
                mask.permute(0, 2, 1).reshape(n, *nat.shape[1:-2], t, 1)
            nat = nat + _neg_inf_where_dropped(m, nat.dtype)
        return _MaxOverInputs.apply(nat).movedim(-2, 0)
    if mask is None:
        return _MaxOverInputs.apply(feats)
    m = mask.reshape(*mask.shape, *([1] * (feats.dim() - mask.dim())))
    return _MaxOverInputs.apply(feats + _neg_inf_where_dropped(m, feats.dtype))


def _by_target(f: Tensor, n: int, t: int, H: int, batch: tuple) -> Tensor:
    """(n, B, t H) features -> the (n, t, *batch, H) layout the aggregation reads (a strided view)."""
    return f.view(n, -1, t, H).transpose(1, 2).unflatten(2, batch) if batch else f.view(n, t, H)


def group_mask(mask: Tensor | None, rows: Tensor, cols: Tensor) -> Tensor | None:
    """Mask (d, J) or (B, d, J) -> the group's (n, t) or (n, t, B) for target rows and input cols."""
    if mask is None:
        return None
    if mask.dim() == 2:
        return mask[rows][:, cols].transpose(0, 1)
    return mask[:, rows][:, :, cols].permute(2, 1, 0)


class ViewIndex:
    """What a view of some targets and inputs selects: found once (it reads the selection on the
    host) and kept by the model, with the sparse plans (`sparse_plan`) of the last masks it met,
    so building a view and aggregating under an unchanged mask wait for no GPU."""

    KEPT_MASKS = 4  # plans kept: the newest masks (one learner's, or a few held by callers)

    def __init__(self, model: FactoredDynamics, targets, inputs):
        d = model.d
        dev = model.head_w[0].device
        self.given = (targets, inputs)  # held, so their ids stay theirs while the model keys on them
        self.all_targets = targets is None
        self.targets = torch.arange(d, device=dev) if targets is None else \
            torch.as_tensor(targets, device=dev)
        self.layout = model.layout if self.all_targets else model.layout.select(self.targets)
        self.cat_cols, self.cont_cols = model.cat_cols, model.cont_cols
        self.cat_sel = self.cont_sel = None  # None: every input of the group
        self.use_action = True
        if inputs is not None:  # the selection is found on the host (inputs on a GPU are read once)
            keep = np.zeros(d + 1, bool)
            keep[torch.as_tensor(inputs).cpu().numpy()] = True
            v = model.variables
            for group, cols in (("cat", v.categorical_indices), ("cont", v.continuous_indices)):
                sel = np.flatnonzero(keep[cols])
                if len(sel) < len(cols):
                    setattr(self, f"{group}_sel", torch.as_tensor(sel, device=dev))
                    setattr(self, f"{group}_cols", torch.as_tensor(cols[sel], device=dev))
            self.use_action = bool(keep[d])
        self.action_col = torch.tensor([d], device=dev)
        self.rows = torch.arange(len(self.targets), device=dev)
        self._plans: list[tuple[Tensor, int, dict[int, tuple]]] = []

    def plans(self, mask: Tensor, cols: list[Tensor]) -> dict[int, tuple]:
        """id(cols) -> `sparse_plan` of each group under the (d, J) mask: all groups' host values
        in ONE read per mask, none for a mask met before (the same tensor, unchanged)."""
        for held, version, plans in self._plans:
            if held is mask and version == mask._version:
                return plans
        groups = [(c, group_mask(mask, self.targets, c)) for c in cols]
        groups = [(c, m) for c, m in groups if m.shape[0] >= 2]  # one input: nothing to gather
        plans = {}
        if mask.device.type == "meta":  # no values to read: the dense path
            plans = {id(c): (0, None, True) for c, _ in groups}
        elif groups:
            stats = torch.stack([torch.stack([m.sum(0).max(), (m.sum(0) == 0).any().long()])
                                 for _, m in groups]).tolist()
            plans = {id(c): sparse_plan(m, K, not empty) for (c, m), (K, empty) in zip(groups, stats)}
        self._plans = [(mask, mask._version, plans)] + self._plans[:self.KEPT_MASKS - 1]
        return plans


class FactoredView:
    """The model restricted to `targets` (t,) and the input columns `inputs` (subset of 0..d):
    sliced weights, same forward API. The full model is the view with every target and input."""

    def __init__(self, model: FactoredDynamics, targets: Tensor | None = None, inputs: Tensor | None = None):
        self.model = model
        self.index = index = model.view_index(targets, inputs)
        self.targets, self.layout = index.targets, index.layout
        self.cat_cols, self.cont_cols = index.cat_cols, index.cont_cols
        self.use_action, self._action_col, self._rows = index.use_action, index.action_col, index.rows
        t_idx = None if index.all_targets else index.targets
        # categorical state inputs: table (n, t, C, H) -> (n, C, t H), one matmul per input for every
        # target at once (far better shaped than n t matmuls of C x H)
        table = model.cat_table if index.cat_sel is None else model.cat_table[index.cat_sel]  # (n, d, C, H)
        table = table if t_idx is None else table[:, t_idx]
        n, t_, C, H = table.shape  # explicit sizes: n = 0 (no categorical variable) must reshape too
        self.cat_table = table.permute(0, 2, 1, 3).reshape(n, C, t_ * H)
        # continuous state inputs: the first layer (n, t, in, out) -> (n, in, t out) as for the
        # categorical tables; later layers (n, t, in, out) -> (n t, in, out)
        self.cont_w, self.cont_b = [], []
        for k, (w, b) in enumerate(zip(model.cont_w, model.cont_b)):
            if index.cont_sel is not None:
                w, b = w[index.cont_sel], b[index.cont_sel]
            if t_idx is not None:
                w, b = w[:, t_idx], b[:, t_idx]
            # explicit sizes throughout: no continuous input (n = 0) must reshape too
            n, t_, i, o = w.shape
            if k == 0:
                self.cont_w.append(w.permute(0, 2, 1, 3).reshape(n, i, t_ * o))
                self.cont_b.append(b.permute(0, 2, 1, 3).reshape(n, 1, t_ * b.shape[-1]))
            else:
                self.cont_w.append(w.reshape(n * t_, i, o))
                self.cont_b.append(b.reshape(n * t_, *b.shape[2:]))
        if model.action.categorical:
            self.act_table = model.act_table if t_idx is None else model.act_table[:, t_idx]  # (A, t, H)
        else:
            self.act_w = [w if t_idx is None else w[t_idx] for w in model.act_w]
            self.act_b = [b if t_idx is None else b[t_idx] for b in model.act_b]
        self.head_w = [w if t_idx is None else w[t_idx] for w in model.head_w]
        self.head_b = [b if t_idx is None else b[t_idx] for b in model.head_b]

    @property
    def t(self) -> int:
        return len(self.targets)

    # -- features --------------------------------------------------------------------------------
    def state_features(self, x: Tensor) -> list[tuple[Tensor, Tensor]]:
        """x (*batch, d, P) -> [(cols (n,), feats (n, t, *batch, H))] for the state input groups."""
        batch = x.shape[:-2]
        H, t = self.model.feature_width, self.t
        groups = []
        if len(self.cat_cols):
            n, C = len(self.cat_cols), self.model.cat_in_width
            onehot = x[..., self.cat_cols, :C].reshape(-1, n, C).transpose(0, 1)  # (n, B, C)
            f = torch.bmm(onehot, self.cat_table)  # (n, B, t H)
            groups.append((self.cat_cols, _by_target(f, n, t, H, batch)))
        if len(self.cont_cols):
            n, Dc = len(self.cont_cols), self.model.cont_in_width
            v = x[..., self.cont_cols, :Dc].reshape(-1, n, Dc).transpose(0, 1)  # (n, B, Dc)
            f = torch.baddbmm(self.cont_b[0], v, self.cont_w[0])  # (n, B, t H1)
            if len(self.cont_w) > 1:  # later layers per (input, target) pair
                h1 = f.shape[-1] // t
                f = F.relu(f).view(n, -1, t, h1).transpose(1, 2).reshape(n * t, -1, h1)
                f = _run_stack(f, self.cont_w[1:], self.cont_b[1:]).view(n, t, *batch, H)
            else:
                f = _by_target(f, n, t, H, batch)
            groups.append((self.cont_cols, f))
        return groups

    def action_features(self, a: Tensor) -> Tensor:
        """a (*batch, A) -> (1, t, *batch, H)."""
        batch = a.shape[:-1]
        H, t = self.model.feature_width, self.t
        if self.model.action.categorical:
            f = (a.reshape(-1, a.shape[-1]) @ self.act_table.reshape(a.shape[-1], t * H)).view(-1, t, H)
            return f.transpose(0, 1).reshape(1, t, *batch, H)
        v = a.reshape(1, -1, a.shape[-1]).expand(t, -1, a.shape[-1])
        return _run_stack(v, self.act_w, self.act_b).view(1, t, *batch, H)

    def groups(self, x: Tensor, a: Tensor) -> list[tuple[Tensor, Tensor]]:
        groups = self.state_features(x)
        if self.use_action:
            groups.append((self._action_col, self.action_features(a)))
        return groups

    # -- aggregation and heads ---------------------------------------------------------------------
    def aggregate(self, groups: list[tuple[Tensor, Tensor]], mask: Tensor | None) -> Tensor:
        """Max over every input a target may see -> (t, *batch, H). `mask` is in the full model's
        (d, J) / (B, d, J) coordinates (rows = all d variables)."""
        plans = self.index.plans(mask, [cols for cols, _ in groups]) if mask is not None and mask.dim() == 2 \
            else {}
        out = None
        for cols, feats in groups:
            g = _masked_max(feats, group_mask(mask, self.targets, cols), plans.get(id(cols)))
            out = g if out is None else torch.maximum(out, g)
        return out

    def heads(self, agg: Tensor) -> Tensor:
        """(t, *batch, H) -> raw head output (*batch, t, O)."""
        batch = agg.shape[1:-1]
        h = agg.reshape(agg.shape[0], -1, agg.shape[-1])
        h = _run_stack(h, self.head_w, self.head_b)  # (t, B, O)
        return h.transpose(0, 1).reshape(*batch, self.t, h.shape[-1])

    def params(self, raw: Tensor, x: Tensor) -> Tensor:
        """Raw head output -> distribution params (*batch, t, 2P); x (*batch, d, P) gives the residual."""
        return self.layout.make_params(raw, x[..., self.targets, :])

    def predict(self, x: Tensor, a: Tensor, mask: Tensor | None = None) -> Tensor:
        """x (*batch, d, P), a (*batch, A) -> params (*batch, t, 2P). x and a broadcast: x may be
        (E, 1, d, P) with a (E, N, A), so state features are computed once per env."""
        return self.params(self.heads(self.aggregate(self.groups(x, a), mask)), x)

    def predict_many(self, x: Tensor, a: Tensor, masks: list[Tensor | None]) -> list[Tensor]:
        """Several modes (e.g. causal and dense) from one feature computation."""
        groups = self.groups(x, a)
        return [self.params(self.heads(self.aggregate(groups, m)), x) for m in masks]


class CausalView:
    """The model under a fixed hard mask, computing only the mask's edges (the planner's rollouts).

    For targets (t,) the kept state inputs of each target are padded to the largest in-degree K
    with the target's own input (always kept, and a repeated input leaves a max unchanged), so the
    aggregation is a gather + max with no -inf; the action joins with one more max. Same
    `predict(x, a)` broadcasting as `FactoredView`; equal to `FactoredView.predict(x, a, mask)`.
    `compact=True` (targets closed under the mask's parents, e.g. a causal state abstraction): x is
    (*batch, t, P), the targets' encodings only, and rollouts never touch the other variables."""

    def __init__(self, model: FactoredDynamics, mask: Tensor, targets: Tensor | None = None,
                 compact: bool = False):
        dev = model.head_w[0].device
        d = model.d
        self.model = model
        all_targets = torch.arange(d, device=dev)
        self.targets = all_targets if targets is None else torch.as_tensor(targets, device=dev)
        t_idx = self.targets
        self.layout = model.layout.select(t_idx)
        rows = mask[t_idx].clone()  # (t, J)
        rows[torch.arange(len(t_idx), device=dev), t_idx] = True
        state = rows[:, :d]
        t = len(t_idx)
        pair_t, pair_j = state.nonzero(as_tuple=True)  # kept state edges (target slot, input var)
        deg = state.sum(1)
        K = int(deg.max()) if t else 0
        # slot k of target r -> index of its k-th pair, or of its self pair as padding
        first = torch.cumsum(deg, 0) - deg
        k = torch.arange(K, device=dev)[:, None]
        self_pair = torch.nonzero((pair_j == t_idx[pair_t]), as_tuple=True)[0]  # one per target, in order
        self.slots = torch.where(k < deg[None], first[None] + k, self_pair[None])  # (K, t)
        kinds = model.variables.is_categorical
        is_cat = torch.as_tensor(kinds, device=dev)[pair_j]
        pos = torch.full((d,), -1, dtype=torch.long, device=dev)
        pos[model.cat_cols] = torch.arange(len(model.cat_cols), device=dev)
        pos[model.cont_cols] = torch.arange(len(model.cont_cols), device=dev)
        self.compact = compact
        if compact:  # inputs addressed by their position among the targets
            where = torch.full((d,), -1, dtype=torch.long, device=dev)
            where[t_idx] = torch.arange(len(t_idx), device=dev)
            if bool((where[pair_j] < 0).any()):
                raise ValueError("compact CausalView needs targets that contain all their parents")
        self.cat_pairs = is_cat.nonzero().squeeze(-1)
        self.cont_pairs = (~is_cat).nonzero().squeeze(-1)
        ct, cj = pair_t[self.cat_pairs], pair_j[self.cat_pairs]
        self.cat_inputs = where[cj] if compact else cj
        self.cat_table = model.cat_table[pos[cj], t_idx[ct]] if len(ct) else None  # (n, C, H)
        kt, kj = pair_t[self.cont_pairs], pair_j[self.cont_pairs]
        self.cont_inputs = where[kj] if compact else kj
        self.cont_w = [w[pos[kj], t_idx[kt]] for w in model.cont_w] if len(kt) else []
        self.cont_b = [b[pos[kj], t_idx[kt]] for b in model.cont_b] if len(kt) else []
        self.n_pairs = len(pair_t)
        self.has_action = rows[:, d]  # (t,)
        self.any_action, self.all_action = bool(self.has_action.any()), bool(self.has_action.all())
        if model.action.categorical:
            self.act_table = model.act_table[:, t_idx]  # (A, t, H)
        else:
            self.act_w = [w[t_idx] for w in model.act_w]
            self.act_b = [b[t_idx] for b in model.act_b]
        self.head_w = [w[t_idx] for w in model.head_w]
        self.head_b = [b[t_idx] for b in model.head_b]

    @property
    def t(self) -> int:
        return len(self.targets)

    def predict(self, x: Tensor, a: Tensor) -> Tensor:
        """x (*batch, d, P), a (*batch, A) (broadcasting) -> params (*batch', t, 2P)."""
        return self.layout.make_params(self._raw(x, a), x if self.compact else x[..., self.targets, :])

    def predict_mean(self, x: Tensor, a: Tensor) -> Tensor:
        """Mean next encoding (*batch', t, P) (= expected(predict(x, a))) without building params."""
        return self.layout.mean_from_raw(self._raw(x, a), x if self.compact else x[..., self.targets, :])

    def _raw(self, x: Tensor, a: Tensor) -> Tensor:
        m = self.model
        H, t = m.feature_width, self.t
        batch = x.shape[:-2]
        parts = []
        if self.cat_table is not None:
            C = m.cat_in_width
            v = x[..., self.cat_inputs, :C].reshape(-1, len(self.cat_inputs), C).transpose(0, 1)
            parts.append(torch.bmm(v, self.cat_table))  # (n, B, H)
        if self.cont_w:
            Dc = m.cont_in_width
            v = x[..., self.cont_inputs, :Dc].reshape(-1, len(self.cont_inputs), Dc).transpose(0, 1)
            parts.append(_run_stack(v, self.cont_w, self.cont_b))
        pairs = parts[0] if len(parts) == 1 else torch.cat(parts, 0)
        if len(parts) > 1:  # order pairs as (cat pairs, cont pairs) -> original pair order
            order = torch.cat([self.cat_pairs, self.cont_pairs])
            pairs = torch.empty_like(pairs).index_copy_(0, order, pairs)
        agg = pairs[self.slots].amax(0).view(t, *batch, H)  # (t, *batch, H)
        if self.any_action:
            act = FactoredView.action_features(self, a)[0]  # (t, *batch_a, H)
            if not self.all_action:
                act = act.masked_fill(~self.has_action.view(t, *([1] * (act.dim() - 1))), float("-inf"))
            agg = torch.maximum(agg, act)
        return FactoredView.heads(self, agg)


class DynamicsModel(nn.Module):
    """What every dynamics network gives through its `view()`: the prediction and the training loss."""

    def view(self, targets: Tensor | None = None, inputs: Tensor | None = None):
        raise NotImplementedError

    def predict(self, x: Tensor, a: Tensor, mask: Tensor | None = None) -> Tensor:
        """x (*batch, d, P), a (*batch, A), mask None (full) or (d, J) / (B, d, J) -> (*batch, d, 2P)."""
        return self.view().predict(x, a, mask)

    def loss(self, xs: Tensor, actions: Tensor, causal_mask: Tensor,
             modes: tuple[str, ...] = ("full", "masked", "causal"),
             out: dict | None = None) -> tuple[Tensor, dict[str, Tensor]]:
        return dynamics_loss(self, xs, actions, causal_mask, modes, out)


class FactoredDynamics(DynamicsModel):
    """Stacked per-(target, input) extractors, max aggregation, per-target heads."""

    has_mask = True

    def __init__(self, variables: Variables, action: Variable, feature_dims=(64, 64), head_dims=(64,),
                 logstd_min: float = -10.0, logstd_max: float = 2.0, drop_action: bool = False):
        super().__init__()
        self.variables, self.action = variables, action
        self.drop_action = bool(drop_action)  # the masked mode may drop the action too
        self.d = d = len(variables)
        self.layout = D.VariableLayout(variables, logstd_min, logstd_max)
        H = self.feature_width = int(feature_dims[-1])
        self.register_buffer("cat_cols", torch.as_tensor(variables.categorical_indices, dtype=torch.long))
        self.register_buffer("cont_cols", torch.as_tensor(variables.continuous_indices, dtype=torch.long))
        n_cat, n_cont = len(self.cat_cols), len(self.cont_cols)
        # categorical input j, target i, class c -> feature: (n_cat, d, C, H), C the most classes
        self.cat_in_width = int(variables.classes[variables.categorical_indices].max()) if n_cat else 0
        self.cat_table = _init_stack((n_cat, d, self.cat_in_width, H), 1)
        self.cont_in_width = int(variables.dims[variables.continuous_indices].max()) if n_cont else 0
        cw, cb = _mlp_stack(n_cont * d, [self.cont_in_width, *feature_dims]) if n_cont else ([], [])
        self.cont_w = nn.ParameterList([nn.Parameter(w.data.view(n_cont, d, *w.shape[1:])) for w in cw])
        self.cont_b = nn.ParameterList([nn.Parameter(b.data.view(n_cont, d, *b.shape[1:])) for b in cb])
        if action.categorical:
            self.act_table = _init_stack((action.classes, d, H), 1)
        else:
            self.act_w, self.act_b = _mlp_stack(d, [action.dim, *feature_dims])
        self.head_w, self.head_b = _mlp_stack(d, [H, *head_dims, self.layout.param_width])

    VIEW_INDEXES = 16  # (targets, inputs) selections kept, the newest first

    def _apply(self, fn, recurse=True):
        out = super()._apply(fn, recurse)
        self.layout.to(self.cat_cols.device)
        self._view_indexes = []  # their index tensors are on the old device
        return out

    def view_index(self, targets: Tensor | None = None, inputs: Tensor | None = None) -> ViewIndex:
        """The `ViewIndex` of a selection, kept per (targets, inputs) objects: callers that view the
        same selection repeatedly pass the same tensors (an objective keeps its own)."""
        indexes = self.__dict__.setdefault("_view_indexes", [])
        for index in indexes:
            if index.given[0] is targets and index.given[1] is inputs:
                return index
        index = ViewIndex(self, targets, inputs)
        self._view_indexes = [index] + indexes[:self.VIEW_INDEXES - 1]
        return index

    def view(self, targets: Tensor | None = None, inputs: Tensor | None = None) -> FactoredView:
        return FactoredView(self, targets, inputs)

    def causal_view(self, mask: Tensor, targets: Tensor | None = None, compact: bool = False) -> CausalView:
        return CausalView(self, mask, targets, compact)



def random_drop_mask(B: int, d: int, device, include_action: bool = False) -> Tensor:
    """`masked` mode: for every sample and target one state input (possibly itself) is dropped;
    the action is never dropped in training (CDL) unless `include_action`, then it is one of the
    d + 1 candidates. -> bool (B, d, d+1).

    Without action drops the model never predicts without the action, so the CMI of the action
    column is inflated for every target whose head came to rely on the action's feature: on a
    planted latent process, near-deterministic continuous targets that ignore the action got
    action CMIs of 0.2-0.5 nats (tests/test_latent_ecl.py)."""
    drop = torch.randint(0, d + 1 if include_action else d, (B, d, 1), device=device)
    mask = torch.ones(B, d, d + 1, dtype=torch.bool, device=device)
    return mask.scatter(2, drop, False)


MODES = ("full", "masked", "causal")


def dynamics_loss(model: FactoredDynamics, xs: Tensor, actions: Tensor, causal_mask: Tensor,
                  modes: tuple[str, ...] = MODES, out: dict | None = None
                  ) -> tuple[Tensor, dict[str, Tensor]]:
    """NLL of the full, masked and causal modes over a multi-step rollout.

    xs (B, T+1, d, P) encodings s_0..s_T; actions (B, T, A); causal_mask bool (d, J) shared or
    (B, d, J) per sample (sco's mask samples). Each mode rolls out its own sampled predictions
    (straight-through), as CDL does. Loss = sum over modes, steps and variables of the NLL, mean
    over the batch. `modes` picks a subset (e.g. ("full", "causal") when only mask logits learn). If
    `out` is a dict it receives "<mode>_nll": the detached one-step NLL (B, d) of each mode."""
    B, T = actions.shape[:2]
    d, M = model.d, len(modes)
    view = model.view()
    x = xs[:, 0]
    total, logs = 0.0, {}
    for k in range(T):
        drop = random_drop_mask(B, d, xs.device, model.drop_action)
        if k == 0:
            # features once, shared by the modes; one aggregation per mode
            groups = view.groups(x, actions[:, 0])
            shared = {"full": None, "masked": drop, "causal": causal_mask}
            agg = torch.cat([view.aggregate(groups, shared[m]) for m in modes], 1)  # (d, M B, H)
            x_in = x.repeat(M, 1, 1)
        else:
            # each mode continues from its own prediction: a stacked (M B) batch, per-sample masks
            per_sample = {"full": torch.ones(B, d, d + 1, dtype=torch.bool, device=xs.device), "masked": drop,
                          "causal": causal_mask.expand(B, d, d + 1)}
            groups = view.groups(x, actions[:, k].repeat(M, 1))
            agg = view.aggregate(groups, torch.cat([per_sample[m] for m in modes], 0))
            x_in = x
        params = view.params(view.heads(agg), x_in)  # (M B, d, 2P)
        target = xs[:, k + 1].repeat(M, 1, 1)
        per_var = D.nll(params, target, model.layout).view(M, B, d)
        if k == 0 and out is not None:
            for m in modes:
                out[f"{m}_nll"] = per_var[modes.index(m)].detach()
        nll = per_var.sum(-1).mean(-1)  # (M,)
        total = total + nll.sum()
        for name, v in zip(modes, nll.detach() / T):  # 0-d tensors: read once per log, not per update
            logs[f"nll_{name}"] = v if k == 0 else logs[f"nll_{name}"] + v
        if k < T - 1:
            x = D.sample(params, model.layout)
    return total, logs
