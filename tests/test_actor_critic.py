"""Imagination actor-critic: pluggable reward, which blocks are imagined, slow critic, return scale,
DreamerV3's REINFORCE baseline."""

import pytest
import torch

from encoders.distributions import symlog, twohot_encode
from encoders.info_terms import InfoTermsConfig
from encoders.world_model import WorldModel, WorldModelConfig
from latent_ecl.policies.actor_critic import ActorCritic, ActorCriticConfig

A = 2


def _wm(layout="ifactor", strict=False):
    torch.manual_seed(0)
    cfg = WorldModelConfig(layout=layout, strict=strict, deter=32, stoch=8, classes=4, hidden=32, cnn_depth=4,
                           mlp_units=32, mlp_layers=1, reward_bins=31,
                           info=InfoTermsConfig(False, False, False))
    return WorldModel(cfg, 16, A)


def _start(wm, n=64):
    return {"deter": torch.randn(n, wm.rssm.deter_dim), "stoch": torch.zeros(n, wm.rssm.stoch_dim)}


def _ac(wm, reward_fn=None, **kw):
    cfg = ActorCriticConfig(**{"horizon": 5, "units": 32, "layers": 1, "bins": 31, "actor_lr": 3e-3,
                               "critic_lr": 3e-3, **kw})
    return ActorCritic(cfg, wm, A, reward_fn)


def test_ifactor_imagines_ar_with_actions_and_nr_without():
    wm = _wm(strict=True)
    ac = _ac(wm)
    assert ac.blocks == ("ar", "nr")
    traj = ac.imagine(_start(wm))
    rssm = wm.rssm
    d_ar, d_nr = rssm.block("ar").deter, rssm.block("nr").deter
    assert traj["deter"].shape == (6, 64, d_ar + d_nr)  # only ar and nr are rolled out
    assert traj["feat"].shape[-1] == rssm.feature_dim(("ar", "nr"))
    # the actor's inputs are detached, so its parameters reach the states only through actions
    params = list(ac.actor.parameters())
    g_nr = torch.autograd.grad(traj["deter"][1:, :, d_ar:].sum(), params, retain_graph=True,
                               allow_unused=True)
    assert all(g is None or g.abs().max() == 0 for g in g_nr)  # strict: nr never sees an action
    g_ar = torch.autograd.grad(traj["deter"][1:, :, :d_ar].sum(), params, allow_unused=True)
    assert sum(g.abs().sum() for g in g_ar if g is not None) > 0


def test_dreamer_imagines_its_single_block():
    wm = _wm("dreamer")
    ac = _ac(wm)
    assert ac.blocks == ("all",)
    assert ac.imagine(_start(wm))["deter"].shape == (6, 64, 32)


@pytest.mark.parametrize("grad", ["dynamics", "reinforce"])
def test_pluggable_reward_drives_the_actor(grad):
    """A reward callable that pays for the first action dimension: the policy learns to push it up."""
    wm = _wm()
    seen = []

    def reward_fn(traj):
        seen.append(traj["action"].shape)
        return traj["action"][..., 0]

    ac = _ac(wm, reward_fn, actor_grad=grad, entropy=0.0)
    start = _start(wm, 128)
    feat0 = wm.rssm.features(wm.rssm.select(start, ac.blocks))
    before = ac.policy(feat0).mean[..., 0].mean().item()
    for _ in range(60 if grad == "dynamics" else 150):
        metrics = ac.update(start)
    after = ac.policy(feat0).mean[..., 0].mean().item()
    assert seen and seen[0] == (5, 128, A)
    assert after > before + 0.3, (before, after)
    assert metrics["ac/imag_reward"] > 0.2
    # the world model was not trained by the actor-critic
    assert all(p.grad is None for p in wm.parameters())


def test_slow_critic_and_return_scale():
    wm = _wm()
    ac = _ac(wm, lambda traj: 10.0 * torch.ones(traj["action"].shape[:2]), starts=32)
    slow0 = [p.clone() for p in ac.slow_critic.parameters()]
    fast0 = [p.clone() for p in ac.critic.parameters()]
    ac.update(_start(wm))
    scale1 = ac.return_scale.item()
    for _ in range(5):
        ac.update(_start(wm))
    moved = sum((p - q).abs().sum().item() for p, q in zip(ac.slow_critic.parameters(), slow0))
    assert moved > 0  # the EMA copy follows the critic
    fast = sum((p - q).abs().sum().item() for p, q in zip(ac.critic.parameters(), fast0))
    assert fast > moved > 0  # the critic learns; its slow copy trails it
    assert ac.return_scale.item() != scale1
    assert all(not p.requires_grad for p in ac.slow_critic.parameters())


