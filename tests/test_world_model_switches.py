"""The world-model switches that close the block model's leaks, each against the behaviour it
promises: the `diagonal` layout, the action in the controllable blocks' prior heads, the joint
controllability term, the minimality-decoder switch and the KL weight tied to the image loss; and
the default path, which must stay what it was."""

import pytest
import torch

from encoders.info_terms import InfoTerms, InfoTermsConfig
from encoders.layouts import make_layout
from encoders.rssm import BlockRSSM
from encoders.world_model import WorldModel, WorldModelConfig
from latent_ecl.errors import ConfigError
from latent_ecl.policies.actor_critic import ActorCritic, ActorCriticConfig
from latent_ecl.runtime.config import Config
from latent_ecl.runtime.typed_config import load

A = 2
IMAGE = 16
SMALL = dict(deter=32, stoch=8, classes=4, hidden=32, cnn_depth=4, mlp_units=32, mlp_layers=1, reward_bins=31)


def _rssm(layout="ifactor", action_input="gru", discrete=True, action_dim=A):
    torch.manual_seed(0)
    blocks = make_layout(layout, 64, 8, 32, action_input=action_input)
    return BlockRSSM(blocks, action_dim, 40, classes=4, discrete=discrete)


def _wm(info=None, **kw):
    torch.manual_seed(0)
    cfg = WorldModelConfig(**{**SMALL, **kw}, info=info or InfoTermsConfig(units=16))
    return WorldModel(cfg, IMAGE, A)


def _batch(B=3, T=5, seed=1):
    g = torch.Generator().manual_seed(seed)
    first = torch.zeros(B, T, dtype=torch.bool)
    first[:, 0] = True
    return {"obs": torch.randint(0, 256, (B, T, IMAGE, IMAGE, 3), dtype=torch.uint8, generator=g),
            "action": torch.rand(B, T, A, generator=g) * 2 - 1, "reward": torch.rand(B, T, generator=g),
            "is_first": first, "is_terminal": torch.zeros(B, T, dtype=torch.bool)}


def _idx(rssm, part, name):
    """Indices of block `name` in a full-layout axis: deter, z (stoch features) or param (prior)."""
    return torch.as_tensor(getattr(rssm, f"{part}_idx")[rssm.names.index(name)])


def _state(rssm, n=4, grad=False):
    deter = torch.randn(n, rssm.deter_dim, requires_grad=grad)
    stoch = torch.randn(n, rssm.stoch_dim, requires_grad=grad)
    return {"deter": deter, "stoch": stoch}


# -- diagonal layout --------------------------------------------------------------------------------
@pytest.mark.parametrize("discrete", [True, False])
def test_diagonal_priors_read_only_their_own_block_and_the_action_only_into_ar_an(discrete):
    rssm = _rssm("diagonal", discrete=discrete)
    assert {b.name: b.parents for b in rssm.blocks} == {"ar": ("ar",), "an": ("an",), "nr": ("nr",),
                                                        "nn": ("nn",)}
    start = _state(rssm, grad=True)
    actions = torch.randn(4, 4, A, requires_grad=True)  # (steps, N, A)
    w, state, priors = rssm.step_weights(), start, []
    for t in range(4):  # several steps: no path between blocks at any horizon
        state = rssm.img_step(w, state, actions[t], sample=False)
        priors.append(state["prior"])
    priors = torch.stack(priors)
    for target in rssm.names:
        gd, gs, ga = torch.autograd.grad(priors[..., _idx(rssm, "param", target)].sum(),
                                         (start["deter"], start["stoch"], actions), retain_graph=True)
        for source in rssm.names:
            dep = gd[:, _idx(rssm, "deter", source)].abs().sum() + gs[:, _idx(rssm, "z", source)].abs().sum()
            if source == target:
                assert dep > 0, (target, source)
            else:
                assert dep.item() == 0.0, (target, source)
        assert (ga.abs().max().item() > 0) == (target in ("ar", "an")), target


