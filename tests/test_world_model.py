"""Structure of the block RSSM and the world model: parent sets, action paths, head inputs."""

import pytest
import torch

from encoders.info_terms import InfoTermsConfig
from encoders.layouts import make_layout
from encoders.networks import BlockNorm
from encoders.rssm import BlockRSSM
from encoders.world_model import WorldModel, WorldModelConfig

A = 2


def _rssm(strict=False, discrete=True, layout="ifactor"):
    torch.manual_seed(0)
    return BlockRSSM(make_layout(layout, 64, 8, 32, strict=strict), A, 40, classes=4, discrete=discrete)


def _param_slice(rssm, name):
    return torch.as_tensor(rssm.param_idx[rssm.names.index(name)])


@pytest.mark.parametrize("discrete", [True, False])
def test_uncontrollable_priors_get_no_action(discrete):
    rssm = _rssm(discrete=discrete)
    state = {"deter": torch.randn(5, rssm.deter_dim), "stoch": torch.randn(5, rssm.stoch_dim)}
    action = torch.randn(5, A, requires_grad=True)
    nxt = rssm.img_step(rssm.step_weights(), state, action)
    for name, expect_zero in (("nr", True), ("nn", True), ("ar", False), ("an", False)):
        prior = nxt["prior"][:, _param_slice(rssm, name)]
        g, = torch.autograd.grad(prior.sum(), action, retain_graph=True)
        assert (g.abs().max().item() == 0.0) == expect_zero, name
    # and the prior PARAMETERS of nr/nn get exactly zero gradient through the action
    rssm.zero_grad()
    prior = nxt["prior"][:, torch.cat([_param_slice(rssm, "nr"), _param_slice(rssm, "nn")])]
    g_a, = torch.autograd.grad(prior.sum(), action, create_graph=True)
    assert g_a.abs().max().item() == 0.0
    # the input-layer weights from the action to the nr/nn hidden units are masked to zero
    rows = slice(rssm.stoch_dim + rssm.deter_dim, None)
    for name in ("nr", "nn"):
        cols = torch.as_tensor(rssm.hidden_idx[rssm.names.index(name)])
        assert rssm.in_layer.masked_weight()[rows][:, cols].abs().max().item() == 0.0


def test_parent_sets_are_respected():
    rssm = _rssm()
    names = rssm.names
    layout = {b.name: b for b in rssm.blocks}
    assert set(layout["ar"].parents) == {"ar", "nr"} and set(layout["nr"].parents) == {"ar", "nr"}
    assert set(layout["an"].parents) == set(names) and set(layout["nn"].parents) == set(names)
    deter = torch.randn(3, rssm.deter_dim, requires_grad=True)
    stoch = torch.randn(3, rssm.stoch_dim, requires_grad=True)
    nxt = rssm.img_step(rssm.step_weights(), {"deter": deter, "stoch": stoch}, torch.randn(3, A))
    for target in names:
        prior = nxt["prior"][:, _param_slice(rssm, target)]
        gd, gs = torch.autograd.grad(prior.sum(), (deter, stoch), retain_graph=True)
        for source in names:
            k = names.index(source)
            dep = gs[:, rssm.z_idx[k]].abs().sum() + gd[:, rssm.deter_idx[k]].abs().sum()
            assert (dep > 0) == (source in layout[target].parents), (target, source)


