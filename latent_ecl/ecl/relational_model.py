"""Relational dynamics p(s'^i | M_i ⊙ (s, a)): objects as tokens, pairwise messages, masked per edge.

The factored model (`factored_model.py`) sees each input through its own feature and combines them by
a max, so a relation between inputs (object j sits where the action moves object i, and the cell
beyond j is free) must be learned case by case for every pair of coordinates. This model has the
relation built in: the variables of one `group` form an object, every object has the same layout
(Physical: (x, y); Chemical: (colour, x, y)), and the prediction for a variable of object o is an
interaction network over the objects: one message from every other object k computed from o's and
k's variables, their relative position (per variable of the layout: the difference of the two
class indices as a one-hot, or of the two values), what the action does to each of them and who
they are; the messages are summed, and o's own variables, the action and the sum give o's next value.

The mask keeps the factored model's meaning, per variable and action (the graph ECL scores): an
input a target may not see is absent from everything the target's prediction is computed from. For
that, each input's feature is its own encoding in its own slot of the feature vector (a categorical
input: one-hot and a presence flag; a continuous one: its positive and negative parts and a
presence flag) and zero in every other slot. All entries are >= 0, so the max over the inputs a
target sees is the concatenation of their encodings with zeros where an input is dropped, and the
factored model's aggregation serves unchanged: its modes (full, masked, causal), the `drop` CMI
estimate (the top-2 over inputs), the `permute` estimate and the edge test
(`latent_ecl.ecl.masks`). The relational network is the view's `heads`, one pass per target over
the target's own masked concatenation (vectorised over targets, objects and the batch).

Variables whose groups differ in layout are refused with a clear error (`object_layout`).

Shape legend: B batch (any leading batch dims where noted), d variables, J = d + 1 inputs, t targets
of a view, K objects, L variables per object, W an object's encoding width, H feature width (every
slot), M message width, F action features per object, R relative-position width, O = 2P head output.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from encoders.variables import Variable, Variables
from latent_ecl.ecl import distributions as D
from latent_ecl.ecl.factored_model import DynamicsModel, FactoredView, group_mask
from latent_ecl.errors import ConfigError

ACTION_FEATURES = 16  # F: what the action does to one object, a learned table over the action's encoding


def _encoding_width(v: Variable) -> int:
    """Slot width of an input: one-hot + presence (categorical), positive/negative parts + presence."""
    return v.classes + 1 if v.categorical else 2 * v.dim + 1


def _encode_action(a: Tensor, categorical: bool) -> Tensor:
    """(..., A) action encoding -> (..., slot width) non-negative encoding with the presence flag 1."""
    ones = torch.ones_like(a[..., :1])
    return torch.cat([a, ones] if categorical else [F.relu(a), F.relu(-a), ones], -1)


def object_layout(variables: Variables) -> tuple[list[str], np.ndarray]:
    """The objects of a `Variables` description: (group names in order, var index (K, L)). Every
    group must hold the same kinds and sizes of variables in the same order; else a ConfigError."""
    groups = variables.group_indices()
    names = list(groups)
    members = [groups[g] for g in names]

    def signature(idx: list[int]) -> tuple:
        return tuple(("categorical", variables[i].classes) if variables[i].categorical
                     else ("continuous", variables[i].dim) for i in idx)

    first = signature(members[0])
    for name, idx in zip(names, members):
        if signature(idx) != first:
            raise ConfigError(
                "dynamics.kind=relational needs objects of one layout (every variable group the same "
                f"kinds and sizes of variables, in the same order); group {names[0]!r} has {list(first)} "
                f"but {name!r} has {list(signature(idx))}; use dynamics.kind=factored for these variables")
    return names, np.array(members, np.int64)


class RelationalView(FactoredView):
    """The model restricted to `targets` (t,) and the input columns `inputs` (subset of 0..d): the
    same API as `FactoredView` (groups, aggregate, heads, params, predict, predict_many), which is
    what the losses, the mask learners and the objectives use."""

    def __init__(self, model: RelationalDynamics, targets=None, inputs=None):
        self.model = model
        d = model.d
        dev = model.slot_of.device
        self.targets = torch.arange(d, device=dev) if targets is None else \
            torch.as_tensor(targets, device=dev)
        self.layout = model.layout if targets is None else model.layout.select(self.targets)
        keep = np.ones(d + 1, bool)
        if inputs is not None:  # the selection is found on the host (inputs on a GPU are read once)
            keep[:] = False
            keep[torch.as_tensor(inputs).cpu().numpy()] = True
        self.state_cols = torch.as_tensor(np.flatnonzero(keep[:d]), device=dev)
        self.use_action = bool(keep[d])
        self._action_col = torch.tensor([d], device=dev)
        self.target_obj = model.obj_of[self.targets]  # (t,)
        self.target_pos = model.pos_of[self.targets]  # (t,)

    # -- features: each input's encoding in its own slot -----------------------------------------
    def state_features(self, x: Tensor) -> list[tuple[Tensor, Tensor]]:
        """x (*batch, d, P) -> [(cols (n,), feats (n, t, *batch, H))]: input j's encoding in its slot."""
        if not len(self.state_cols):
            return []
        m = self.model
        enc = m.state_encoding(x)  # (*batch, Hs)
        n, t = len(self.state_cols), self.t
        own = m.slot_of[self.state_cols]  # (n, Hs) bool
        feats = torch.where(own.view(n, *([1] * (enc.dim() - 1)), -1), enc.unsqueeze(0), 0.0)
        pad = m.feature_width - feats.shape[-1]
        feats = F.pad(feats, (0, pad))  # the action's slot: zero
        return [(self.state_cols, feats.unsqueeze(1).expand(n, t, *feats.shape[1:]))]

    def action_features(self, a: Tensor) -> Tensor:
        """a (*batch, A) -> (1, t, *batch, H): the action's encoding in its slot."""
        m = self.model
        enc = _encode_action(a, m.action.categorical)
        f = F.pad(enc, (m.state_width, 0))
        return f.view(1, 1, *f.shape).expand(1, self.t, *f.shape)

    def aggregate(self, groups: list[tuple[Tensor, Tensor]], mask: Tensor | None) -> Tensor:
        """Max over every input a target may see -> (t, *batch, H): the masked concatenation. The
        features are >= 0 and each input's are zero outside its slot, so the max over the kept
        inputs is each group's encodings (the sum of its features) times the kept slots: the same
        values as the factored model's `-inf`-masked max, without an (inputs x targets) tensor."""
        m, t = self.model, self.t
        out = None
        for cols, feats in groups:
            base = feats[:, 0].sum(0)  # (*batch, H): the group's inputs' encodings in their slots
            if mask is not None:
                owner = m.slot_owner[cols].to(base.dtype)  # (n, H)
                kept = group_mask(mask, self.targets, cols).to(base.dtype)  # (n, t) | (n, t, B)
                if kept.dim() == 2:
                    base = base.unsqueeze(0) * (kept.T @ owner).view(t, *([1] * (base.dim() - 1)), -1)
                else:
                    base = base.unsqueeze(0) * torch.einsum("ntb,nh->tbh", kept, owner)
            else:
                base = base.unsqueeze(0).expand(t, *base.shape)
            out = base if out is None else out + base
        return out

    # -- the relational network ------------------------------------------------------------------
    def heads(self, agg: Tensor, shared: tuple[Tensor, Tensor] | None = None) -> Tensor:
        """(t, *batch, H) masked concatenations -> raw head output (*batch, t, O). `shared` = (reps
        (g,), inverse (t,)): targets of one object that see the same inputs get the same messages,
        computed once for their representative (targets[reps[inverse[i]]] stands for target i)."""
        m = self.model
        t, batch = agg.shape[0], agg.shape[1:-1]
        a = agg.reshape(t, -1, agg.shape[-1]).clamp_min(0.0)  # a target with no input at all: -inf -> 0
        K = m.K
        obj = self.target_obj
        if shared is not None:
            a, obj = a[shared[0]], obj[shared[0]]
        g = len(obj)
        rows = torch.arange(g, device=a.device)
        objects = a[..., m.object_index]  # (g, B, K, W)
        own = objects[rows, :, obj]  # (g, B, W)
        act = torch.einsum("tba,akf->tbkf", a[..., m.state_width:], m.act_table)  # (g, B, K, F)
        own_act = act[rows, :, obj]  # (g, B, F)
        rel = m.relative(own, objects)  # (g, B, K, R)
        pre = (m.msg_own(torch.cat([own, own_act], -1)).unsqueeze(2)
               + m.msg_other(torch.cat([objects, act, rel], -1))
               + m.msg_id_own[obj].view(g, 1, 1, -1) + m.msg_id_other.view(1, 1, K, -1))
        others = (torch.arange(K, device=a.device)[None] != obj[:, None])  # (g, K)
        msg = (F.relu(pre) * others.view(g, 1, K, 1)).sum(2)  # (g, B, M)
        if shared is not None:
            own, own_act, msg = own[shared[1]], own_act[shared[1]], msg[shared[1]]
        h = F.relu(m.node_in(torch.cat([own, own_act, msg], -1))
                   + (m.node_id[self.target_obj] + m.node_pos[self.target_pos]).unsqueeze(1))
        h = F.relu(m.node_hidden(h))
        raw = torch.baddbmm(m.out_b[self.target_pos], h, m.out_w[self.target_pos])  # (t, B, O)
        return raw.transpose(0, 1).reshape(*batch, t, raw.shape[-1])