def test_diagonal_is_a_layout_name_with_checked_options():
    wm = _wm(layout="diagonal")
    assert wm.relevant == ("ar", "nr") and wm.irrelevant == ("an", "nn")
    assert wm.rssm.closure(("ar",)) == ("ar",)  # imagining ar alone is possible now
    ac = ActorCritic(ActorCriticConfig(horizon=3, units=16, layers=1, bins=31), wm, A)
    assert ac.blocks == ("ar", "nr")
    with pytest.raises(ValueError, match="valid layouts: dreamer, ifactor, diagonal"):
        make_layout("diag", 8, 4, 8)
    with pytest.raises(ValueError, match="strict applies to the 'ifactor' layout"):
        make_layout("diagonal", 8, 4, 8, strict=True)


# -- the action in the controllable blocks' prior heads ---------------------------------------------
@pytest.mark.parametrize("discrete", [True, False])
def test_prior_head_action_bypasses_every_controllable_memory(discrete):
    head = _rssm(action_input="prior_head", discrete=discrete)
    assert [b.name for b in head.blocks if b.action_in_head] == ["ar", "an"]
    state = _state(head)
    action = torch.randn(4, A, requires_grad=True)
    nxt = head.img_step(head.step_weights(), state, action, sample=False)

    def dep(x):
        g, = torch.autograd.grad(x.sum(), action, retain_graph=True)
        return g.abs().max().item()

    for name in ("ar", "an"):
        assert dep(nxt["deter"][:, _idx(head, "deter", name)]) == 0.0  # h^k holds no copy of a_{t-1}
        assert dep(nxt["prior"][:, _idx(head, "param", name)]) > 0  # but k's prior reads it
    for name in ("nr", "nn"):
        assert dep(nxt["prior"][:, _idx(head, "param", name)]) == 0.0
    # the default path: the action is in h^ar and h^an (so the check above can fail)
    gru = _rssm(discrete=discrete)
    nxt = gru.img_step(gru.step_weights(), _state(gru), action, sample=False)
    assert dep(nxt["deter"][:, _idx(gru, "deter", "ar")]) > 0
    assert dep(nxt["deter"][:, _idx(gru, "deter", "an")]) > 0


def test_prior_head_action_in_observe_follows_the_replay_convention():
    """action[t] = a_{t-1}: ar's deter at t ignores it, ar's prior at t reads it, and an episode
    start zeroes it, as it zeroes the GRU's input."""
    rssm = _rssm(action_input="prior_head")
    B, T = 2, 4
    embed = torch.randn(B, T, 40)
    action = torch.randn(B, T, A, requires_grad=True)
    first = torch.zeros(B, T, dtype=torch.bool)
    first[:, 0] = first[1, 2] = True
    out = rssm.observe(embed, action, first, sample=False)
    t = 1
    ar_deter = out["deter"][0, t, _idx(rssm, "deter", "ar")]
    ar_prior = out["prior"][0, t, _idx(rssm, "param", "ar")]
    g_deter, = torch.autograd.grad(ar_deter.sum(), action, retain_graph=True)
    g_prior, = torch.autograd.grad(ar_prior.sum(), action, retain_graph=True)
    assert g_deter.abs().max().item() == 0.0
    assert g_prior[0, t].abs().max() > 0 and g_prior[0, t + 1:].abs().max().item() == 0.0
    g_start, = torch.autograd.grad(out["prior"][1, 2, _idx(rssm, "param", "ar")].sum(), action)
    assert g_start[1, 2].abs().max().item() == 0.0


def test_prior_head_subset_imagination_matches_full_model():
    rssm = _rssm(action_input="prior_head")
    state, action = _state(rssm, 6), torch.randn(6, A)
    rel = ("ar", "nr")
    full = rssm.select(rssm.img_step(rssm.step_weights(), state, action, sample=False), rel)
    sub = rssm.img_step(rssm.step_weights(rel), rssm.select(state, rel), action, sample=False)
    assert torch.allclose(sub["deter"], full["deter"], atol=1e-5)
    assert torch.allclose(sub["stoch"], full["stoch"], atol=1e-5)