def test_strict_variant_blocks_every_action_path():
    rssm = _rssm(strict=True)
    layout = {b.name: b for b in rssm.blocks}
    assert layout["nr"].parents == ("nr",) and set(layout["nn"].parents) == {"nr", "nn"}
    state = {"deter": torch.randn(4, rssm.deter_dim), "stoch": torch.randn(4, rssm.stoch_dim)}
    actions = torch.randn(5, 4, A, requires_grad=True)
    w = rssm.step_weights()
    priors = []
    for t in range(5):  # multi-step: no path through ar/an either
        state = rssm.img_step(w, state, actions[t])
        priors.append(state["prior"])
    unctrl = torch.cat([_param_slice(rssm, "nr"), _param_slice(rssm, "nn")])
    g, = torch.autograd.grad(torch.stack(priors)[..., unctrl].sum(), actions)
    assert g.abs().max().item() == 0.0
    # the default (non-strict) layout does let the action reach nr after two steps via ar
    loose = _rssm(strict=False)
    state = {"deter": torch.randn(4, loose.deter_dim), "stoch": torch.randn(4, loose.stoch_dim)}
    w = loose.step_weights()
    s1 = loose.img_step(w, state, actions[0], sample=False)
    s2 = loose.img_step(w, s1, actions[1], sample=False)
    g, = torch.autograd.grad(s2["prior"][:, _param_slice(loose, "nr")].sum(), actions)
    assert g[0].abs().max() > 0


def test_subset_imagination_matches_full_model():
    rssm = _rssm()
    state = {"deter": torch.randn(6, rssm.deter_dim), "stoch": torch.randn(6, rssm.stoch_dim)}
    action = torch.randn(6, A)
    full = rssm.img_step(rssm.step_weights(), state, action, sample=False)
    sub_state = rssm.select(state, ("ar", "nr"))
    sub = rssm.img_step(rssm.step_weights(("ar", "nr")), sub_state, action, sample=False)
    ref = rssm.select(full, ("ar", "nr"))
    assert torch.allclose(sub["deter"], ref["deter"], atol=1e-5)
    assert torch.allclose(sub["stoch"], ref["stoch"], atol=1e-5)
    with pytest.raises(ValueError, match="not closed"):
        rssm.step_weights(("ar",))


def _wm(layout="ifactor", info=None, **kw):
    torch.manual_seed(0)
    if info is None:
        info = InfoTermsConfig(units=16) if layout == "ifactor" else InfoTermsConfig(False, False, False)
    cfg = WorldModelConfig(layout=layout, deter=32, stoch=8, classes=4, hidden=32, cnn_depth=4, mlp_units=32,
                           mlp_layers=1, reward_bins=31, info=info, **kw)
    return WorldModel(cfg, 16, A)


def _batch(B=3, T=5):
    g = torch.Generator().manual_seed(1)
    first = torch.zeros(B, T, dtype=torch.bool)
    first[:, 0] = True
    return {"obs": torch.randint(0, 256, (B, T, 16, 16, 3), dtype=torch.uint8, generator=g),
            "action": torch.rand(B, T, A, generator=g) * 2 - 1, "reward": torch.rand(B, T, generator=g),
            "is_first": first, "is_terminal": torch.zeros(B, T, dtype=torch.bool)}


def test_reward_head_sees_only_reward_relevant_blocks():
    wm = _wm()
    rssm = wm.rssm
    assert wm.relevant == ("ar", "nr")
    deter = torch.randn(4, rssm.deter_dim, requires_grad=True)
    stoch = torch.randn(4, rssm.stoch_dim, requires_grad=True)
    rel = wm.relevant_features({"deter": deter, "stoch": stoch})
    torch.nn.init.normal_(wm.reward_head.out.weight)  # zero-initialised: make the output depend on inputs
    out = wm.reward(rel).logits.sum() + wm.cont(rel).logits.sum()
    gd, gs = torch.autograd.grad(out, (deter, stoch))
    for k, name in enumerate(rssm.names):
        dep = gd[:, rssm.deter_idx[k]].abs().sum() + gs[:, rssm.z_idx[k]].abs().sum()
        assert (dep > 0) == (name in ("ar", "nr")), name


