"""Block RSSM against per-block references: the masked dense matmuls of the prior step, the filter
and the subset imagination compute what a loop over the blocks (each reading only its declared
parents) computes; plus its variables, index helpers, defaults and errors.

Shape legend: B batch, T time, N flat batch, E embedding, A action dims, D total deter, Z total
stoch features, P prior/posterior params, C classes.
"""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from encoders.layouts import Block, make_layout
from encoders.rssm import BlockRSSM, h_chunks

A, E, C = 2, 6, 3
UNEQUAL = {"ar": 2.0, "an": 1.0, "nr": 1.0, "nn": 1.0}  # unequal block sizes: the unfused norm path


def _rssm(layout="ifactor", discrete=True, strict=False, weights=None, action_input="gru", unimix=0.01):
    """A tiny model with EVERY parameter random, masked-out weight entries included: the masks, not
    zero initial values, must keep blocks apart, and zero initial biases hide no sign error."""
    torch.manual_seed(0)
    blocks = make_layout(layout, 16, 5, 16, strict=strict, block_weights=weights, action_input=action_input)
    rssm = BlockRSSM(blocks, A, E, classes=C, discrete=discrete, unimix=unimix)
    with torch.no_grad():
        for p in rssm.parameters():
            p.copy_(torch.randn_like(p) * 0.5)
    return rssm


def _idx(r):
    return torch.as_tensor(r)


def _ln(x, norm, idx):
    """LayerNorm over x's last dim with the affine parameters of the BlockNorm `norm` at idx."""
    return F.layer_norm(x, x.shape[-1:], norm.weight[idx], norm.bias[idx], norm.eps)


def _ref_core(rssm, deter, stoch, action):
    """GRU step, block by block: block k's input layer reads its parents' z, their h except its own
    and, if it sees the action in its GRU, a_{t-1}. (N, D), (N, Z), (N, A) -> (N, D)."""
    D, Z, Hd = rssm.deter_dim, rssm.stoch_dim, rssm.hidden_dim
    w_in, w_gru = rssm.in_layer.weight, rssm.gru.weight
    out = []
    for k, b in enumerate(rssm.blocks):
        hid, own = _idx(rssm.hidden_idx[k]), _idx(rssm.deter_idx[k])
        x = rssm.in_layer.bias[hid]
        for p in b.parents:
            j = rssm.names.index(p)
            z_j, h_j = _idx(rssm.z_idx[j]), _idx(rssm.deter_idx[j])
            x = x + stoch[:, z_j] @ w_in[z_j][:, hid]
            if j != k:
                x = x + deter[:, h_j] @ w_in[Z + h_j][:, hid]
        if b.sees_action and not b.action_in_head:
            x = x + action @ w_in[Z + D:][:, hid]
        x = F.silu(_ln(x, rssm.in_norm, hid))
        gate_cols = torch.cat([g * D + own for g in range(3)])  # [reset | cand | update] of block k
        gates = x @ w_gru[hid][:, gate_cols] + deter[:, own] @ w_gru[Hd + own][:, gate_cols] \
            + rssm.gru.bias[gate_cols]
        reset, cand, update = _ln(gates, rssm.gru_norm, gate_cols).chunk(3, -1)
        cand = torch.tanh(torch.sigmoid(reset) * cand)
        update = torch.sigmoid(update - 1.0)
        out.append(update * cand + (1 - update) * deter[:, own])
    return torch.cat(out, -1)


def _unimix(rssm, params):
    if not rssm.discrete:
        return params
    probs = torch.softmax(params.reshape(len(params), -1, rssm.classes), -1)
    return torch.log((1 - rssm.unimix) * probs + rssm.unimix / rssm.classes).reshape(params.shape)