def test_prior_head_reward_and_continue_heads_read_the_previous_action():
    wm = _wm(action_input="prior_head")
    rel_dim = wm.rssm.feature_dim(wm.relevant)
    assert wm.reward_head.body[0].in_features == rel_dim + A
    assert _wm().reward_head.body[0].in_features == rel_dim  # default: features only
    torch.nn.init.normal_(wm.reward_head.out.weight)  # zero-initialised: make the output depend on inputs
    rel = torch.randn(5, rel_dim)
    prev_action = torch.randn(5, A, requires_grad=True)
    out = wm.reward(rel, prev_action).logits.sum() + wm.cont(rel, prev_action).logits.sum()
    g, = torch.autograd.grad(out, prev_action)
    assert g.abs().min() > 0
    with pytest.raises(ValueError, match="pass prev_action"):
        wm.reward(rel)
    # the loss and the actor-critic's imagination pass it: the imagined reward changes with the action
    loss, _, post = wm.loss(_batch())
    assert torch.isfinite(loss)
    ac = ActorCritic(ActorCriticConfig(horizon=3, units=16, layers=1, bins=31), wm, A)
    start = {k: post[k][:, -1].detach() for k in ("deter", "stoch")}
    traj = ac.imagine(start)
    other = {**traj, "action": traj["action"] + 0.5}
    assert not torch.allclose(ac.model_reward(traj), ac.model_reward(other))
    assert torch.isfinite(ac.update(start)["ac/imag_return"])


# -- joint controllability --------------------------------------------------------------------------
def _action_only(mode):
    return InfoTermsConfig(action_max=True, action_min=False, reward_min=False, irrelevant_recon=False,
                           units=16, action_max_mode=mode)


def _last_step_grad(wm, post, batch, name, an_shift=0):
    """The information terms' gradient into z^name at the last step, with z^an changed there by
    `an_shift` (rolled features; s_{t-1} stays as it was); and the metrics."""
    rssm = wm.rssm
    stoch = post["stoch"].clone()
    an = _idx(rssm, "z", "an")
    stoch[:, -1, an] = stoch[:, -1, an].roll(an_shift, -1)
    stoch.requires_grad_(True)
    loss, metrics = wm.info({**post, "stoch": stoch}, batch["action"], batch["reward"], batch["is_first"])
    g, = torch.autograd.grad(loss, stoch)
    return g[:, -1, _idx(rssm, "z", name)], metrics


def test_joint_term_alone_sends_the_encoder_the_controllability_gradient():
    """Per block, the gradient into z^ar at step t does not depend on z^an_t and comes from ar's own
    predictor; jointly it depends on z^an_t, and ar's own predictor (still trained, for its logged
    estimate) sends nothing."""
    batch = _batch()
    for mode in ("per_block", "joint"):
        wm = _wm(info=_action_only(mode))
        post = {k: v.detach() for k, v in wm.observe(batch).items()}
        g, metrics = _last_step_grad(wm, post, batch, "ar")
        g_an_changed, _ = _last_step_grad(wm, post, batch, "ar", an_shift=1)
        assert g.abs().sum() > 0
        assert torch.equal(g, g_an_changed) == (mode == "per_block"), mode
        assert ("info/action_mi_joint" in metrics) == (mode == "joint")
        assert {"info/action_mi_ar", "info/action_mi_an"} <= set(metrics)
        k, units = wm.rssm.names.index("ar"), wm.cfg.info.units
        with torch.no_grad():  # move ar's own predictor: its hidden units are group k's
            wm.info.action_pred.hidden[0].weight[:, k * units:(k + 1) * units] += 1.0
        g_moved, _ = _last_step_grad(wm, post, batch, "ar")
        assert torch.equal(g, g_moved) == (mode == "joint"), mode


