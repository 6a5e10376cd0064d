"""Factored dynamics, distributions, CMI and graph scoring against plain reference computations."""

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from encoders.identity import IdentityEncoder
from encoders.variables import Variable, Variables
from latent_ecl.ecl import distributions as D
from latent_ecl.ecl.baselines import GNNDynamics
from latent_ecl.ecl.config import DynamicsConfig, MaskConfig, RewardConfig
from latent_ecl.ecl.core import ECLCore, model_lr
from latent_ecl.ecl.factored_model import CausalView, FactoredDynamics, dynamics_loss, random_drop_mask
from latent_ecl.ecl.masks import ConMask, ScoMask, conditional_mutual_information
from latent_ecl.ecl.masks.con import permuted_information
from latent_ecl.eval.graph_metrics import score_graph

VARS = Variables([Variable("c3", "categorical", classes=3), Variable("x1", "continuous", dim=1),
                  Variable("c4", "categorical", classes=4), Variable("v2", "continuous", dim=2)])
DISCRETE = Variable("action", "categorical", classes=5)
BOX = Variable("action", "continuous", dim=2)


def _batch(B, action, seed=0):
    g = torch.Generator().manual_seed(seed)
    raw = torch.stack([torch.randint(0, 3, (B,), generator=g).float(), torch.randn(B, generator=g),
                       torch.randint(0, 4, (B,), generator=g).float(), *torch.randn(2, B, generator=g)], 1)
    enc = IdentityEncoder(VARS, action)
    x = enc.encode(raw)
    if action.categorical:
        a = enc.encode_action(torch.randint(0, 5, (B,), generator=g))
    else:
        a = enc.encode_action(torch.randn(B, 2, generator=g))
    return x, a


def _reference(model, x, a, mask):
    """Loop over targets and inputs: features, masked max, head. mask (B, d, d+1) bool."""
    d = model.d
    out = []
    for i in range(d):
        feats = []
        for j in range(d):
            if VARS[j].categorical:
                k = list(model.cat_cols).index(j)
                f = x[:, j, :] @ model.cat_table[k, i]
            else:
                k = list(model.cont_cols).index(j)
                h = x[:, j, :model.cont_in_width]
                for li, (w, b) in enumerate(zip(model.cont_w, model.cont_b)):
                    h = h @ w[k, i] + b[k, i]
                    if li < len(model.cont_w) - 1:
                        h = F.relu(h)
                f = h
            feats.append(f)
        if model.action.categorical:
            feats.append(a @ model.act_table[:, i, :])
        else:
            h = a
            for li, (w, b) in enumerate(zip(model.act_w, model.act_b)):
                h = h @ w[i] + b[i]
                if li < len(model.act_w) - 1:
                    h = F.relu(h)
            feats.append(h)
        f = torch.stack(feats, 1)  # (B, J, H)
        f = torch.where(mask[:, i, :, None], f, torch.tensor(float("-inf")))
        h = f.amax(1)
        for li, (w, b) in enumerate(zip(model.head_w, model.head_b)):
            h = h @ w[i] + b[i]
            if li < len(model.head_w) - 1:
                h = F.relu(h)
        out.append(h)
    raw = torch.stack(out, 1)
    return model.layout.make_params(raw, x)


def _gnn_reference(model, x, a):
    """The message-passing GNN with one explicit message per (target i, source j) pair, j over the
    d variables and the action: m_ij = W_out relu(W_t h_i + W_s n_j + b_t) + b_out, summed over j."""
    h = torch.stack([x[:, i] @ model.node_w[i] + model.node_b[i] for i in range(model.d)], 1)
    act = model.act_in(a)
    for tgt, src, out, upd in zip(model.msg_target, model.msg_source, model.msg_out, model.update):
        nodes = [h[:, j] for j in range(model.d)] + [act]
        msg = torch.stack([sum(out(F.relu(tgt(h[:, i]) + src(n))) for n in nodes) for i in range(model.d)], 1)
        h = h + upd(torch.cat([h, msg], -1))
    raw = torch.stack([h[:, i] @ model.head_w[i] + model.head_b[i] for i in range(model.d)], 1)
    return model.layout.make_params(raw, x)


