"""Wiring tests: correct functions called the right way inside the pieces that use them.

Each test here fails for a realistic one-line bug in how a piece is wired (the EMA of the CMI
mask, the stop-gradients of the KL balance, the discount the actor-critic passes to its returns,
replay windows at the ring's wrap), not only for a bug inside a pure function."""

import copy
import math

import numpy as np
import pytest
import torch

import latent_ecl.ecl.masks.con as con_module
from encoders.distributions import TwoHot
from encoders.info_terms import InfoTermsConfig
from encoders.world_model import WorldModel, WorldModelConfig
from latent_ecl.ecl.masks import ConMask
from latent_ecl.policies.actor_critic import ActorCritic, ActorCriticConfig
from latent_ecl.runtime.replay import Replay


# -- ConMask.update: EMA, NaN estimates, the threshold ----------------------------------------------------
def test_con_mask_update_is_an_ema_that_keeps_the_old_value_where_the_estimate_is_nan(monkeypatch):
    con = ConMask(2, threshold=0.1, ema=0.75)
    assert torch.equal(con.cmi, torch.full((2, 3), 0.1))  # starts at the threshold: fully connected
    estimates = iter([torch.tensor([[math.nan, 0.5, 0.0], [0.1, math.nan, 0.9]]),
                      torch.tensor([[math.nan, 0.5, 0.0], [0.1, math.nan, -0.1]])])
    monkeypatch.setattr(con_module, "conditional_mutual_information", lambda *args: next(estimates))
    batch = {"x": None, "action": None, "x_next": None}

    class Model:
        def view(self):
            return None

    con.update(Model(), batch)
    expected = torch.tensor([[0.1, 0.75 * 0.1 + 0.25 * 0.5, 0.75 * 0.1], [0.1, 0.1, 0.75 * 0.1 + 0.25 * 0.9]])
    assert torch.allclose(con.cmi, expected)
    con.update(Model(), batch)
    expected = 0.75 * expected + 0.25 * torch.tensor([[0.1, 0.5, 0.0], [0.1, 0.1, -0.1]])
    expected[0, 0], expected[1, 1] = 0.1, 0.1  # NaN estimates (the diagonal) keep the old value
    assert torch.allclose(con.cmi, expected)
    assert con.n_updates == 2
    # an estimate exactly at the threshold is an edge (>=), just below it is not
    con.cmi = torch.tensor([[0.0, 0.1, 0.0999], [0.0, 0.0, 0.1]])
    assert con.mask().tolist() == [[True, True, False], [False, True, True]]


# -- the KL balance inside WorldModel.loss ------------------------------------------------------------
def _kl_only_world_model(kl_dyn: float, kl_rep: float) -> WorldModel:
    info = InfoTermsConfig(action_max=False, action_min=False, reward_min=False, irrelevant_recon=False)
    cfg = WorldModelConfig(layout="ifactor", deter=16, stoch=4, classes=4, hidden=16, cnn_depth=4,
                           mlp_units=16, mlp_layers=1, reward_bins=31, kl_dyn=kl_dyn, kl_rep=kl_rep,
                           free_nats=0.0, image_scale=0.0, reward_scale=0.0, cont_scale=0.0, info=info)
    return WorldModel(cfg, 16, 1)


def _one_step_batch():
    # T = 1: the first step's GRU state does not depend on earlier posteriors, so the KL reaches the
    # encoder only through the posterior and the prior only through its own head
    return {"obs": torch.randint(0, 255, (4, 1, 16, 16, 3), dtype=torch.uint8),
            "action": torch.zeros(4, 1, 1), "reward": torch.zeros(4, 1),
            "is_first": torch.ones(4, 1, dtype=torch.bool),
            "is_terminal": torch.zeros(4, 1, dtype=torch.bool)}


def _grad_norm(module) -> float:
    return sum(float(p.grad.abs().sum()) for p in module.parameters() if p.grad is not None)


