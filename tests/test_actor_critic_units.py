"""Imagination actor-critic, unit by unit: the actor and critic losses of one update against a hand
computation (continue < 1, a critic that varies over states, entropy bonus), start-state
subsampling, the optimisers' settings and state, what imagine returns, and construction checks.

Shape legend: H horizon, N start states, X policy features, A action dims.
"""

import copy
import math

import pytest
import torch

from encoders.distributions import TwoHot
from encoders.info_terms import InfoTermsConfig
from encoders.losses import twohot_nll
from encoders.world_model import WorldModel, WorldModelConfig
from latent_ecl.policies.actor_critic import ActorCritic, ActorCriticConfig

A, H = 2, 4


def _wm(layout="ifactor", strict=False):
    torch.manual_seed(0)
    cfg = WorldModelConfig(layout=layout, strict=strict, deter=16, stoch=4, classes=3, hidden=16,
                           cnn_depth=4, mlp_units=16, mlp_layers=1, reward_bins=15,
                           info=InfoTermsConfig(False, False, False))
    return WorldModel(cfg, 16, A)


def _ac(wm, reward_fn=None, blocks=None, **kw):
    cfg = ActorCriticConfig(**{"horizon": H, "units": 16, "layers": 1, "bins": 15, **kw})
    return ActorCritic(cfg, wm, A, reward_fn, blocks)


def _start(wm, n=12, seed=1):
    g = torch.Generator().manual_seed(seed)
    return {"deter": torch.randn(n, wm.rssm.deter_dim, generator=g),
            "stoch": torch.randn(n, wm.rssm.stoch_dim, generator=g)}


def _record_imagination(ac):
    """Keep the trajectory (and start states) that `update` imagines."""
    seen = {}
    imagine = ac.imagine

    def spy(start):
        seen["start"] = start
        seen["traj"] = imagine(start)
        return seen["traj"]
    ac.imagine = spy
    return seen


@pytest.mark.parametrize("grad", ["dynamics", "reinforce"])
def test_one_update_gives_the_hand_computed_actor_and_critic_losses(grad):
    """continue = 0.5 everywhere, rewards fixed per state, critic and slow critic random (so V varies
    over states and the two differ), entropy bonus on, return scale copied from the first batch."""
    wm = _wm()
    with torch.no_grad():
        wm.cont_head.out.weight.zero_()
        wm.cont_head.out.bias.zero_()  # sigmoid(0) = 0.5
    n, discount, lam, ent, reg = 12, 0.9, 0.7, 0.05, 0.5
    reward = torch.linspace(-5.0, 20.0, H * n).reshape(H, n)  # (H, N)
    ac = _ac(wm, lambda traj: reward, actor_grad=grad, discount=discount, lam=lam, entropy=ent,
             slow_critic_reg=reg, retnorm_init="first_batch", actor_lr=0.0, critic_lr=0.0)
    torch.manual_seed(3)
    for net in (ac.critic, ac.slow_critic):
        with torch.no_grad():
            net.out.weight.normal_(0.0, 2.0)
            net.out.bias.normal_(0.0, 2.0)
    critic, slow = copy.deepcopy(ac.critic), copy.deepcopy(ac.slow_critic)
    seen = _record_imagination(ac)
    metrics = ac.update(_start(wm, n))

    traj = seen["traj"]
    with torch.no_grad():
        feat = traj["feat"]  # (H+1, N, X)
        value = TwoHot(critic(feat), ac.bins).mean  # (H+1, N) by the critics before the update
        slow_value = TwoHot(slow(feat[:-1]), ac.bins).mean  # (H, N)
        rets, last = [], value[-1]
        for t in reversed(range(H)):  # R_t = r + γ c ((1 − λ) V_{t+1} + λ R_{t+1}), c = 0.5
            last = reward[t] + discount * 0.5 * ((1 - lam) * value[t + 1] + lam * last)
            rets.append(last)
        returns = torch.stack(rets[::-1])  # (H, N)
        q = torch.quantile(returns.reshape(-1), torch.tensor([0.05, 0.95]))
        scale = (q[1] - q[0]).item()
        assert scale > 1.0  # the copied spread, above the floor
        weight = (discount * 0.5) ** torch.arange(H, dtype=torch.float32)[:, None]  # (H, 1)
        policy = ac.policy(feat[:-1])
        entropy = (0.5 * math.log(2 * math.pi * math.e) + policy.std.log()).sum(-1)  # (H, N)
        if grad == "dynamics":
            objective = returns / scale
        else:
            objective = policy.log_prob(traj["action"]) * (returns - slow_value) / scale
        actor_loss = -(weight * (objective + ent * entropy)).mean()
        logits = critic(feat[:-1])
        critic_loss = (weight * (twohot_nll(logits, returns, ac.bins)
                                 + reg * twohot_nll(logits, slow_value, ac.bins))).mean()
    for new, old, fast in zip(ac.slow_critic.parameters(), slow.parameters(), critic.parameters()):
        torch.testing.assert_close(new, old + 0.02 * (fast - old))  # the slow critic's EMA step
    assert metrics["ac/return_scale"].item() == pytest.approx(scale, rel=1e-5)
    assert metrics["ac/imag_return"].item() == pytest.approx(returns.mean().item(), rel=1e-5)
    assert metrics["ac/imag_reward"].item() == pytest.approx(reward.mean().item(), rel=1e-5)
    assert metrics["ac/entropy"].item() == pytest.approx(entropy.mean().item(), rel=1e-5)
    assert metrics["ac/action_std"].item() == pytest.approx(policy.std.mean().item(), rel=1e-5)
    assert metrics["ac/actor_loss"].item() == pytest.approx(actor_loss.item(), rel=1e-4)
    assert metrics["ac/critic_loss"].item() == pytest.approx(critic_loss.item(), rel=1e-4)