def _copies_of_the_action(duplicate: bool, B=64, T=8):
    """A posterior where z^ar's first slot is the (4-level) action and z^an's first slot is the
    same action (`duplicate`) or an independent draw; 1-D actions with a little noise."""
    rssm = _rssm(action_dim=1)
    g = torch.Generator().manual_seed(3)
    level = torch.randint(0, 4, (B, T), generator=g)
    action = ((level.float() - 1.5) / 2 + 0.05 * torch.randn(B, T, generator=g)).unsqueeze(-1)
    stoch = torch.zeros(B, T, rssm.num_vars, 4)
    other = level if duplicate else torch.randint(0, 4, (B, T), generator=g)
    for name, value in (("ar", level), ("an", other)):
        slot = int(rssm.var_idx[rssm.names.index(name)][0])
        stoch[:, :, slot] = torch.nn.functional.one_hot(value, 4).float()
    post = {"deter": torch.zeros(B, T, rssm.deter_dim), "stoch": stoch.flatten(2)}
    first = torch.zeros(B, T, dtype=torch.bool)
    first[:, 0] = True
    return rssm, post, action, torch.zeros(B, T), first


def _trained_estimates(duplicate: bool) -> dict[str, float]:
    rssm, post, action, reward, first = _copies_of_the_action(duplicate)
    torch.manual_seed(0)
    info = InfoTerms(_action_only("joint"), rssm, 1)
    opt = torch.optim.Adam(info.parameters(), 1e-2)
    for _ in range(150):
        loss, metrics = info(post, action, reward, first)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return {k.split("_")[-1]: float(v) for k, v in metrics.items() if k.startswith("info/action_mi_")}


def test_joint_term_counts_a_duplicated_action_once():
    mi = _trained_estimates(duplicate=True)  # both blocks carry the action
    assert mi["joint"] > 1.0 and mi["ar"] > 1.0 and mi["an"] > 1.0
    assert mi["ar"] + mi["an"] > 1.6 * mi["joint"]  # the per-block sum pays for both copies
    mi = _trained_estimates(duplicate=False)  # only ar carries it: the two agree
    assert mi["an"] < 0.2 and abs(mi["ar"] + mi["an"] - mi["joint"]) < 0.2 * mi["joint"]


# -- KL weight tied to the image loss ---------------------------------------------------------------
_KL_ONLY = dict(image_scale=0.0, reward_scale=0.0, cont_scale=0.0,
                info=InfoTermsConfig(False, False, False, irrelevant_recon=False))


def _loss(wm, batch):
    torch.manual_seed(2)
    return wm.loss(batch)


def test_kl_image_norm_scales_the_kl_term_by_the_stated_factor():
    batch, other = _batch(), _batch(seed=4)
    base, metrics, _ = _loss(_wm(**_KL_ONLY), batch)  # with the other terms off, the loss is the KL
    assert "wm/kl_weight" not in metrics
    pixels, metrics, _ = _loss(_wm(**_KL_ONLY, kl_image_norm="pixels", kl_image_coef=1e-3), batch)
    assert float(metrics["wm/kl_weight"]) == pytest.approx(1e-3 * IMAGE * IMAGE * 3)
    assert pixels.item() == pytest.approx(base.item() * 1e-3 * IMAGE * IMAGE * 3, rel=1e-6)

    wm = _wm(**_KL_ONLY, kl_image_norm="running", kl_image_coef=0.5, kl_image_decay=0.9)
    first, m1, _ = _loss(wm, batch)  # the EMA starts at the first batch's image loss
    assert first.item() == pytest.approx(base.item() * 0.5 * float(m1["wm/image_loss"]), rel=1e-6)
    base2, _, _ = _loss(_wm(**_KL_ONLY), other)
    second, m2, _ = _loss(wm, other)
    ema = 0.9 * float(m1["wm/image_loss"]) + 0.1 * float(m2["wm/image_loss"])
    assert float(m2["wm/kl_weight"]) == pytest.approx(0.5 * ema, rel=1e-6)
    assert second.item() == pytest.approx(base2.item() * 0.5 * ema, rel=1e-5)
    wm.eval()  # evaluation reads the EMA without moving it
    _loss(wm, batch)
    assert float(wm.image_loss_ema) == pytest.approx(ema, rel=1e-6)
    assert "image_loss_ema" not in _wm().state_dict()  # the default keeps its state dict