def _ref_head(rssm, deter, rows, hidden_layer, norm, out_layer, extra=None):
    """A prior or posterior head, block by block: (N, D) [+ per-block extra input] -> (N, P)."""
    out = []
    for k, b in enumerate(rssm.blocks):
        hid, own, par = _idx(rssm.hidden_idx[k]), _idx(rssm.deter_idx[k]), _idx(rssm.param_idx[k])
        x = deter[:, own] @ hidden_layer.weight[rows[k]][:, hid] + hidden_layer.bias[hid]
        if extra is not None:
            x = x + extra(k, b, hid)
        x = F.silu(_ln(x, norm, hid))
        out.append(x @ out_layer.weight[hid][:, par] + out_layer.bias[par])
    return _unimix(rssm, torch.cat(out, -1))


def _ref_prior(rssm, deter, action):
    def head_action(k, b, hid):
        return action @ rssm.prior_action.weight[:, hid] if b.action_in_head else 0.0
    rows = [_idx(r) for r in rssm.deter_idx]
    return _ref_head(rssm, deter, rows, rssm.prior_hidden, rssm.prior_norm, rssm.prior_out, head_action)


def _ref_post(rssm, deter, embed):
    D = rssm.deter_dim
    rows = [_idx(r) for r in rssm.deter_idx]
    w_e = rssm.post_hidden.weight[D:]  # every block's posterior reads the whole embedding
    return _ref_head(rssm, deter, rows, rssm.post_hidden, rssm.post_norm, rssm.post_out,
                     lambda k, b, hid: embed @ w_e[:, hid])


def _ref_mode(rssm, params):
    """Mode of (N, P) params: one-hot argmax per slot, or each block's mean half [mean_k | raw_std_k]."""
    if rssm.discrete:
        logits = params.reshape(len(params), -1, rssm.classes)
        return F.one_hot(logits.argmax(-1), rssm.classes).float().reshape(len(params), -1)
    return torch.cat([params[:, _idx(rssm.param_idx[k][:b.stoch])] for k, b in enumerate(rssm.blocks)], -1)


def _state(rssm, n=4, seed=1):
    g = torch.Generator().manual_seed(seed)
    return {"deter": torch.randn(n, rssm.deter_dim, generator=g),
            "stoch": torch.randn(n, rssm.stoch_dim, generator=g)}


CASES = {"ifactor": {}, "gaussian": {"discrete": False}, "unequal blocks": {"weights": UNEQUAL},
         "action in the prior head": {"action_input": "prior_head"}, "dreamer": {"layout": "dreamer"},
         "strict, unequal, gaussian": {"strict": True, "weights": UNEQUAL, "discrete": False}}