@pytest.mark.parametrize("kl_dyn, kl_rep", [(0.0, 1.0), (1.0, 0.0)])
def test_the_kl_balance_routes_dyn_to_the_prior_and_rep_to_the_representation(kl_dyn, kl_rep):
    torch.manual_seed(0)
    wm = _kl_only_world_model(kl_dyn, kl_rep)
    loss, _, _ = wm.loss(_one_step_batch())
    assert float(loss.detach()) > 0
    loss.backward()
    encoder, prior = _grad_norm(wm.encoder), _grad_norm(wm.rssm.prior_hidden) + _grad_norm(wm.rssm.prior_out)
    if kl_rep == 0:  # only dyn = KL(sg(post) || prior): trains the prior, never the representation
        assert encoder == 0 and prior > 0
    else:  # only rep = KL(post || sg(prior)): trains the representation, never the prior
        assert encoder > 0 and prior == 0


# -- the returns ActorCritic.update trains on ---------------------------------------------------------
def test_actor_critic_trains_on_the_lambda_returns_of_its_discount():
    torch.manual_seed(1)
    info = InfoTermsConfig(action_max=False, action_min=False, reward_min=False, irrelevant_recon=False)
    wm = WorldModel(WorldModelConfig(layout="dreamer", deter=16, stoch=4, classes=4, hidden=16, cnn_depth=4,
                                     mlp_units=16, mlp_layers=1, reward_bins=31, info=info), 16, 1)
    seen = {}

    def reward_fn(traj):
        seen["traj"] = traj
        H, N = traj["action"].shape[:2]
        return torch.arange(1, H + 1, dtype=torch.float32)[:, None].expand(H, N) * 0.1  # varies over time

    cfg = ActorCriticConfig(horizon=5, discount=0.9, lam=0.8, units=16, layers=1, bins=31)
    ac = ActorCritic(cfg, wm, 1, reward_fn)
    critic0 = copy.deepcopy(ac.critic)
    start = {"deter": torch.randn(6, 16), "stoch": torch.nn.functional.one_hot(
        torch.randint(0, 4, (6, 4)), 4).float().flatten(1)}
    metrics = ac.update(start)
    traj = seen["traj"]
    with torch.no_grad():
        reward = reward_fn(traj)
        cont = wm.cont(traj["rel_feat"][1:]).mean
        value = TwoHot(critic0(traj["feat"]), ac.bins).mean  # the critic the update bootstrapped from
        # R_t = r_t + gamma c_t ((1 - lambda) v_{t+1} + lambda R_{t+1}), R_H = v_H, written out by hand
        R = [value[-1]]
        for t in reversed(range(cfg.horizon)):
            R.append(reward[t] + cfg.discount * cont[t] * ((1 - cfg.lam) * value[t + 1] + cfg.lam * R[-1]))
        returns = torch.stack(R[1:][::-1])
    assert float(metrics["ac/imag_return"]) == pytest.approx(float(returns.mean()), rel=1e-5)
    R = [value[-1]]  # the same with discount 1 differs: the test can tell
    for t in reversed(range(cfg.horizon)):
        R.append(reward[t] + cont[t] * ((1 - cfg.lam) * value[t + 1] + cfg.lam * R[-1]))
    undiscounted = torch.stack(R[1:]).mean()
    assert abs(float(undiscounted) - float(returns.mean())) > 1e-3


# -- replay windows at the ring's wrap and at episode starts ------------------------------------------
def _stream(replay, n, episode_length):
    for i in range(n):
        replay.add({"index": np.int64(i), "is_first": np.bool_(i % episode_length == 0)})


def test_replay_windows_across_the_capacity_wrap_are_consecutive_steps():
    replay = Replay(capacity=64, chunk_size=16)
    _stream(replay, 150, episode_length=1000)  # wrapped twice; holds steps 86..149
    batch = replay.sample(200, 5, np.random.default_rng(0))
    idx = batch["index"]
    assert (np.diff(idx, axis=1) == 1).all()  # consecutive, also where the ring wraps
    assert idx.min() >= 150 - 64 and idx.max() <= 149
    assert (idx[:, 0] % 64 > 59).any()  # some windows really cross the wrap


def test_within_episode_windows_may_start_on_a_first_step_but_never_contain_a_later_one():
    replay = Replay(capacity=256)
    _stream(replay, 100, episode_length=10)
    batch = replay.sample(500, 4, np.random.default_rng(1), within_episode=True)
    assert not batch["is_first"][:, 1:].any()
    assert batch["is_first"][:, 0].any()  # windows that start an episode are allowed
    starts = set(batch["index"][:, 0] % 10)
    assert starts == set(range(7))  # every start that fits inside a 10-step episode
