"""Imagination actor-critic: pluggable reward, which blocks are imagined, slow critic, return scale."""

import pytest
import torch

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
    cfg = ActorCriticConfig(horizon=5, units=32, layers=1, bins=31, actor_lr=3e-3, critic_lr=3e-3, **kw)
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