class RelationalCausalView:
    """The model under a fixed hard mask (the planner's rollouts): `predict(x, a)` and
    `predict_mean(x, a)` as `CausalView`'s. `compact=True` (targets closed under the mask's parents,
    e.g. a causal state abstraction): x is (*batch, t, P), the targets' encodings only; the other
    variables are masked out for every target, so they are filled with zeros."""

    def __init__(self, model: RelationalDynamics, mask: Tensor, targets: Tensor | None = None,
                 compact: bool = False):
        d = model.d
        self.model, self.compact = model, compact
        self.view = model.view(targets)
        self.targets, self.layout = self.view.targets, self.view.layout
        rows = mask[self.targets].clone()
        rows[torch.arange(len(self.targets), device=mask.device), self.targets] = True
        self.mask = mask.clone()
        self.mask[self.targets] = rows
        # targets of one object with equal mask rows share their messages (found once, on the host)
        key = torch.cat([self.view.target_obj[:, None], rows.long()], 1).cpu()
        _, inverse = torch.unique(key, dim=0, return_inverse=True)
        reps = torch.zeros(int(inverse.max()) + 1 if len(inverse) else 0, dtype=torch.long)
        reps[inverse] = torch.arange(len(inverse))
        self.shared = (reps.to(mask.device), inverse.to(mask.device))
        if compact:
            inside = torch.zeros(d, dtype=torch.bool, device=mask.device)
            inside[self.targets] = True
            if bool((rows[:, :d] & ~inside[None]).any()):
                raise ValueError("compact causal view needs targets that contain all their parents")

    @property
    def t(self) -> int:
        return len(self.targets)

    def _full(self, x: Tensor) -> Tensor:
        if not self.compact:
            return x
        full = x.new_zeros(*x.shape[:-2], self.model.d, x.shape[-1])
        full[..., self.targets, :] = x
        return full

    def predict(self, x: Tensor, a: Tensor) -> Tensor:
        """x (*batch, d|t, P), a (*batch, A) (broadcasting) -> params (*batch', t, 2P)."""
        full = self._full(x)
        view = self.view
        return view.params(view.heads(view.aggregate(view.groups(full, a), self.mask), self.shared), full)

    def predict_mean(self, x: Tensor, a: Tensor) -> Tensor:
        """Mean next encoding (*batch', t, P)."""
        return D.expected(self.predict(x, a), self.layout)