# -- config keys, bad values, and the default path -------------------------------------------------
SWITCHES = ["model.layout=diagonal", "model.action_input=prior_head", "model.info.action_max_mode=joint",
            "model.info.irrelevant_recon=false", "model.kl_image_norm=running", "model.kl_image_coef=0.5"]


def test_switches_are_dotted_config_keys_and_bad_values_name_the_choices():
    size = [f"model.{k}={v}" for k, v in SMALL.items()] + ["model.info.units=16"]
    cfg = load(Config, [], size + SWITCHES).model
    got = (cfg.layout, cfg.action_input, cfg.info.action_max_mode, cfg.info.irrelevant_recon,
           cfg.kl_image_norm, cfg.kl_image_coef)
    assert got == ("diagonal", "prior_head", "joint", False, "running", 0.5)
    wm = WorldModel(cfg, IMAGE, A)
    assert not hasattr(wm, "irrelevant_decoder") and wm.info.joint and wm.heads_read_action
    loss, metrics, _ = wm.loss(_batch())
    assert torch.isfinite(loss) and "info/action_mi_joint" in metrics and "wm/kl_weight" in metrics
    for key, choices in (("model.layout", "'dreamer', 'ifactor', 'diagonal'"),
                         ("model.action_input", "'gru', 'prior_head'"),
                         ("model.info.action_max_mode", "'per_block', 'joint'"),
                         ("model.kl_image_norm", "'off', 'pixels', 'running'")):
        with pytest.raises(ConfigError, match=choices):
            load(Config, [], [f"{key}=bogus"])
    # built directly, without the config loader, the model checks them too
    for kw, choices in (({"layout": "bogus"}, "dreamer, ifactor, diagonal"),
                        ({"action_input": "bogus"}, "gru, prior_head"),
                        ({"kl_image_norm": "bogus"}, "off, pixels, running"),
                        ({"info": InfoTermsConfig(action_max_mode="bogus")}, "per_block, joint")):
        with pytest.raises(ValueError, match=choices):
            _wm(**kw)
    with pytest.raises(ValueError, match=r"kl_image_decay must be in \[0, 1\)"):
        _wm(kl_image_norm="running", kl_image_decay=1.0)


# The default world model's loss on `_batch()` (torch.manual_seed(2) before it) and the model built
# after torch.manual_seed(0), computed with the code before the switches existed. A change of
# parameter shapes, of their creation order or of the loss moves these far beyond the tolerance.
BEFORE_SWITCHES = {"discrete": 196.68846130371094, "gaussian": 208.38121032714844}


@pytest.mark.parametrize("latent", ["discrete", "gaussian"])
def test_default_path_is_unchanged(latent):
    common = dict(latent=latent, block_kl_scale={"an": 0.5, "nn": 0.25})
    default = _wm(**common)
    explicit = _wm(**common, layout="ifactor", strict=False, action_input="gru", kl_image_norm="off",
                   info=InfoTermsConfig(units=16, action_max_mode="per_block", irrelevant_recon=True))
    assert default.state_dict().keys() == explicit.state_dict().keys()
    loss, metrics, _ = _loss(default, _batch())
    loss_explicit, metrics_explicit, _ = _loss(explicit, _batch())
    assert loss.item() == loss_explicit.item()
    assert all(metrics[k].item() == metrics_explicit[k].item() for k in metrics)
    assert loss.item() == pytest.approx(BEFORE_SWITCHES[latent], rel=1e-4)