def test_update_reports_exactly_its_metrics():
    wm = _wm()
    ac = _ac(wm)
    metrics = ac.update(_start(wm))
    assert set(metrics) == {"ac/actor_loss", "ac/critic_loss", "ac/imag_reward", "ac/imag_return",
                            "ac/return_scale", "ac/entropy", "ac/action_std", "ac/actor_grad_norm",
                            "ac/critic_grad_norm"}
    assert metrics["ac/actor_grad_norm"] > 0 and metrics["ac/critic_grad_norm"] > 0
    assert all(not v.requires_grad for v in metrics.values())


@pytest.mark.parametrize("starts, n", [(4, 10), (1, 10), (0, 10), (10, 10), (16, 10)])
def test_update_imagines_from_starts_distinct_given_states_or_all_of_them(starts, n):
    wm = _wm()
    ac = _ac(wm, starts=starts)
    seen = _record_imagination(ac)
    start = _start(wm, n)
    ac.update(start)
    got = seen["start"]
    if 0 < starts < n:
        assert got["deter"].shape == (starts, wm.rssm.deter_dim)
        rows = [int((start["deter"] == row).all(-1).nonzero()) for row in got["deter"]]  # each a given row
        assert len(set(rows)) == starts
        torch.testing.assert_close(got["stoch"], start["stoch"][rows])  # picked together with its deter
    else:
        assert torch.equal(got["deter"], start["deter"]) and torch.equal(got["stoch"], start["stoch"])
    assert not got["deter"].requires_grad


def test_the_actor_loss_sends_no_gradient_into_the_critic_or_the_world_model():
    """The critic and the world model are frozen while the actor's loss is built: when the actor
    steps, neither holds a gradient (the critic's own loss comes after)."""
    wm = _wm()
    ac = _ac(wm)
    at_actor_step = {}
    step = ac.actor_opt.step

    def spy():
        at_actor_step["critic"] = [p.grad for p in ac.critic.parameters()]
        at_actor_step["wm"] = [p.grad for p in wm.parameters()]
        at_actor_step["actor"] = [p.grad for p in ac.actor.parameters()]
        return step()
    ac.actor_opt.step = spy
    ac.update(_start(wm))
    assert all(g is None for g in at_actor_step["critic"]) and all(g is None for g in at_actor_step["wm"])
    assert all(g is not None for g in at_actor_step["actor"])
    assert all(p.requires_grad for p in list(ac.critic.parameters()) + list(wm.parameters()))


def test_the_optimisers_take_adam_first_steps_of_their_own_lr_and_eps():
    """Adam's first step moves each parameter by −lr · g / (|g| + eps), g its (clipped) gradient."""
    wm = _wm()
    ac = _ac(wm, actor_lr=0.01, critic_lr=0.02, eps=0.05)
    before = {"actor": [p.detach().clone() for p in ac.actor.parameters()],
              "critic": [p.detach().clone() for p in ac.critic.parameters()]}
    ac.update(_start(wm))
    for name, lr in (("actor", 0.01), ("critic", 0.02)):
        for p, p0 in zip(getattr(ac, name).parameters(), before[name]):
            g = p.grad
            torch.testing.assert_close(p.detach() - p0, -lr * g / (g.abs() + 0.05), atol=1e-6, rtol=1e-4)