@pytest.mark.parametrize("case", list(CASES))
def test_prior_step_equals_a_loop_over_blocks_reading_only_their_parents(case):
    rssm = _rssm(**CASES[case])
    state = _state(rssm)
    action = torch.randn(4, A)
    with torch.no_grad():
        nxt = rssm.img_step(rssm.step_weights(), state, action, sample=False)
        deter = _ref_core(rssm, state["deter"], state["stoch"], action)
        prior = _ref_prior(rssm, deter, action)
    torch.testing.assert_close(nxt["deter"], deter, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(nxt["prior"], prior, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(nxt["stoch"], _ref_mode(rssm, prior), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("case", ["ifactor", "gaussian", "action in the prior head"])
def test_observe_equals_a_loop_over_time_that_resets_at_episode_starts(case):
    """The filter from a given state with an episode start mid-sequence: at a start the previous
    state and action are zeroed (also for the prior, which reads a_{t-1} in its head)."""
    rssm = _rssm(**CASES[case])
    B, T = 3, 4
    g = torch.Generator().manual_seed(2)
    embed, action = torch.randn(B, T, E, generator=g), torch.randn(B, T, A, generator=g)
    is_first = torch.zeros(B, T, dtype=torch.bool)
    is_first[0, 2] = is_first[1, 0] = True
    state = _state(rssm, B)
    with torch.no_grad():
        out = rssm.observe(embed, action, is_first, state, sample=False)
        deter, stoch = state["deter"], state["stoch"]
        for t in range(T):
            keep = (~is_first[:, t]).float()[:, None]
            deter = _ref_core(rssm, deter * keep, stoch * keep, action[:, t] * keep)
            post = _ref_post(rssm, deter, embed[:, t])
            stoch = _ref_mode(rssm, post)
            close = dict(atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(out["deter"][:, t], deter, **close)
            torch.testing.assert_close(out["post"][:, t], post, **close)
            torch.testing.assert_close(out["stoch"][:, t], stoch, **close)
            prior = _ref_prior(rssm, deter, action[:, t] * keep)
            torch.testing.assert_close(out["prior"][:, t], prior, **close)


def test_obs_step_is_one_step_of_observe():
    rssm = _rssm()
    state = _state(rssm, 3)
    embed, action, first = torch.randn(3, E), torch.randn(3, A), torch.tensor([False, True, False])
    with torch.no_grad():
        one = rssm.obs_step(state, action, embed, first, sample=False)
        seq = rssm.observe(embed[:, None], action[:, None], first[:, None], state, sample=False)
    assert set(one) == {"deter", "stoch", "post", "prior"}
    for key, value in one.items():
        torch.testing.assert_close(value, seq[key][:, 0])
    torch.manual_seed(5)  # and it samples by default, as observe does
    sampled = rssm.obs_step(state, action, embed, first)["stoch"]
    torch.manual_seed(5)
    torch.testing.assert_close(sampled, rssm.observe(embed[:, None], action[:, None], first[:, None],
                                                     state)["stoch"][:, 0])


def test_img_step_samples_by_default_and_takes_the_mode_with_sample_false():
    rssm = _rssm()
    state = _state(rssm, 64)
    action = torch.randn(64, A)
    w = rssm.step_weights()
    with torch.no_grad():
        mode = rssm.img_step(w, state, action, sample=False)
        draws = [rssm.img_step(w, state, action)["stoch"] for _ in range(2)]
    torch.testing.assert_close(mode["stoch"], _ref_mode(rssm, mode["prior"]))
    assert not torch.equal(draws[0], draws[1])  # 64 x 5 three-way draws: never all equal
    assert not torch.equal(draws[0], mode["stoch"])
    slots = draws[0].reshape(64, -1, C)  # one-hot draws (straight-through: exact up to float noise)
    torch.testing.assert_close(slots, slots.round())
    torch.testing.assert_close(slots.sum(-1), torch.ones(64, 5))


@pytest.mark.parametrize("discrete", [True, False])
def test_observe_with_sample_false_is_deterministic_and_samples_otherwise(discrete):
    rssm = _rssm(discrete=discrete)
    embed, action = torch.randn(8, 3, E), torch.randn(8, 3, A)
    first = torch.zeros(8, 3, dtype=torch.bool)
    with torch.no_grad():
        modes = [rssm.observe(embed, action, first, sample=False)["stoch"] for _ in range(2)]
        draws = [rssm.observe(embed, action, first)["stoch"] for _ in range(2)]
    assert torch.equal(modes[0], modes[1])
    assert not torch.equal(draws[0], draws[1])


def test_observe_without_a_state_starts_from_zeros():
    rssm = _rssm()
    embed, action = torch.randn(2, 3, E), torch.randn(2, 3, A)
    first = torch.zeros(2, 3, dtype=torch.bool)
    zero = rssm.initial(2, "cpu")
    assert zero["deter"].shape == (2, 16) and zero["stoch"].shape == (2, 5 * C)
    assert not zero["deter"].any() and not zero["stoch"].any()
    with torch.no_grad():
        a = rssm.observe(embed, action, first, sample=False)
        b = rssm.observe(embed, action, first, zero, sample=False)
    for key in a:
        torch.testing.assert_close(a[key], b[key])


@pytest.mark.parametrize("discrete", [True, False])
def test_initial_state_of_a_subset_has_the_subset_layout(discrete):
    rssm = _rssm(weights=UNEQUAL, discrete=discrete)
    sub = rssm.initial(3, "cpu", ("ar", "nr"))
    per = C if discrete else 1
    d = rssm.block("ar").deter + rssm.block("nr").deter
    z = (rssm.block("ar").stoch + rssm.block("nr").stoch) * per
    assert sub["deter"].shape == (3, d) and sub["stoch"].shape == (3, z)
    assert d < rssm.deter_dim


@pytest.mark.parametrize("case", ["gaussian", "unequal blocks", "action in the prior head"])
def test_subset_imagination_equals_the_full_model_restricted_to_the_subset(case):
    rssm = _rssm(**CASES[case])
    state, action = _state(rssm), torch.randn(4, A)
    w_full, w_sub = rssm.step_weights(), rssm.step_weights(("nr", "ar"))  # any order: layout order
    assert w_sub.blocks == ("ar", "nr")
    full, sub = dict(state), rssm.select(state, ("ar", "nr"))
    with torch.no_grad():
        for _ in range(3):  # several steps: the subset is closed, so it never needs the others
            full = rssm.img_step(w_full, full, action, sample=False)
            sub = rssm.img_step(w_sub, sub, action, sample=False)
            ref = rssm.select(full, ("ar", "nr"))
            torch.testing.assert_close(sub["deter"], ref["deter"], atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(sub["stoch"], ref["stoch"], atol=1e-5, rtol=1e-5)
            params = _idx(np.concatenate([rssm.param_idx[0], rssm.param_idx[2]]))
            torch.testing.assert_close(sub["prior"], full["prior"][:, params], atol=1e-5, rtol=1e-5)


def test_each_subset_keeps_its_own_norm_pattern():
    """strict layout, ar larger than the rest: (nr, nn) has equal blocks (fused norm), (ar, nr) does
    not. Building the first must not make the second use the first's pattern."""
    rssm = _rssm(strict=True, weights=UNEQUAL)
    state, action = _state(rssm), torch.randn(4, A)
    with torch.no_grad():
        full = rssm.img_step(rssm.step_weights(), state, action, sample=False)
        for blocks in (("nr", "nn"), ("ar", "nr"), ("nr",)):
            sub = rssm.img_step(rssm.step_weights(blocks), rssm.select(state, blocks), action, sample=False)
            ref = rssm.select(full, blocks)
            torch.testing.assert_close(sub["deter"], ref["deter"], atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(sub["stoch"], ref["stoch"], atol=1e-5, rtol=1e-5)


def test_dist_keeps_leading_dims_and_splits_gaussian_params_per_block():
    rssm = _rssm()
    params = torch.randn(2, 3, rssm.param_dim)  # (B, T, P)
    d = rssm.dist(params)
    assert d.logits.shape == (2, 3, 5, C)
    torch.testing.assert_close(d.logits[1, 2, 4], params[1, 2, -C:])
    gauss = _rssm(discrete=False, weights=UNEQUAL)
    blocks = ("ar", "nr")
    cols = [gauss.param_idx[gauss.names.index(b)] for b in blocks]
    params = torch.randn(2, 3, sum(len(c) for c in cols))  # (B, T, P') of the subset, [mean_k | raw_k]
    d = gauss.dist(params, blocks)
    means, stds, offset = [], [], 0
    for b in blocks:
        n = gauss.block(b).stoch
        means.append(params[..., offset:offset + n])
        stds.append(F.softplus(params[..., offset + n:offset + 2 * n]) + gauss.min_std)
        offset += 2 * n
    torch.testing.assert_close(d.mean, torch.cat(means, -1))
    torch.testing.assert_close(d.std, torch.cat(stds, -1))


def test_defaults_are_32_classes_with_one_percent_unimix():
    torch.manual_seed(0)
    rssm = BlockRSSM(make_layout("dreamer", 8, 2, 8), A, E)
    assert rssm.discrete and rssm.stoch_dim == 2 * 32 and rssm.param_dim == 2 * 32
    with torch.no_grad():  # a prior head that puts all its mass on class 0
        rssm.prior_out.weight.zero_()
        rssm.prior_out.bias.zero_()
        rssm.prior_out.bias[::32] = 100.0
        prior = rssm.img_step(rssm.step_weights(), rssm.initial(1, "cpu"), torch.zeros(1, A))["prior"]
    probs = prior.reshape(2, 32).exp()
    expected = torch.full((2, 32), 0.01 / 32)
    expected[:, 0] += 0.99
    torch.testing.assert_close(probs, expected)


def test_the_head_action_path_is_a_zero_one_mask_without_bias():
    """action_in_head: a_{t-1} reaches only the controllable blocks' (ar, an) prior hidden units, with
    its weights as they are, and adds no parameter besides that weight."""
    rssm = _rssm(action_input="prior_head")
    head = rssm.prior_action
    assert head.bias is None and [n for n, _ in head.named_parameters()] == ["weight"]
    expected = torch.zeros_like(head.weight)
    for name in ("ar", "an"):
        cols = _idx(rssm.hidden_idx[rssm.names.index(name)])
        expected[:, cols] = head.weight[:, cols]
    torch.testing.assert_close(head.masked_weight(), expected)
    plain = _rssm()
    assert not hasattr(plain, "prior_action")


def test_h_chunks_cut_the_gru_state_into_pieces_of_at_most_chunk_values():
    assert h_chunks(10, 4) == [4, 4, 2]
    assert h_chunks(8, 4) == [4, 4]
    assert h_chunks(3, 1) == [1, 1, 1]
    assert h_chunks(6, 6) == h_chunks(6, 9) == h_chunks(6, 0) == h_chunks(6, -1) == [6]
    assert all(isinstance(n, int) for n in h_chunks(10, 4))


def test_slot_variables_of_discrete_and_gaussian_latents():
    rssm = _rssm(weights=UNEQUAL)  # ar: 2 slots, 7 GRU values
    v = rssm.variables()  # default: slot granularity, h whole
    assert v.names[:3] == ["ar.z0", "ar.z1", "ar.h"] and v.groups[:3] == ["ar"] * 3
    assert v.kinds[:3] == ["categorical", "categorical", "continuous"]
    assert v.classes[:2].tolist() == [C, C] and v.dims[2] == 7
    gauss = _rssm(discrete=False, weights=UNEQUAL).variables("slot", h_chunk=1)
    assert gauss.names[:4] == ["ar.z0", "ar.z1", "ar.h0", "ar.h1"]
    assert gauss.kinds[:3] == ["continuous"] * 3 and gauss.dims[:3].tolist() == [1, 1, 1]
    assert len(gauss) == sum(b.stoch + b.deter for b in _rssm(weights=UNEQUAL).blocks)


@pytest.mark.parametrize("discrete", [True, False])
def test_block_variables_hold_h_and_z_features(discrete):
    rssm = _rssm(discrete=discrete, weights=UNEQUAL)
    v = rssm.variables("block")
    assert v.names == list(rssm.names)
    assert v.dims.tolist() == [rssm.feature_dim((b,)) for b in rssm.names]
    assert v.dims[0] == 7 + 2 * (C if discrete else 1)


@pytest.mark.parametrize("discrete", [True, False])
def test_subset_index_picks_the_target_blocks_out_of_a_source_layout_state(discrete):
    rssm = _rssm(discrete=discrete, weights=UNEQUAL)
    state = _state(rssm, 2)
    source, target = ("an", "nr", "nn"), ("nn", "an")  # given in any order: layout order counts
    src = rssm.select(state, source)
    idx = rssm.subset_index(source, target)
    ref = rssm.select(state, target)
    torch.testing.assert_close(src["deter"][:, idx["deter"]], ref["deter"])
    torch.testing.assert_close(src["stoch"][:, idx["stoch"]], ref["stoch"])
    with pytest.raises(ValueError, match=r"blocks \['ar'\] are not in the state's layout"):
        rssm.subset_index(source, ("ar", "nn"))


def test_bad_blocks_are_clear_errors():
    with pytest.raises(ValueError, match=r"block 'a': unknown parent\(s\) \['x'\]; blocks: \['a'\]"):
        BlockRSSM((Block("a", ("a", "x"), True, True, 4, 1, 4),), A, E)
    with pytest.raises(ValueError, match="block 'a': action_in_head needs sees_action"):
        BlockRSSM((Block("a", ("a",), False, True, 4, 1, 4, action_in_head=True),), A, E)
    with pytest.raises(KeyError, match="unknown block 'xx'; blocks: ar, an, nr, nn"):
        _rssm().block("xx")