@pytest.mark.parametrize("layout", ["dreamer", "ifactor"])
def test_world_model_loss_trains(layout):
    wm = _wm(layout)
    batch = _batch()
    opt = torch.optim.Adam(wm.parameters(), 1e-3)
    loss, metrics, post = wm.loss(batch)
    assert torch.isfinite(loss) and post["deter"].shape == (3, 5, 32)
    assert {"wm/image_loss", "wm/reward_loss", "wm/cont_loss"} <= set(metrics)
    if layout == "ifactor":
        assert {"info/action_mi_ar", "info/action_mi_nn", "info/reward_mi_irrelevant"} <= set(metrics)
        assert {f"wm/kl_{n}" for n in ("ar", "an", "nr", "nn")} <= set(metrics)
    first = loss.item()
    for _ in range(15):
        loss, _, _ = wm.loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < first


def test_info_terms_are_switchable_and_estimators_swappable():
    cfg_off = InfoTermsConfig(action_max=False, action_min=False, reward_min=False, irrelevant_recon=False)
    wm = WorldModel(WorldModelConfig(deter=32, stoch=8, classes=4, hidden=32, cnn_depth=4, mlp_units=32,
                                     mlp_layers=1, reward_bins=31, info=cfg_off), 16, A)
    assert not hasattr(wm.info, "action_pred") and not hasattr(wm.info, "reward_pred")
    assert not hasattr(wm, "irrelevant_decoder")
    loss, metrics, _ = wm.loss(_batch())
    assert metrics["wm/info_loss"].item() == 0.0
    for est in ("adversarial", "club"):
        cfg = InfoTermsConfig(action_min_estimator=est, reward_min_estimator=est, units=16,
                              reward_condition="relevant")
        wm = WorldModel(WorldModelConfig(deter=32, stoch=8, classes=4, hidden=32, cnn_depth=4, mlp_units=32,
                                         mlp_layers=1, reward_bins=31, info=cfg), 16, A)
        loss, metrics, _ = wm.loss(_batch())
        loss.backward()
        assert torch.isfinite(loss) and metrics["info/irrelevant_image_loss"] > 0
        # the minimality decoder reads only the reward-irrelevant blocks
        assert wm.irrelevant == ("an", "nn")
        assert wm.irrelevant_decoder.linear.in_features == wm.rssm.feature_dim(("an", "nn"))


def test_adversarial_term_reverses_the_encoder_gradient():
    """The uncontrollable blocks' z receive the negated predictor gradient (gradient reversal)."""
    grads = {}
    for scale in (1.0, 0.0):
        wm = _wm(info=InfoTermsConfig(action_max=False, action_min=True, reward_min=False, units=16,
                                      action_min_scale=scale))
        post = wm.observe(_batch())
        post = {k: v.detach().requires_grad_(k == "stoch") for k, v in post.items()}
        loss, _ = wm.info(post, _batch()["action"], _batch()["reward"], _batch()["is_first"])
        grads[scale], = torch.autograd.grad(loss, post["stoch"])
    nr = torch.as_tensor(wm.rssm.z_idx[wm.rssm.names.index("nr")])
    ar = torch.as_tensor(wm.rssm.z_idx[wm.rssm.names.index("ar")])
    assert grads[1.0][..., nr].abs().sum() > 0
    assert grads[0.0][..., nr].abs().sum() == 0  # scale 0: the predictor trains, the encoder is left alone
    assert grads[1.0][..., ar].abs().sum() == 0  # action_max is off: ar's z gets nothing


def test_bad_layout_and_block_names():
    with pytest.raises(ValueError, match="valid layouts: dreamer, ifactor"):
        make_layout("four", 8, 4, 8)
    with pytest.raises(ValueError, match="unknown block"):
        _wm(block_kl_scale={"xx": 1.0})


