"""Block-structured RSSM.

Every block k has its own GRU state h^k and stochastic state z^k. The prior of block k at t reads
only its declared parents at t-1 (their z, and their h except its own, which is the GRU carry)
plus a_{t-1} if the block sees the action: through its GRU input, or, for a block with
`action_in_head`, through its prior head only (the MLP after the GRU, so h^k keeps no copy of
a_{t-1}; the action then reaches later steps through z^k alone). The posterior of block k reads
h^k_t and the shared image embedding e_t. All blocks run in ONE set of dense matmuls whose weights
are masked by the block structure (`BlockLinear`), so a four-block model costs what a one-block
model of the same total size costs, and masked connections carry exactly zero signal and gradient.

Shape legend: B batch, T time, N flat batch, E embedding, A action dims, D total deter,
S total stochastic variables, C classes, Z = S·C (discrete) or S (Gaussian) stoch features,
P posterior/prior params per step (S·C logits, or 2·S mean/raw-std), X = D + Z features.
A "state" is a dict {"deter": (..., D'), "stoch": (..., Z')} in the layout of a block subset
(all blocks unless a subset was asked for); subsets keep layout order, deter first.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from encoders.distributions import Gaussian, OneHotST, categorical_kl, gaussian_kl, unimix_logits
from encoders.layouts import Block, closure
from encoders.networks import BlockLinear, BlockNorm
from encoders.variables import Variable, Variables

GRANULARITIES = ("slot", "block")


def h_chunks(deter: int, chunk: int) -> list[int]:
    """Sizes of the variables a block's GRU state of `deter` values is cut into (one if chunk <= 0)."""
    if chunk <= 0 or chunk >= deter:
        return [deter]
    return [chunk] * (deter // chunk) + ([deter % chunk] if deter % chunk else [])


def _ranges(sizes: list[int]) -> list[np.ndarray]:
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    return [np.arange(offsets[i], offsets[i + 1]) for i in range(len(sizes))]


@dataclass
class StepWeights:
    """Masked (and, for a block subset, sliced) weights for stepping the core many times."""
    in_w: Tensor
    in_b: Tensor
    in_norm: tuple
    gru_w: Tensor
    gru_b: Tensor
    gru_norm: tuple
    prior_w: Tensor
    prior_b: Tensor
    prior_norm: tuple
    prior_out_w: Tensor
    prior_out_b: Tensor
    blocks: tuple[str, ...]


class BlockRSSM(nn.Module):
    def __init__(self, blocks: tuple[Block, ...], action_dim: int, embed_dim: int, classes: int = 32,
                 discrete: bool = True, unimix: float = 0.01, min_std: float = 0.1):
        super().__init__()
        self.blocks = tuple(blocks)
        self.names = tuple(b.name for b in blocks)
        for b in blocks:
            unknown = [p for p in b.parents if p not in self.names]
            if unknown:
                raise ValueError(f"block {b.name!r}: unknown parent(s) {unknown}; blocks: {list(self.names)}")
            if b.action_in_head and not b.sees_action:
                raise ValueError(f"block {b.name!r}: action_in_head needs sees_action")
        self.action_dim, self.embed_dim = action_dim, embed_dim
        self.classes, self.discrete, self.unimix, self.min_std = classes, discrete, unimix, min_std
        K = len(blocks)
        zk = [b.stoch * classes if discrete else b.stoch for b in blocks]
        pk = [b.stoch * classes if discrete else 2 * b.stoch for b in blocks]
        self.deter_idx = _ranges([b.deter for b in blocks])
        self.z_idx = _ranges(zk)
        self.var_idx = _ranges([b.stoch for b in blocks])
        self.hidden_idx = _ranges([b.hidden for b in blocks])
        self.param_idx = _ranges(pk)
        D, Z, Hd, P = sum(b.deter for b in blocks), sum(zk), sum(b.hidden for b in blocks), sum(pk)
        self.deter_dim, self.stoch_dim, self.hidden_dim, self.param_dim = D, Z, Hd, P
        self.num_vars = sum(b.stoch for b in blocks)
        self.feat_dim = D + Z
        col = {n: k for k, n in enumerate(self.names)}

        # Input layer: [z (Z) | h (D) | a (A)] -> hidden; block k reads its parents.
        m_in = torch.zeros(Z + D + action_dim, Hd)
        for k, b in enumerate(blocks):
            cols = self.hidden_idx[k]
            for p in b.parents:
                j = col[p]
                m_in[np.ix_(self.z_idx[j], cols)] = 1
                if j != k:
                    m_in[np.ix_(Z + self.deter_idx[j], cols)] = 1
            if b.sees_action and not b.action_in_head:
                m_in[Z + D:, cols] = 1
        # GRU: [hidden (Hd) | h (D)] -> [reset (D) | cand (D) | update (D)]; block-diagonal.
        m_gru = torch.zeros(Hd + D, 3 * D)
        for k in range(K):
            for g in range(3):
                cols = g * D + self.deter_idx[k]
                m_gru[np.ix_(self.hidden_idx[k], cols)] = 1
                m_gru[np.ix_(Hd + self.deter_idx[k], cols)] = 1
        m_prior = self._block_diag(self.deter_idx, self.hidden_idx, D, Hd)
        m_out = self._block_diag(self.hidden_idx, self.param_idx, Hd, P)
        m_post = torch.cat([m_prior, torch.ones(embed_dim, Hd)], 0)  # [h (D) | e (E)] -> hidden
        self.in_layer, self.gru = BlockLinear(m_in), BlockLinear(m_gru)
        self.prior_hidden, self.prior_out = BlockLinear(m_prior), BlockLinear(m_out)
        self.post_hidden, self.post_out = BlockLinear(m_post), BlockLinear(m_out)
        # a (A) -> prior hidden (Hd), the action's path into the prior head. Built only when a
        # block takes it, so a model without one has exactly the parameters it had before.
        self.action_in_head = any(b.action_in_head for b in blocks)
        if self.action_in_head:
            m_head = torch.zeros(action_dim, Hd)
            for k, b in enumerate(blocks):
                if b.action_in_head:
                    m_head[:, self.hidden_idx[k]] = 1
            self.prior_action = BlockLinear(m_head, bias=False)

        hidden_groups = self._groups(self.hidden_idx, Hd)
        deter_groups = self._groups(self.deter_idx, D)
        self.in_norm = BlockNorm(hidden_groups)
        self.gru_norm = BlockNorm(deter_groups.repeat(3))
        self.prior_norm = BlockNorm(hidden_groups)
        self.post_norm = BlockNorm(hidden_groups)
        # the norms' groups on the host (not buffers: `.to()` leaves them), for the subsets' norms
        self._norm_groups = {"in_norm": hidden_groups, "gru_norm": deter_groups.repeat(3),
                             "prior_norm": hidden_groups, "post_norm": hidden_groups}
        self.register_buffer("var_member", F.one_hot(self._groups(self.var_idx, self.num_vars), K).float())
        self._subset_cache: dict = {}
        # which input rows of the GRU input layer are block j's (its z and h; the action rows are
        # none's) and which hidden units block k's: the cross-block read weights' norms in two matmuls
        row_block = torch.full((Z + D + action_dim,), K, dtype=torch.long)
        for k in range(K):
            row_block[torch.as_tensor(self.z_idx[k])] = k
            row_block[Z + torch.as_tensor(self.deter_idx[k])] = k
        self.register_buffer("in_row_member", F.one_hot(row_block, K + 1)[:, :K].float(), persistent=False)
        cross = torch.zeros(K, K)
        for k, b in enumerate(blocks):
            for p in b.parents:
                if p != b.name:
                    cross[col[p], k] = 1
        self.register_buffer("cross_parents", cross, persistent=False)  # (source j, target k)

    # -- structure helpers ------------------------------------------------------------------------
    @staticmethod
    def _block_diag(rows: list[np.ndarray], cols: list[np.ndarray], n_rows: int, n_cols: int) -> Tensor:
        m = torch.zeros(n_rows, n_cols)
        for r, c in zip(rows, cols):
            m[np.ix_(r, c)] = 1
        return m

    @staticmethod
    def _groups(ranges: list[np.ndarray], n: int) -> Tensor:
        g = torch.zeros(n, dtype=torch.long)
        for k, r in enumerate(ranges):
            g[r] = k
        return g

    def variables(self, granularity: str = "slot", h_chunk: int = 0) -> Variables:
        """The latent state as ECL's variables, grouped by block (layout order).

        slot:  per block, one variable `{block}.z{j}` per stochastic slot (categorical with
               `classes` classes, or a 1-D continuous one for Gaussian latents), then its GRU state
               h as one continuous `{block}.h` (z alone is not Markov, h carries the memory) or,
               with `h_chunk` > 0, as `{block}.h0`, `{block}.h1`, ... of at most h_chunk values each.
        block: one continuous variable `{block}` per block, [h, z] (z as one-hot features).
        """
        if granularity not in GRANULARITIES:
            raise ValueError(f"unknown latent granularity {granularity!r}; "
                             f"valid: {', '.join(GRANULARITIES)}")
        items = []
        for b in self.blocks:
            if granularity == "block":
                dim = b.deter + b.stoch * (self.classes if self.discrete else 1)
                items.append(Variable(b.name, "continuous", dim=dim, group=b.name))
                continue
            for j in range(b.stoch):
                name = f"{b.name}.z{j}"
                kind = {"kind": "categorical", "classes": self.classes} if self.discrete else \
                    {"kind": "continuous", "dim": 1}
                items.append(Variable(name, group=b.name, **kind))
            for k, dim in enumerate(h_chunks(b.deter, h_chunk)):
                name = f"{b.name}.h" if h_chunk <= 0 else f"{b.name}.h{k}"
                items.append(Variable(name, "continuous", dim=dim, group=b.name))
        return Variables(items)

    def subset_index(self, source: tuple[str, ...], target: tuple[str, ...],
                     device=None) -> dict[str, Tensor]:
        """Indices into a `source`-layout state of the `target` blocks' deter and stoch parts (both
        subsets in layout order, target within source)."""
        source = tuple(b for b in self.names if b in source)
        target = tuple(b for b in self.names if b in target)
        missing = [b for b in target if b not in source]
        if missing:
            raise ValueError(f"blocks {missing} are not in the state's layout {source}")
        zk = self.classes if self.discrete else 1
        deter, stoch, d0, z0 = [], [], 0, 0
        for name in source:
            b = self.block(name)
            if name in target:
                deter.append(np.arange(d0, d0 + b.deter))
                stoch.append(np.arange(z0, z0 + b.stoch * zk))
            d0, z0 = d0 + b.deter, z0 + b.stoch * zk
        device = device or self.var_member.device
        return {"deter": torch.as_tensor(np.concatenate(deter), device=device),
                "stoch": torch.as_tensor(np.concatenate(stoch), device=device)}

    def block(self, name: str) -> Block:
        if name not in self.names:
            raise KeyError(f"unknown block {name!r}; blocks: {', '.join(self.names)}")
        return self.blocks[self.names.index(name)]

    def _sub(self, blocks: tuple[str, ...], device) -> dict[str, Tensor]:
        """Index tensors selecting a block subset from every full-layout axis (cached)."""
        key = (blocks, str(device))
        if key not in self._subset_cache:
            ks = [self.names.index(b) for b in blocks]
            cat = lambda rs: torch.as_tensor(np.concatenate([rs[k] for k in ks]), device=device)  # noqa: E731
            deter, z = cat(self.deter_idx), cat(self.z_idx)
            hidden, params = cat(self.hidden_idx), cat(self.param_idx)
            D, Z = self.deter_dim, self.stoch_dim
            action = torch.arange(Z + D, Z + D + self.action_dim, device=device)
            self._subset_cache[key] = {
                "deter": deter, "z": z, "hidden": hidden, "params": params,
                "in_rows": torch.cat([z, Z + deter, action]),
                "gru_rows": torch.cat([hidden, self.hidden_dim + deter]),
                "gates": torch.cat([deter, D + deter, 2 * D + deter]),
                "features": torch.cat([deter, D + z]),
            }
        return self._subset_cache[key]

    def _norm_args(self, name: str, blocks: tuple[str, ...] | None = None, part: str = "hidden") -> tuple:
        """(weight, bias, average, member_t, pattern) of the norm `name` over the features of the
        subset `blocks` (its `part` of `_sub`: "hidden" units or the GRU's "gates"; None: all)."""
        norm = getattr(self, name)
        if blocks is None:
            return (norm.weight, norm.bias, norm.average, norm.member_t, norm.pattern)
        idx = self._sub(blocks, norm.weight.device)[part]
        key = ("norm", name, blocks, str(idx.device))
        if key not in self._subset_cache:  # found once per subset, on the host: no host sync on a GPU
            host_idx = self._sub(blocks, "cpu")[part]
            groups = torch.unique(self._norm_groups[name][host_idx], return_inverse=True)[1]
            member = F.one_hot(groups).float()
            self._subset_cache[key] = ((member / member.sum(0, keepdim=True)).to(idx.device),
                                       member.T.contiguous().to(idx.device), BlockNorm.find_pattern(groups))
        return (norm.weight[idx], norm.bias[idx], *self._subset_cache[key])

    def cross_block_norms(self) -> Tensor:
        """(K, K) Frobenius norms of the weights through which block k's GRU reads block j's z and h
        ([source j, target k]); zero where j is not a parent of k, and on the diagonal."""
        w = self.in_layer.masked_weight()  # (Z + D + A, Hd)
        member_hidden = self.post_norm.average > 0  # (Hd, K): hidden unit -> its block
        squared = self.in_row_member.T @ (w * w) @ member_hidden.float()  # (K, K)
        return torch.sqrt(squared * self.cross_parents + 1e-12) * self.cross_parents

    def closure(self, names: tuple[str, ...]) -> tuple[str, ...]:
        return closure(self.blocks, tuple(names))

    def step_weights(self, blocks: tuple[str, ...] | None = None) -> StepWeights:
        """Weights for prior steps of `blocks` (default all). The subset must be closed under parents."""
        full = blocks is None or tuple(blocks) == self.names
        if not full:
            blocks = tuple(b for b in self.names if b in blocks)
            if self.closure(blocks) != blocks:
                raise ValueError(f"blocks {blocks} are not closed under prior parents; "
                                 f"imagining them needs {self.closure(blocks)}")
        w = {name: getattr(self, name).masked_weight()
             for name in ("in_layer", "gru", "prior_hidden", "prior_out")}
        b = {name: getattr(self, name).bias for name in ("in_layer", "gru", "prior_hidden", "prior_out")}
        if full:
            return StepWeights(w["in_layer"], b["in_layer"], self._norm_args("in_norm"),
                               w["gru"], b["gru"], self._norm_args("gru_norm"),
                               w["prior_hidden"], b["prior_hidden"], self._norm_args("prior_norm"),
                               w["prior_out"], b["prior_out"], self.names)
        s = self._sub(blocks, w["gru"].device)
        return StepWeights(
            w["in_layer"][s["in_rows"]][:, s["hidden"]], b["in_layer"][s["hidden"]],
            self._norm_args("in_norm", blocks),
            w["gru"][s["gru_rows"]][:, s["gates"]], b["gru"][s["gates"]],
            self._norm_args("gru_norm", blocks, "gates"),
            w["prior_hidden"][s["deter"]][:, s["hidden"]], b["prior_hidden"][s["hidden"]],
            self._norm_args("prior_norm", blocks),
            w["prior_out"][s["hidden"]][:, s["params"]], b["prior_out"][s["params"]], blocks)

    # -- one step ---------------------------------------------------------------------------------
    def initial(self, batch: int, device, blocks: tuple[str, ...] | None = None) -> dict[str, Tensor]:
        blocks = self.names if blocks is None else blocks
        d = sum(self.block(b).deter for b in blocks)
        z = sum(self.block(b).stoch * (self.classes if self.discrete else 1) for b in blocks)
        return {"deter": torch.zeros(batch, d, device=device), "stoch": torch.zeros(batch, z, device=device)}

    def _core(self, w: StepWeights, deter: Tensor, stoch: Tensor, action: Tensor) -> Tensor:
        """GRU update of every block in `w.blocks`: (N, D'), (N, Z'), (N, A) -> (N, D')."""
        x = torch.addmm(w.in_b, torch.cat([stoch, deter, action], -1), w.in_w)
        x = F.silu(self.in_norm(x, *w.in_norm))
        gates = self.gru_norm(torch.addmm(w.gru_b, torch.cat([x, deter], -1), w.gru_w), *w.gru_norm)
        reset, cand, update = gates.chunk(3, -1)
        cand = torch.tanh(torch.sigmoid(reset) * cand)
        update = torch.sigmoid(update - 1.0)
        return update * cand + (1 - update) * deter

    def _prior_params(self, w: StepWeights, deter: Tensor, action: Tensor) -> Tensor:
        """Prior params (N, P') of the blocks in `w` from their GRU states (N, D') and, for blocks
        with `action_in_head`, a_{t-1} (N, A); the action is unused otherwise."""
        x = deter @ w.prior_w + w.prior_b
        if self.action_in_head:
            head_w = self.prior_action.masked_weight()  # (A, Hd)
            if w.blocks != self.names:
                head_w = head_w[:, self._sub(w.blocks, head_w.device)["hidden"]]
            x = x + action @ head_w
        x = F.silu(self.prior_norm(x, *w.prior_norm))
        return x @ w.prior_out_w + w.prior_out_b

    def dist(self, params: Tensor, blocks: tuple[str, ...] | None = None):
        """Distribution of (..., P') params of `blocks` (default all): OneHotST over (..., S', C)
        or Gaussian over (..., S')."""
        if self.discrete:
            return OneHotST(params.reshape(*params.shape[:-1], -1, self.classes))
        mean_idx, std_idx = self._gauss_split(self.names if blocks is None else tuple(blocks), params.device)
        return Gaussian(params[..., mean_idx], F.softplus(params[..., std_idx]) + self.min_std)

    def _gauss_split(self, blocks: tuple[str, ...], device) -> tuple[Tensor, Tensor]:
        """Gaussian params are laid out per block as [mean_k, raw_std_k]: indices of each half."""
        key = ("gauss", blocks, str(device))
        if key not in self._subset_cache:
            mean_idx, std_idx, offset = [], [], 0
            for name in blocks:
                n = self.block(name).stoch
                mean_idx.append(np.arange(offset, offset + n))
                std_idx.append(np.arange(offset + n, offset + 2 * n))
                offset += 2 * n
            self._subset_cache[key] = (torch.as_tensor(np.concatenate(mean_idx), device=device),
                                       torch.as_tensor(np.concatenate(std_idx), device=device))
        return self._subset_cache[key]

    def _mix(self, params: Tensor) -> Tensor:
        """Apply unimix to discrete logits (kept in (..., P) layout)."""
        if not self.discrete:
            return params
        logits = params.reshape(*params.shape[:-1], -1, self.classes)
        return unimix_logits(logits, self.unimix).reshape(params.shape)

    def _sample(self, params: Tensor, sample: bool = True, blocks: tuple[str, ...] | None = None) -> Tensor:
        d = self.dist(params, blocks)
        z = d.sample() if sample else d.mode()
        return z.reshape(*params.shape[:-1], -1)

    def img_step(self, w: StepWeights, state: dict[str, Tensor], action: Tensor,
                 sample: bool = True) -> dict[str, Tensor]:
        """Prior step of the blocks in `w` (layout of `w.blocks`): returns the next state."""
        deter = self._core(w, state["deter"], state["stoch"], action)
        prior = self._mix(self._prior_params(w, deter, action))
        return {"deter": deter, "stoch": self._sample(prior, sample, w.blocks), "prior": prior}

    def obs_step(self, state: dict[str, Tensor], action: Tensor, embed: Tensor, is_first: Tensor,
                 sample: bool = True) -> dict[str, Tensor]:
        """One posterior step of all blocks (acting): (N, ...) -> next state."""
        out = self.observe(embed[:, None], action[:, None], is_first[:, None], state, sample)
        return {k: v[:, 0] for k, v in out.items()}

    # -- sequences --------------------------------------------------------------------------------
    def observe(self, embed: Tensor, action: Tensor, is_first: Tensor,
                state: dict[str, Tensor] | None = None, sample: bool = True) -> dict[str, Tensor]:
        """Filter a sequence: embed (B, T, E), action (B, T, A) = a_{t-1}, is_first (B, T).

        Returns deter (B, T, D), stoch (B, T, Z), post and prior params (B, T, P) (unimixed).
        """
        B, T = embed.shape[:2]
        w = self.step_weights()
        w_post = self.post_hidden.masked_weight()
        w_post_h, w_post_e = w_post[:self.deter_dim], w_post[self.deter_dim:]
        embed_proj = embed @ w_post_e + self.post_hidden.bias  # (B, T, Hd)
        post_out_w = self.post_out.masked_weight()
        post_norm = self._norm_args("post_norm")
        if state is None:
            state = self.initial(B, embed.device)
        deter, stoch = state["deter"], state["stoch"]
        keep_all = (~is_first.bool()).float().unsqueeze(-1)  # (B, T, 1)
        deters, stochs, posts = [], [], []
        for t in range(T):
            keep = keep_all[:, t]
            deter = self._core(w, deter * keep, stoch * keep, action[:, t] * keep)
            hidden = F.silu(self.post_norm(deter @ w_post_h + embed_proj[:, t], *post_norm))
            post = self._mix(torch.addmm(self.post_out.bias, hidden, post_out_w))
            stoch = self._sample(post, sample)
            deters.append(deter)
            stochs.append(stoch)
            posts.append(post)
        deter = torch.stack(deters, 1)
        prev_action = (action * keep_all).reshape(B * T, -1)  # zero at episode starts, as in the loop
        prior = self._mix(self._prior_params(w, deter.reshape(B * T, -1), prev_action)).reshape(B, T, -1)
        return {"deter": deter, "stoch": torch.stack(stochs, 1), "post": torch.stack(posts, 1),
                "prior": prior}

    def local_step(self, post: dict[str, Tensor], embed: Tensor, action: Tensor, is_first: Tensor
                   ) -> dict[str, Tensor]:
        """The filter's every step recomputed at once from sg(state_{t-1}) and sg(e_t): deter (B, T, D) and
        stoch (B, T, Z) equal to `post`'s (the filter's output for embed (B, T, E), action (B, T, A),
        is_first (B, T)), but a gradient into block k's part reaches only block k's own weights (its
        GRU, including the weights that read its parents, and its posterior head): never another
        block's state, an earlier step, or the encoder. What a term that pushes a block to forget
        something (an adversary) should train: with the filter's own states, under a layout whose
        priors read other blocks, the reversed gradient also pushes those blocks to forget it."""
        B, T = embed.shape[:2]
        w = self.step_weights()
        keep = (~is_first.bool()).float().unsqueeze(-1).reshape(B * T, 1)
        # the filter starts every sequence from zeros
        prev = {k: torch.cat([torch.zeros_like(post[k][:, :1]), post[k][:, :-1]], 1).detach()
                .reshape(B * T, -1) for k in ("deter", "stoch")}
        deter = self._core(w, prev["deter"] * keep, prev["stoch"] * keep, action.reshape(B * T, -1) * keep)
        w_post = self.post_hidden.masked_weight()
        hidden = deter @ w_post[:self.deter_dim] + embed.detach().reshape(B * T, -1) @ w_post[self.deter_dim:]
        hidden = F.silu(self.post_norm(hidden + self.post_hidden.bias, *self._norm_args("post_norm")))
        params = self._mix(torch.addmm(self.post_out.bias, hidden, self.post_out.masked_weight()))
        stoch = post["stoch"].detach().reshape(B * T, -1)
        if self.discrete:
            probs = torch.softmax(params.reshape(B * T, -1, self.classes), -1).reshape(B * T, -1)
            moved = probs - probs.detach()  # the straight-through path of a sample, through this head
        else:
            filtered, local = self.dist(post["post"].reshape(B * T, -1)), self.dist(params)
            noise = ((stoch - filtered.mean) / filtered.std).detach()
            sample = local.mean + local.std * noise
            moved = sample - sample.detach()
        return {"deter": deter.reshape(B, T, -1), "stoch": (stoch + moved).reshape(B, T, -1)}

    # -- features and KL ---------------------------------------------------------------------------
    def features(self, state: dict[str, Tensor]) -> Tensor:
        """(..., D') + (..., Z') -> (..., X') in the state's own layout."""
        return torch.cat([state["deter"], state["stoch"]], -1)

    def select(self, state: dict[str, Tensor], blocks: tuple[str, ...]) -> dict[str, Tensor]:
        """Full-layout state -> the layout of the block subset `blocks` (layout order)."""
        blocks = tuple(b for b in self.names if b in blocks)
        if blocks == self.names:
            return {"deter": state["deter"], "stoch": state["stoch"]}
        s = self._sub(blocks, state["deter"].device)
        return {"deter": state["deter"][..., s["deter"]], "stoch": state["stoch"][..., s["z"]]}

    def feature_index(self, blocks: tuple[str, ...], device=None) -> Tensor:
        """Indices into full-layout features (D + Z) of the subset's features."""
        blocks = tuple(b for b in self.names if b in blocks)
        return self._sub(blocks, device or self.var_member.device)["features"]

    def feature_dim(self, blocks: tuple[str, ...]) -> int:
        return sum(self.block(b).deter + self.block(b).stoch * (self.classes if self.discrete else 1)
                   for b in blocks)

    def block_kl(self, post: Tensor, prior: Tensor) -> tuple[Tensor, Tensor]:
        """Per-block KLs for (..., P) params: (dyn, rep), each (..., K).

        dyn = KL(sg(post) || prior) (trains the prior), rep = KL(post || sg(prior))."""
        if self.discrete:
            shape = (*post.shape[:-1], -1, self.classes)
            p, q = post.reshape(shape), prior.reshape(shape)
            dyn = categorical_kl(p.detach(), q)  # (..., S)
            rep = categorical_kl(p, q.detach())
        else:
            dp, dq = self.dist(post), self.dist(prior)
            dyn = gaussian_kl(dp.mean.detach(), dp.std.detach(), dq.mean, dq.std)
            rep = gaussian_kl(dp.mean, dp.std, dq.mean.detach(), dq.std.detach())
        return dyn @ self.var_member, rep @ self.var_member