def test_optimiser_state_round_trips_through_its_dict():
    wm = _wm()
    ac = _ac(wm, actor_lr=1e-3, critic_lr=2e-3)
    for _ in range(2):
        ac.update(_start(wm))
    state = ac.optim_state_dict()
    assert set(state) == {"actor", "critic"}
    fresh = _ac(wm, actor_lr=1e-3, critic_lr=2e-3)
    fresh.load_optim_state_dict(copy.deepcopy(state))
    for name in ("actor", "critic"):
        want, got = state[name], getattr(fresh, f"{name}_opt").state_dict()
        assert got["param_groups"] == want["param_groups"]
        assert want["state"] and set(got["state"]) == set(want["state"])
        for key, s in want["state"].items():
            assert all(torch.equal(s[k], got["state"][key][k]) for k in s)


def test_policy_std_lies_between_the_configured_bounds():
    ac = _ac(_wm(), min_std=0.2, max_std=0.5)
    feat = torch.randn(6, ac.actor.body[0].in_features) * 10
    raw = ac.actor(feat).chunk(2, -1)[1]
    std = ac.policy(feat).std
    torch.testing.assert_close(std, 0.3 * torch.sigmoid(raw + 2.0) + 0.2)
    assert std.min() >= 0.2 and std.max() <= 0.5


def test_a_fresh_critic_predicts_zero_everywhere():
    ac = _ac(_wm())
    feat = torch.randn(3, 5, ac.actor.body[0].in_features)
    torch.testing.assert_close(ac.value(feat).mean, torch.zeros(3, 5), atol=1e-6, rtol=0)
    torch.testing.assert_close(ac.value(feat, slow=True).mean, torch.zeros(3, 5), atol=1e-6, rtol=0)


def test_the_index_buffers_are_not_checkpointed():
    ac = _ac(_wm())
    keys = set(ac.state_dict())
    assert {"rel_deter", "rel_stoch"}.isdisjoint(keys)
    assert {"return_scale", "return_scale_init", "bins"} <= keys


def test_imagine_rolls_the_given_blocks_for_the_given_horizon():
    """blocks=(an,) imagines its closure, every block; rel_feat holds the reward-relevant parts."""
    wm = _wm()
    rssm = wm.rssm
    ac = _ac(wm, blocks=("an",))
    assert ac.blocks == rssm.names
    n = 5
    traj = ac.imagine(_start(wm, n), horizon=2)
    assert set(traj) == {"feat", "rel_feat", "deter", "stoch", "action", "blocks"}
    assert traj["blocks"] == rssm.names
    assert traj["deter"].shape == (3, n, rssm.deter_dim) and traj["stoch"].shape == (3, n, rssm.stoch_dim)
    assert traj["action"].shape == (2, n, A)
    torch.testing.assert_close(traj["feat"], torch.cat([traj["deter"], traj["stoch"]], -1))
    full = {"deter": traj["deter"], "stoch": traj["stoch"]}
    torch.testing.assert_close(traj["rel_feat"], wm.relevant_features(full))


def test_the_compiled_imagination_runs_the_eager_rollout_first():
    wm = _wm()
    ac = _ac(wm)
    ac.compile_imagination()
    start = _start(wm, 3)
    torch.manual_seed(7)
    first = ac.compiled_imagine(start)
    torch.manual_seed(7)
    eager = ac.imagine(start)
    assert ac.compiled_imagine.calls == 1
    for key in ("feat", "action"):
        assert torch.equal(first[key], eager[key])


def test_blocks_that_miss_or_do_not_close_over_the_reward_relevant_ones_are_errors():
    wm = _wm(strict=True)
    with pytest.raises(ValueError, match=r"imagined blocks \('nr',\) must include the reward-relevant blocks "
                                         r"\('ar', 'nr'\)"):
        _ac(wm, blocks=("nr",))
    wm.relevant = ("ar",)  # as a layout whose reward-relevant block reads another one would have
    with pytest.raises(ValueError, match=r"reward-relevant blocks \('ar',\) are not closed under prior "
                                         r"parents \(imagination would need \('ar', 'nr'\)\)"):
        _ac(wm)