def test_redundancy_term_pushes_relevant_blocks_away_from_irrelevant_content():
    """The redundancy predictor reads ar/nr states and, through gradient reversal, pushes them away
    from what an/nn's posteriors hold; an/nn themselves receive no gradient from it."""
    for discrete in (True, False):
        info = InfoTermsConfig(action_max=False, action_min=False, reward_min=False, irrelevant_recon=False,
                               redundancy_min=True, units=16)
        wm = _wm(info=info, latent="discrete" if discrete else "gaussian")
        post = wm.observe(_batch())
        post = {k: v.detach().requires_grad_(k in ("deter", "stoch")) for k, v in post.items()}
        loss, metrics = wm.info(post, _batch()["action"], _batch()["reward"], _batch()["is_first"])
        assert "info/redundancy_nll" in metrics and torch.isfinite(loss)
        gd, gs = torch.autograd.grad(loss, (post["deter"], post["stoch"]))
        rssm = wm.rssm
        for k, name in enumerate(rssm.names):
            dep = gd[..., rssm.deter_idx[k]].abs().sum() + gs[..., rssm.z_idx[k]].abs().sum()
            assert (dep > 0) == (name in ("ar", "nr")), name


def _set_fused(module, fused: bool) -> None:
    for m in module.modules():
        if isinstance(m, BlockNorm):
            m.fused = fused


def test_block_norm_pattern_path_equals_the_matmul_path():
    torch.manual_seed(0)
    equal = torch.arange(4).repeat_interleave(6)
    cases = {"equal blocks": (equal, (1, 4, 6)), "gates over them": (equal.repeat(3), (3, 4, 6)),
             "unequal blocks": (torch.tensor([0, 0, 0, 1, 1, 2, 2, 2]), None),
             "interleaved": (torch.tensor([0, 1, 0, 1, 0, 1]), (3, 2, 1)),
             "out of order": (torch.tensor([0, 1, 1, 0]), None)}
    for name, (groups, pattern) in cases.items():
        norm = BlockNorm(groups)
        assert norm.pattern == pattern, name
        with torch.no_grad():
            norm.weight.normal_()
            norm.bias.normal_()
        x = (torch.randn(5, 3, len(groups)) * 3 + 1).requires_grad_()
        outs, grads = [], []
        for fused in (True, False):
            norm.fused = fused
            out = norm(x)
            outs.append(out)
            loss = (out * torch.arange(out.numel()).view_as(out)).sum()
            grads.append(torch.autograd.grad(loss, [x, norm.weight]))
        assert torch.allclose(outs[0], outs[1], atol=1e-5), name
        assert all(torch.allclose(a, b, atol=1e-3) for a, b in zip(*grads)), name
    # each group is normalised on its own: zero mean per group (weight 1, bias 0)
    plain = BlockNorm(equal.repeat(3))
    y = plain(torch.randn(7, 72) * 5 + 3).view(7, 3, 4, 6)
    assert torch.allclose(y.mean((1, 3)), torch.zeros(7, 4), atol=1e-5)


def test_subset_imagination_uses_the_subset_pattern():
    rssm = _rssm()
    w = rssm.step_weights(("ar", "nr"))
    assert w.gru_norm[-1] == (3, 2, 16) and w.in_norm[-1] == (1, 2, 8)  # deter 64 / 4 blocks, hidden 32 / 4


def test_the_fused_norm_learns_what_the_reference_path_learns():
    """20 updates of the ifactor agent from the same seed: the fused group norm's losses match the
    matmul reference path's to float noise (they diverge slowly through sampling)."""
    import numpy as np

    from latent_ecl.agents.pixel import batch_to_torch
    from latent_ecl.bench.pixels import _agent, _random_batch

    runs = []
    for fused in (True, False):
        agent, cfg = _agent("ifactor", "tiny", torch.device("cpu"))
        _set_fused(agent.world_model, fused)
        _set_fused(agent.actor_critic, fused)
        size = int(cfg.env.get("image_size", 64))
        batch = batch_to_torch(_random_batch(np.random.default_rng(0), 4, 16, size, 1), torch.device("cpu"))
        torch.manual_seed(1)
        runs.append([agent.update(batch)["wm/loss"] for _ in range(20)])
    fused, reference = np.array(runs)
    assert np.allclose(fused, reference, rtol=1e-3, atol=1e-3), (fused, reference)
    assert fused[-1] < fused[0]  # and it is learning