@pytest.mark.parametrize("action", [DISCRETE, BOX])
def test_gnn_summed_messages_equal_one_message_per_pair(action):
    torch.manual_seed(0)
    model = GNNDynamics(VARS, action, dim=16, layers=2)
    for out in model.msg_out:  # a non-zero bias, so a wrong count of summed biases shows
        torch.nn.init.normal_(out.bias)
    x, a = _batch(64, action)
    torch.testing.assert_close(model.predict(x, a), _gnn_reference(model, x, a), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("action", [DISCRETE, BOX])
def test_masked_pass_equals_loop_reference(action):
    torch.manual_seed(0)
    model = FactoredDynamics(VARS, action, feature_dims=(8, 6), head_dims=(7,))
    x, a = _batch(11, action)
    d = len(VARS)
    full = torch.ones(11, d, d + 1, dtype=torch.bool)
    per_sample = random_drop_mask(11, d, "cpu")
    shared = torch.tensor([[1, 0, 1, 0, 1], [0, 1, 0, 0, 0], [1, 1, 1, 0, 1], [0, 0, 0, 1, 1]]).bool()
    for mask, ref_mask in ((None, full), (per_sample, per_sample), (shared, shared.expand(11, d, d + 1))):
        got = model.predict(x, a, mask)
        ref = _reference(model, x, a, ref_mask)
        assert torch.allclose(got, ref, atol=1e-5), (mask is None, (got - ref).abs().max())
    # a view on some targets and inputs gives those rows of the full prediction
    view = model.view(targets=torch.tensor([0, 2]), inputs=torch.tensor([0, 1, 2, 4]))
    assert torch.allclose(view.predict(x, a, shared), model.predict(x, a, shared)[:, [0, 2]], atol=1e-5)
    # the planner's edge-only view under a fixed mask gives the same as the masked pass
    for targets in (None, torch.tensor([1, 2, 3])):
        causal = CausalView(model, shared, targets)
        rows = slice(None) if targets is None else targets
        assert torch.allclose(causal.predict(x, a), model.predict(x, a, shared)[:, rows], atol=1e-5)
        mean = D.expected(model.predict(x, a, shared), model.layout)[:, rows]
        assert torch.allclose(causal.predict_mean(x, a), mean, atol=1e-5)
    # compact: rollouts on the targets' encodings only (targets closed under parents)
    closed = torch.tensor([0, 2, 3])
    cmask = shared.clone()
    cmask[2, 1] = False
    compact = CausalView(model, cmask, closed, compact=True)
    assert torch.allclose(compact.predict(x[:, closed], a), model.predict(x, a, cmask)[:, closed], atol=1e-5)
    with pytest.raises(ValueError, match="parents"):
        CausalView(model, shared, closed, compact=True)
    # broadcasting: one state per env, many actions
    a_many = a[:4].unsqueeze(0).expand(3, 4, a.shape[-1])
    got = CausalView(model, shared).predict(x[:3, None], a_many)
    ref = model.predict(x[:3, None].expand(3, 4, *x.shape[1:]), a_many, shared)
    assert torch.allclose(got, ref, atol=1e-5)


@pytest.mark.parametrize("goal_mode", ["none", "aligned", "vector"])
def test_compact_reward_model_equals_the_masked_full_input(goal_mode):
    from latent_ecl.ecl.reward_model import RewardModel
    torch.manual_seed(4)
    d, P = len(VARS), VARS.width
    rm = RewardModel(d, P, 5, hidden=(8, 8), goal_mode=goal_mode, goal_width=3)
    keep = torch.tensor([True, False, True, True])
    rm.set_abstraction(keep)
    x, a = _batch(12, DISCRETE)
    x, a = x.view(3, 4, d, P), a.view(3, 4, 5)
    goal = {"none": None, "aligned": _batch(3, DISCRETE, seed=9)[0], "vector": torch.randn(3, 3)}[goal_mode]
    full = rm(x, a, None if goal is None else goal[:, None])
    compact = rm.compact(keep, goal)(x[:, :, keep], a)
    assert torch.allclose(full, compact, atol=1e-5)


def test_sco_score_function_gradient_keeps_useful_edges_and_drops_useless_ones():
    torch.manual_seed(1)
    sco = ScoMask(3, l1=0.0, init_prob=0.5, action_init_prob=0.5)
    m = sco.training_mask(4000)
    assert m.shape == (4000, 3, 4) and m.dtype == torch.bool and m[:, [0, 1, 2], [0, 1, 2]].all()
    # target 0 is predicted better when edge 1 -> 0 is kept; target 2 worse when 3 (action) -> 2 is kept
    nll = torch.randn(4000, 3) * 0.1
    nll[:, 0] -= 0.5 * m[:, 0, 1].float()
    nll[:, 2] += 0.5 * m[:, 2, 3].float()
    sco.mask_loss(nll, torch.zeros_like(nll)).backward()
    g = sco.logits.grad
    assert g[0, 1] < -0.05 and g[2, 3] > 0.05  # descent raises logit(1->0) and lowers logit(3->2)
    others = torch.ones(3, 4, dtype=torch.bool)
    others[0, 1] = others[2, 3] = False
    others[[0, 1, 2], [0, 1, 2]] = False
    assert g[others].abs().max() < 0.03
    model = FactoredDynamics(VARS, DISCRETE, feature_dims=(8,), head_dims=(8,))
    x, a = _batch(9, DISCRETE)
    per_sample = ScoMask(4).training_mask(9)
    ref = torch.stack([model.predict(x[b:b + 1], a[b:b + 1], per_sample[b]) for b in range(9)])[:, 0]
    assert torch.allclose(model.predict(x, a, per_sample), ref, atol=1e-5)


def test_sco_mask_starts_at_its_initial_edge_probabilities():
    sco = ScoMask(3, init_prob=0.7, action_init_prob=0.9)
    prob = torch.sigmoid(sco.logits.detach())
    assert prob.shape == (3, 4)
    assert torch.allclose(prob[:, :3], torch.full((3, 3), 0.7))
    assert torch.allclose(prob[:, 3], torch.full((3,), 0.9))
    # edge iff sigma(logit) > 0.5: everything starts on
    assert sco.mask().all()


def test_sco_mask_loss_gradient_is_the_score_function_formula():
    """d loss / d logit_ij = mean_b A_bi (m_bij - sigma_ij), A_bi = gap_bi - mean_b gap_bi, gap = causal
    NLL - full NLL; zero on the diagonal. Checked with a full-mode NLL that varies, on a non-square
    (B, d, d+1)."""
    torch.manual_seed(3)
    B, d = 7, 3
    sco = ScoMask(d, init_prob=0.6, action_init_prob=0.8)
    with torch.no_grad():
        sco.logits.add_(torch.randn(d, d + 1))
    m = sco.training_mask(B).float()  # (B, d, d+1)
    causal, full = torch.randn(B, d), torch.randn(B, d)
    sco.mask_loss(causal, full).backward()
    gap = causal - full
    advantage = gap - gap.mean(0, keepdim=True)
    expected = (advantage[..., None] * (m - torch.sigmoid(sco.logits.detach()))).mean(0)
    expected[torch.arange(d), torch.arange(d)] = 0.0
    assert torch.allclose(sco.logits.grad, expected, atol=1e-6)


def test_sco_penalty_after_warmup_and_threshold():
    sco = ScoMask(3, l1=0.01, warmup=5)
    with torch.no_grad():
        sco.logits.copy_(torch.randn(3, 4))
    assert sco.penalty(4).item() == 0.0
    off = ~torch.eye(3, 4, dtype=torch.bool)
    assert sco.penalty(5).item() == pytest.approx(0.01 * torch.sigmoid(sco.logits.detach())[off].sum().item())
    with torch.no_grad():
        sco.logits.zero_()  # sigma = 0.5 exactly: an edge needs sigma > 0.5
    assert sco.mask().equal(torch.eye(3, 4, dtype=torch.bool))


def test_cmi_single_call_equals_explicit_drop_passes():
    torch.manual_seed(2)
    model = FactoredDynamics(VARS, DISCRETE, feature_dims=(8, 8), head_dims=(8,))
    x, a = _batch(13, DISCRETE)
    x_next, _ = _batch(13, DISCRETE, seed=3)
    cmi = conditional_mutual_information(model.view(), x, a, x_next)
    d = len(VARS)
    base = D.nll(model.predict(x, a), x_next, model.layout)  # (B, d)
    for j in range(d + 1):
        m = torch.ones(d, d + 1, dtype=torch.bool)
        m[:, j] = False
        dropped = D.nll(model.predict(x, a, m), x_next, model.layout)
        expect = (dropped - base).mean(0)
        for i in range(d):
            if i == j:
                assert torch.isnan(cmi[i, j])
            else:
                assert torch.allclose(cmi[i, j], expect[i], atol=1e-4), (i, j)


def test_con_mask_ema_threshold_and_diagonal():
    con = ConMask(3, threshold=0.1, ema=0.5)
    assert con.mask().all()  # starts fully connected
    con.cmi = torch.tensor([[0.0, 0.5, 0.0, 0.05], [0.2, 0.0, 0.0, 0.3], [0.0, 0.0, 0.0, 0.0]])
    m = con.mask()
    assert m.diagonal().all() and m[0, 1] and not m[0, 3] and m[1, 0] and m[1, 3] and not m[2, 0]


def _params(layout, B, seed):
    g = torch.Generator().manual_seed(seed)
    raw = torch.randn(B, layout.d, layout.param_width, generator=g)
    prev = torch.randn(B, layout.d, layout.P, generator=g)
    return layout.make_params(raw, prev)


def test_nll_kl_cross_entropy_match_torch_distributions():
    layout = D.VariableLayout(VARS)
    p, q = _params(layout, 6, 0), _params(layout, 6, 1)
    x, _ = _batch(6, DISCRETE, seed=4)
    nll, kl, ce = D.nll(p, x, layout), D.kl(p, q, layout), D.cross_entropy(p, q, layout)
    P = layout.P
    td = torch.distributions
    for i, v in enumerate(VARS):
        if v.categorical:
            dp = td.Categorical(logits=p[:, i, :v.classes])
            dq = td.Categorical(logits=q[:, i, :v.classes])
            ref_nll = -dp.log_prob(x[:, i, :v.classes].argmax(-1))
        else:
            dp = td.Independent(td.Normal(p[:, i, :v.dim], p[:, i, P:P + v.dim].exp()), 1)
            dq = td.Independent(td.Normal(q[:, i, :v.dim], q[:, i, P:P + v.dim].exp()), 1)
            ref_nll = -dp.log_prob(x[:, i, :v.dim])
        ref_kl = td.kl_divergence(dp, dq)
        assert torch.allclose(nll[:, i], ref_nll, atol=1e-4), v.name
        assert torch.allclose(kl[:, i], ref_kl, atol=1e-4), v.name
        assert torch.allclose(ce[:, i], ref_kl + dp.entropy(), atol=1e-4), v.name


def test_samples_and_means_are_valid_encodings():
    layout = D.VariableLayout(VARS)
    p = _params(layout, 500, 5)
    s = D.sample(p, layout)
    cat = layout.is_cat
    assert torch.allclose(s[:, cat].sum(-1), torch.ones(500, int(cat.sum())))
    assert (s[:, ~layout.cat_valid.any(-1) & cat] == 0).all()
    e = D.expected(p, layout)
    assert torch.allclose(e[:, cat].sum(-1), torch.ones(500, int(cat.sum())), atol=1e-5)


def test_identity_encoder_round_trip_and_errors():
    enc = IdentityEncoder(VARS, DISCRETE)
    raw = torch.tensor([[2.0, -0.5, 3.0, 0.1, 0.2], [0.0, 1.5, 1.0, -1.0, 2.0]])
    x = enc.encode(raw)
    assert x.shape == (2, 4, 4)
    assert torch.equal(x[0, 0], torch.tensor([0.0, 0, 1, 0]))
    assert x[0, 3, :2].tolist() == pytest.approx([0.1, 0.2])
    assert torch.allclose(enc.raw(x), raw)
    with pytest.raises(ValueError, match="c3"):
        enc.encode(torch.tensor([[5.0, 0, 0, 0, 0]]))
    with pytest.raises(ValueError, match="need 5"):
        enc.encode(torch.zeros(1, 3))
    with pytest.raises(ValueError, match="kind"):
        Variable("bad", "ordinal")


def test_graph_scoring_excludes_the_diagonal():
    true = np.array([[1, 0, 1], [1, 1, 0]])
    pred_diag_wrong = np.array([[0, 0, 1], [1, 0, 0]])  # only diagonal entries differ
    s = score_graph(pred_diag_wrong, true, scores=pred_diag_wrong.astype(float))
    assert s["f1"] == 1.0 and s["accuracy"] == 1.0 and s["roc_auc"] == 1.0
    s = score_graph(np.array([[1, 1, 1], [0, 1, 0]]), true)  # one FP (state), one FN (state)
    assert s["tp"] == 1 and s["fp"] == 1 and s["fn"] == 1 and s["tn"] == 1
    assert s["state"]["tp"] == 0 and s["action"]["f1"] == 1.0
    with pytest.raises(ValueError, match="d, d\\+1"):
        score_graph(np.ones((2, 2)), np.ones((2, 2)))


@pytest.mark.parametrize("value", [1, 0])
def test_graph_scoring_with_a_single_class_truth_reports_auc_as_null_with_a_reason(value, tmp_path):
    # Physical's true graph is all ones: no negative edges, so ROC AUC is undefined
    d = 4
    true = np.full((d, d + 1), value)
    mask = np.eye(d, d + 1, dtype=int)
    mask[:, d] = 1  # only the action column found
    scores = np.linspace(-0.02, 0.3, d * (d + 1)).reshape(d, d + 1)
    s = score_graph(mask, true, scores)
    for part in (s, s["state"], s["action"]):
        assert part["roc_auc"] is None and "undefined" in part["roc_auc_reason"]
        assert all(np.isfinite(part[k]) for k in ("precision", "recall", "f1"))
    if value:
        assert s["tp"] == d and s["fn"] == d * (d - 1) and s["tn"] == 0 and s["precision"] == 1.0
        assert s["recall"] == pytest.approx(0.25) and s["action"]["f1"] == 1.0
    else:
        assert s["fp"] == d and s["tp"] == 0 and s["f1"] == 0.0
    assert "NaN" not in json.dumps(s)
    from latent_ecl.eval.heatmap import write_mask_heatmap
    path = tmp_path / "m.png"
    write_mask_heatmap(path, mask, scores, true, [f"v{i}" for i in range(d)], title="single class")
    assert path.stat().st_size > 1000
    assert score_graph(mask, true)["roc_auc_reason"] == "no edge scores"


def test_multi_step_loss_trains_all_modes():
    torch.manual_seed(3)
    model = FactoredDynamics(VARS, DISCRETE, feature_dims=(8,), head_dims=(8,))
    xs = torch.stack([_batch(5, DISCRETE, seed=s)[0] for s in range(3)], 1)  # (B, 3, d, P)
    acts = torch.stack([_batch(5, DISCRETE, seed=s)[1] for s in range(2)], 1)
    mask = torch.ones(4, 5, dtype=torch.bool)
    loss, logs = dynamics_loss(model, xs, acts, mask)
    loss.backward()
    assert set(logs) == {"nll_full", "nll_masked", "nll_causal"}
    assert all(p.grad is not None for p in model.parameters())


def _loop_permuted_information(view, x, a, x_next, perm):
    """Reference: each input shuffled by `perm` in its own pass."""
    d = x.shape[1]
    base = D.nll(view.predict(x, a), x_next, view.layout).mean(0)  # (d,)
    out = torch.full((d, d + 1), float("nan"))
    for j in range(d + 1):
        xj, aj = x.clone(), a.clone()
        if j < d:
            xj[:, j] = x[perm, j]
        else:
            aj = a[perm]
        gain = D.nll(view.predict(xj, aj), x_next, view.layout).mean(0) - base
        for i in range(d):
            if i != j:
                out[i, j] = gain[i]
    return out


@pytest.mark.parametrize("action", [DISCRETE, BOX])
def test_permuted_information_equals_shuffling_each_input_in_its_own_pass(action):
    torch.manual_seed(0)
    model = FactoredDynamics(VARS, action, feature_dims=(8, 6), head_dims=(7,))
    x, a = _batch(40, action, seed=1)
    x_next, _ = _batch(40, action, seed=2)
    torch.manual_seed(5)
    got = permuted_information(model.view(), x, a, x_next)
    torch.manual_seed(5)
    want = _loop_permuted_information(model.view(), x, a, x_next, torch.randperm(40))
    assert torch.allclose(got, want, atol=1e-5, equal_nan=True)
    off = ~torch.eye(4, 5, dtype=torch.bool)
    assert torch.isnan(torch.diagonal(got)).all() and torch.isfinite(got[off]).all()


def test_an_input_that_never_varies_carries_no_permuted_information():
    torch.manual_seed(0)
    model = FactoredDynamics(VARS, DISCRETE, feature_dims=(8,), head_dims=(8,))
    x, a = _batch(32, DISCRETE, seed=1)
    x_next, _ = _batch(32, DISCRETE, seed=2)
    x[:, 1] = x[0, 1]  # x1 is the same in every sample: shuffling it changes nothing
    got = permuted_information(model.view(), x, a, x_next)
    assert torch.equal(got[[0, 2, 3], 1], torch.zeros(3))
    assert got[[1, 2, 3], 0].abs().max() > 0  # the other inputs do move the predictions


def test_con_mask_uses_the_estimate_it_is_given_and_refuses_unknown_ones():
    torch.manual_seed(0)
    model = FactoredDynamics(VARS, DISCRETE, feature_dims=(8,), head_dims=(8,))
    x, a = _batch(32, DISCRETE, seed=1)
    x_next, _ = _batch(32, DISCRETE, seed=2)
    batch = {"x": x, "action": a, "x_next": x_next}
    con = ConMask(4, threshold=0.02, ema=0.0, estimate="permute")  # ema 0: the estimate itself
    torch.manual_seed(7)
    con.update(model, batch)
    torch.manual_seed(7)
    want = permuted_information(model.view(), x, a, x_next)
    off = ~torch.eye(4, 5, dtype=torch.bool)
    assert torch.allclose(con.cmi[off], want[off])
    with pytest.raises(ValueError, match="unknown CMI estimate 'bogus'; valid: drop, permute"):
        ConMask(4, estimate="bogus")


def test_model_learning_rate_follows_the_cosine_schedule_across_a_resume():
    cfg = DynamicsConfig(feature_dims=[8], head_dims=[8], lr=2e-3, lr_final=2e-4, lr_decay_updates=4)
    assert [model_lr(cfg, u) for u in (0, 2, 4, 9)] == pytest.approx([2e-3, 1.1e-3, 2e-4, 2e-4])
    assert model_lr(DynamicsConfig(lr=3e-4), 10**6) == 3e-4  # no decay by default
    xs = torch.stack([_batch(6, DISCRETE, seed=s)[0] for s in range(3)], 1)  # (B, 3, d, P)
    acts = torch.stack([_batch(6, DISCRETE, seed=s)[1] for s in range(2)], 1)

    def core():
        torch.manual_seed(0)
        return ECLCore(VARS, DISCRETE, cfg, MaskConfig(), RewardConfig())

    def lr(c):
        return c.model_opt.param_groups[0]["lr"]

    first = core()
    seen = []
    for _ in range(3):
        first.update_model(xs, acts)
        seen.append(lr(first))
    assert seen == pytest.approx([model_lr(cfg, u) for u in range(3)])
    first.update_model(xs, acts, train_model=False)  # Step 2's frozen model: the schedule does not move
    assert first.model_updates == 3 and lr(first) == pytest.approx(seen[-1])
    resumed = core()
    resumed.load_state_dict(first.state_dict())
    resumed.update_model(xs, acts)
    assert lr(resumed) == pytest.approx(model_lr(cfg, 3))
    for bad in ({"lr_decay_updates": -1}, {"lr_final": 0.0}):
        with pytest.raises(ValueError, match="dynamics.lr_decay_updates must be >= 0"):
            ECLCore(VARS, DISCRETE, DynamicsConfig(**bad), MaskConfig(), RewardConfig())