class RelationalDynamics(DynamicsModel):
    """Objects (variable groups of one layout) as tokens, an interaction network over them, under the
    per-variable mask; `dim` (M) is the width of the messages and of the object update."""

    has_mask = True

    def __init__(self, variables: Variables, action: Variable, dim: int = 64, logstd_min: float = -10.0,
                 logstd_max: float = 2.0, drop_action: bool = False):
        super().__init__()
        names, members = object_layout(variables)
        self.variables, self.action = variables, action
        self.drop_action = bool(drop_action)
        self.d = d = len(variables)
        self.K, self.L = K, L = members.shape
        self.layout = D.VariableLayout(variables, logstd_min, logstd_max)
        widths = np.array([_encoding_width(v) for v in variables])
        offsets = np.concatenate([[0], np.cumsum(widths)])
        self.state_width = int(offsets[-1])
        self.feature_width = self.state_width + _encoding_width(action)
        P, stride = variables.width, 3 * variables.width + 1
        slot_owner = np.zeros((d + 1, self.feature_width), bool)  # input j (the action last) -> its slot
        index = []
        for j, v in enumerate(variables):
            slot_owner[j, offsets[j]:offsets[j + 1]] = True
            base = j * stride
            cols = [base + np.arange(v.classes)] if v.categorical else \
                [base + P + np.arange(v.dim), base + 2 * P + np.arange(v.dim)]
            index.append(np.concatenate(cols + [[base + 3 * P]]))
        slot_owner[d, self.state_width:] = True
        self.register_buffer("slot_owner", torch.as_tensor(slot_owner), persistent=False)
        self.register_buffer("slot_of", torch.as_tensor(slot_owner[:d, :self.state_width]), persistent=False)
        self.register_buffer("encoding_index", torch.as_tensor(np.concatenate(index), dtype=torch.long),
                             persistent=False)
        columns = [np.concatenate([np.arange(offsets[j], offsets[j + 1]) for j in row]) for row in members]
        self.register_buffer("object_index", torch.as_tensor(np.stack(columns), dtype=torch.long),
                             persistent=False)  # (K, W) feature columns of each object's variables
        obj_of, pos_of = np.zeros(d, np.int64), np.zeros(d, np.int64)
        for k, row in enumerate(members):
            obj_of[row], pos_of[row] = k, np.arange(L)
        self.register_buffer("obj_of", torch.as_tensor(obj_of), persistent=False)
        self.register_buffer("pos_of", torch.as_tensor(pos_of), persistent=False)
        self._relative_parts(variables, members[0], offsets)
        W, M, Fa, R, O = int(widths[members[0]].sum()), int(dim), ACTION_FEATURES, self.rel_width, \
            self.layout.param_width
        Aw = _encoding_width(action)
        self.act_table = nn.Parameter(torch.randn(Aw, K, Fa) / Aw ** 0.5)
        self.msg_own = nn.Linear(W + Fa, M)
        self.msg_other = nn.Linear(W + Fa + R, M, bias=False)
        self.msg_id_own = nn.Parameter(torch.zeros(K, M))
        self.msg_id_other = nn.Parameter(torch.zeros(K, M))
        self.node_in = nn.Linear(W + Fa + M, M)
        self.node_id = nn.Parameter(torch.zeros(K, M))
        self.node_pos = nn.Parameter(torch.zeros(L, M))
        self.node_hidden = nn.Linear(M, M)
        self.out_w = nn.Parameter(torch.randn(L, M, O) / M ** 0.5 * 0.1)
        self.out_b = nn.Parameter(torch.zeros(L, 1, O))

    def _relative_parts(self, variables: Variables, first: np.ndarray, offsets: np.ndarray) -> None:
        """Where each layout position's encoding sits in an object's encoding, and the fixed map from
        a categorical pair's outer product to the one-hot of the class difference."""
        self.rel_parts = []  # (categorical, start, size) within the object encoding
        start, width = 0, 0
        for j in first:
            v = variables[int(j)]
            size = v.classes if v.categorical else v.dim
            self.rel_parts.append((v.categorical, start, size))
            start += _encoding_width(v)
            width += 2 * size - 1 if v.categorical else size + 1
        self.rel_width = width
        for p, (categorical, _, C) in enumerate(self.rel_parts):
            if categorical:
                diff = torch.zeros(C * C, 2 * C - 1)
                own, other = np.divmod(np.arange(C * C), C)
                diff[np.arange(C * C), other - own + C - 1] = 1.0
                self.register_buffer(f"diff_{p}", diff, persistent=False)

    def relative(self, own: Tensor, objects: Tensor) -> Tensor:
        """own (t, B, W), objects (t, B, K, W) -> (t, B, K, R): per layout position, the class
        difference (other - own) one-hot (categorical) or the value difference and a flag that both
        are seen (continuous); zero where either is masked out."""
        parts = []
        for p, (categorical, s, size) in enumerate(self.rel_parts):
            if categorical:
                outer = own[..., None, s:s + size, None] * objects[..., None, s:s + size]  # (t, B, K, C, C)
                parts.append(outer.flatten(-2) @ getattr(self, f"diff_{p}"))
            else:
                pos, neg, flag = slice(s, s + size), slice(s + size, s + 2 * size), slice(s + 2 * size,
                                                                                     s + 2 * size + 1)
                seen = own[..., None, flag] * objects[..., flag]
                diff = (objects[..., pos] - objects[..., neg]) - (own[..., pos] - own[..., neg])[..., None, :]
                parts += [diff * seen, seen]
        return torch.cat(parts, -1)

    def state_encoding(self, x: Tensor) -> Tensor:
        """x (*batch, d, P) -> (*batch, Hs): every variable's slot encoding, concatenated (one
        gather from [x, relu(x), relu(-x), 1] per variable)."""
        source = torch.cat([x, F.relu(x), F.relu(-x), torch.ones_like(x[..., :1])], -1)  # (*batch, d, 3P+1)
        return source.flatten(-2).index_select(-1, self.encoding_index)

    def _apply(self, fn, recurse=True):
        out = super()._apply(fn, recurse)
        self.layout.to(self.slot_of.device)
        return out

    def view(self, targets: Tensor | None = None, inputs: Tensor | None = None) -> RelationalView:
        return RelationalView(self, targets, inputs)

    def causal_view(self, mask: Tensor, targets: Tensor | None = None, compact: bool = False
                    ) -> RelationalCausalView:
        return RelationalCausalView(self, mask, targets, compact)