def _constant_value(net, value: float, bins):
    """Make a critic output the two-hot of `value` for any input: its mean is then `value`."""
    with torch.no_grad():
        net.out.weight.zero_()
        net.out.bias.copy_(torch.log(twohot_encode(symlog(torch.tensor(value)), bins).clamp_min(1e-30)))


@pytest.mark.parametrize("init, scale1, scale2", [("zero", 0.9, 0.9 + 0.01 * (180 - 0.9)),
                                                  ("first_batch", 90.0, 90.0 + 0.01 * (180 - 90.0))])
def test_return_scale_ema_starts_at_zero_as_in_dreamerv3(init, scale1, scale2):
    """Returns 0..100: P95 − P5 = 90. From zero, the first update gives rate · spread = 0.9 (then the
    floor of 1 applies); `first_batch` copies 90. The next batch (spread 180) is an EMA step either way."""
    ac = _ac(_wm(), retnorm_init=init)
    returns = torch.arange(101.0).reshape(1, 101)
    ac._update_return_scale(returns)
    assert ac.return_scale.item() == pytest.approx(scale1, rel=1e-5)
    ac._update_return_scale(2 * returns)
    assert ac.return_scale.item() == pytest.approx(scale2, rel=1e-5)


def test_advantage_subtracts_the_slow_critic_and_divides_by_the_floored_scale():
    ac = _ac(_wm())
    _constant_value(ac.critic, 2.0, ac.bins)
    _constant_value(ac.slow_critic, -3.0, ac.bins)
    feat = torch.randn(3, 4, ac.actor.body[0].in_features)
    returns = torch.tensor([1.0, 5.0, -2.0, 10.0]).expand(3, 4)
    ac.return_scale.fill_(0.5)  # below the floor of 1: divides by 1
    torch.testing.assert_close(ac.advantage(feat, returns), returns + 3.0)
    ac.return_scale.fill_(4.0)
    torch.testing.assert_close(ac.advantage(feat, returns), (returns + 3.0) / 4.0)
    fast = _ac(_wm(), actor_baseline="fast")
    _constant_value(fast.critic, 2.0, fast.bins)
    fast.return_scale.fill_(4.0)
    torch.testing.assert_close(fast.advantage(feat, returns), (returns - 2.0) / 4.0)


@pytest.mark.parametrize("baseline, init", [("slow", "zero"), ("fast", "first_batch")])
def test_reinforce_actor_loss_matches_a_hand_computed_example(baseline, init):
    """Rewards fixed per start state, continue = 1, critic V = 2 and slow critic V = −3 everywhere:
    returns, weights, scale and loss by hand. DreamerV3 (slow, zero): (R + 3) / max(0.01 · spread, 1);
    the old behaviour (fast, first_batch): (R − 2) / spread."""
    wm = _wm()
    with torch.no_grad():  # the continue head says 1 everywhere
        wm.cont_head.out.weight.zero_()
        wm.cont_head.out.bias.fill_(30.0)
    n, horizon, discount, lam = 16, 5, 0.9, 0.5
    reward = torch.linspace(0.0, 300.0, n).expand(horizon, n)
    ac = _ac(wm, lambda traj: reward, actor_grad="reinforce", entropy=0.0, actor_lr=0.0, discount=discount,
             lam=lam, actor_baseline=baseline, retnorm_init=init)
    _constant_value(ac.critic, 2.0, ac.bins)
    _constant_value(ac.slow_critic, -3.0, ac.bins)
    seen = {}
    imagine = ac.imagine
    ac.imagine = lambda start: seen.setdefault("traj", imagine(start))
    metrics = ac.update(_start(wm, n))

    rets, last = [], torch.full((n,), 2.0)  # R_H = V(s_H)
    for t in reversed(range(horizon)):
        last = reward[t] + discount * ((1 - lam) * 2.0 + lam * last)
        rets.append(last)
    returns = torch.stack(rets[::-1])  # (H, N)
    spread = torch.quantile(returns.reshape(-1), torch.tensor([0.05, 0.95]))
    spread = (spread[1] - spread[0]).item()
    if init == "zero":
        scale, base = max(0.01 * spread, 1.0), -3.0
        assert 0.01 * spread > 1.0  # the example reaches past the floor, so the rate shows
    else:
        scale, base = spread, 2.0
    weight = discount ** torch.arange(horizon, dtype=torch.float32)[:, None]  # still running at step t
    traj = seen["traj"]
    with torch.no_grad():
        logp = ac.policy(traj["feat"][:-1]).log_prob(traj["action"])
    expected = -(weight * logp * (returns - base) / scale).mean()
    ema = 0.01 * spread if init == "zero" else spread  # before the floor
    assert metrics["ac/return_scale"].item() == pytest.approx(ema, rel=1e-4)
    assert metrics["ac/imag_return"].item() == pytest.approx(returns.mean().item(), rel=1e-4)
    assert metrics["ac/actor_loss"].item() == pytest.approx(expected.item(), rel=1e-4)
