"""The relational dynamics model (`dynamics.kind=relational`): the mask's meaning per variable, the CMI
estimates on it, its refusal of variables it does not apply to, and what it learns of Physical's pushes."""

import numpy as np
import pytest
import torch

from encoders.identity import IdentityEncoder
from encoders.variables import Variable, Variables
from envs import registry
from envs.physical import PUSH
from latent_ecl.agents.state import EnvInfo
from latent_ecl.ecl import distributions as D
from latent_ecl.ecl.config import DynamicsConfig, MaskConfig, RewardConfig
from latent_ecl.ecl.core import ECLCore
from latent_ecl.ecl.factored_model import FactoredDynamics, _masked_max, group_mask, random_drop_mask
from latent_ecl.ecl.masks.con import conditional_mutual_information, permuted_information
from latent_ecl.ecl.relational_model import RelationalDynamics
from latent_ecl.errors import ConfigError


def _env_batch(env_id: str, n: int, seed: int = 0):
    """n random transitions of a state env, encoded: (info, encoder, x, a, x_next, states, actions)."""
    env = registry.make(env_id, seed=seed)
    info = EnvInfo.from_env(env)
    enc = IdentityEncoder(info.variables, info.action)
    rng = np.random.default_rng(seed)
    states, actions, nexts = [], [], []
    obs, _ = env.reset(seed=seed)
    for _ in range(n):
        a = int(rng.integers(env.action_space.n))
        nxt, *_ = env.step(a)
        states.append(obs)
        actions.append(a)
        nexts.append(nxt)
        obs = nxt
    env.close()
    x, x_next = enc.encode(torch.as_tensor(np.stack(states))), enc.encode(torch.as_tensor(np.stack(nexts)))
    return info, enc, x, enc.encode_action(torch.as_tensor(actions)), x_next


@pytest.mark.parametrize("env_id", ["physical", "chemical-full"])
def test_a_masked_out_input_is_unseen_by_its_target(env_id):
    torch.manual_seed(0)
    info, _, x, a, _ = _env_batch(env_id, 64)
    model = RelationalDynamics(info.variables, info.action, dim=16)
    d = model.d
    mask = torch.rand(d, d + 1) < 0.5
    mask[torch.arange(d), torch.arange(d)] = True
    other = x[torch.randperm(len(x))]  # every input replaced by another sample's
    other_a = a[torch.randperm(len(a))]
    base = model.predict(x, a, mask)
    for j in range(d + 1):
        x2, a2 = x.clone(), a.clone()
        if j < d:
            x2[:, j] = other[:, j]
        else:
            a2 = other_a
        changed = (model.predict(x2, a2, mask) - base).abs().amax((0, 2))  # (d,) per target
        unseen = ~mask[:, j]
        assert torch.all(changed[unseen] == 0), (j, changed[unseen])
        assert torch.all(changed[mask[:, j]] > 0), (j, changed)  # a seen input moves its targets
    # per-sample masks (the masked mode of training) and a compact causal view keep it too
    drop = random_drop_mask(len(x), d, "cpu", include_action=True)
    x2 = x.clone()
    x2[:, 3] = other[:, 3]
    changed = (model.predict(x2, a, drop) - model.predict(x, a, drop)).abs().amax(-1)  # (B, d)
    assert torch.all(changed[~drop[:, :, 3]] == 0)


def test_the_aggregate_is_the_max_over_the_inputs_a_target_sees():
    """The features are each input's encoding in its own slot, so the factored model's -inf-masked
    max over them is what the relational view aggregates, for shared and per-sample masks."""
    torch.manual_seed(1)
    info, _, x, a, _ = _env_batch("chemical-full", 32)
    model = RelationalDynamics(info.variables, info.action, dim=16)
    view, d = model.view(), model.d
    groups = view.groups(x, a)
    for mask in (None, torch.rand(d, d + 1) < 0.5, random_drop_mask(len(x), d, "cpu")):
        reference = None
        for cols, feats in groups:
            g = _masked_max(feats, group_mask(mask, view.targets, cols))
            reference = g if reference is None else torch.maximum(reference, g)
        assert torch.equal(view.aggregate(groups, mask), reference.clamp_min(0))


@pytest.mark.parametrize("env_id", ["physical", "chemical-full"])
def test_the_cmi_estimates_measure_each_coordinate_edge(env_id):
    """`drop` equals the NLL gained when the input is masked out for that target; `permute` equals it
    when the input is shuffled; both per variable -> variable edge."""
    torch.manual_seed(2)
    info, _, x, a, x_next = _env_batch(env_id, 128)
    model = RelationalDynamics(info.variables, info.action, dim=16)
    d = model.d
    view = model.view()
    drop = conditional_mutual_information(view, x, a, x_next)
    base = D.nll(model.predict(x, a), x_next, model.layout).mean(0)  # (d,)
    for j in (1, 4, d):  # a state input, another, the action
        mask = torch.ones(d, d + 1, dtype=torch.bool)
        mask[:, j] = False
        if j < d:
            mask[j, j] = True
        explicit = D.nll(model.predict(x, a, mask), x_next, model.layout).mean(0) - base
        rows = torch.arange(d) != j
        assert torch.allclose(drop[rows, j], explicit[rows], atol=1e-5), (j, drop[:, j], explicit)
    torch.manual_seed(3)
    permuted = permuted_information(view, x, a, x_next)
    torch.manual_seed(3)
    perm = torch.randperm(len(x))
    for j in (1, d):
        x2, a2 = x.clone(), a.clone()
        if j < d:
            x2[:, j] = x[perm, j]
        else:
            a2 = a[perm]
        explicit = D.nll(model.predict(x2, a2), x_next, model.layout).mean(0) - base
        rows = torch.arange(d) != j
        assert torch.allclose(permuted[rows, j], explicit[rows], atol=1e-5), (j, permuted[:, j], explicit)
    off = ~torch.eye(d, d + 1, dtype=torch.bool)
    assert torch.isnan(drop.diagonal()).all() and torch.isfinite(drop[off]).all()


def test_the_compact_causal_view_is_the_masked_prediction():
    torch.manual_seed(4)
    info, _, x, a, _ = _env_batch("physical", 16)
    model = RelationalDynamics(info.variables, info.action, dim=16)
    d = model.d
    mask = torch.zeros(d, d + 1, dtype=torch.bool)
    mask[:, d] = True
    mask[torch.arange(d), torch.arange(d)] = True
    mask[0, 1] = mask[1, 0] = True  # targets {0, 1, 2} closed under their parents
    targets = torch.tensor([0, 1, 2])
    view = model.causal_view(mask, targets, compact=True)
    expected = D.expected(model.predict(x, a, mask), model.layout)[:, targets]
    got = view.predict_mean(x[:, targets][:, None], a[None].expand(2, -1, -1).transpose(0, 1))
    assert got.shape == (16, 2, 3, x.shape[-1])
    assert torch.allclose(got[:, 0], expected, atol=1e-6) and torch.allclose(got[:, 1], expected, atol=1e-6)
    with pytest.raises(ValueError, match="contain all their parents"):
        model.causal_view(mask, torch.tensor([0, 2]), compact=True)


def test_variables_whose_groups_differ_in_layout_are_refused():
    variables = Variables([Variable("a.z0", "categorical", classes=4, group="a"),
                           Variable("a.h", "continuous", dim=3, group="a"),
                           Variable("b.z0", "categorical", classes=4, group="b")])
    action = Variable("action", "continuous", dim=2)
    with pytest.raises(ConfigError, match=r"dynamics.kind=relational needs objects of one layout.*'b'"):
        ECLCore(variables, action, DynamicsConfig(kind="relational"), MaskConfig(), RewardConfig())
    core = ECLCore(Variables(variables.items[:2]), action,  # one group: one object
                   DynamicsConfig(kind="relational", relational_dim=8), MaskConfig(), RewardConfig())
    assert isinstance(core.model, RelationalDynamics) and core.mask().shape == (2, 3)


def _physical_contacts(n_push: int, n_other: int, seed: int):
    """Transitions of Physical from uniformly random placements: n_push pushes and n_other moves of any
    other outcome, as (x, a, x_next) encodings and the outcome codes."""
    env = registry.make("physical", seed=seed)
    u = env.unwrapped
    enc = IdentityEncoder(EnvInfo.from_env(env).variables, EnvInfo.from_env(env).action)
    rng = np.random.default_rng(seed)
    pos = np.stack([np.array(u._random_positions(rng)) for _ in range(40 * (n_push + n_other))])
    actions = rng.integers(0, u.action_space.n, len(pos))
    nxt, outcome = u._step_batch(pos, actions)
    pushes, others = np.flatnonzero(outcome == PUSH), np.flatnonzero(outcome != PUSH)
    keep = np.concatenate([pushes[:n_push], others[:n_other]])
    env.close()
    s = torch.as_tensor(pos[keep].reshape(len(keep), -1), dtype=torch.float32)
    s_next = torch.as_tensor(nxt[keep].reshape(len(keep), -1), dtype=torch.float32)
    return enc.encode(s), enc.encode_action(torch.as_tensor(actions[keep])), enc.encode(s_next), outcome[keep]


def _train(model, x, a, x_next, updates: int, lr: float = 3e-3) -> None:
    torch.manual_seed(0)
    opt = torch.optim.Adam(model.parameters(), lr)
    d = model.d
    full = torch.ones(d, d + 1, dtype=torch.bool)
    for _ in range(updates):
        idx = torch.randint(0, len(x), (128,))
        loss, _ = model.loss(torch.stack([x[idx], x_next[idx]], 1), a[idx, None], full)
        opt.zero_grad()
        loss.backward()
        opt.step()


@pytest.mark.learning
def test_pushes_are_learned_from_a_few_hundred_where_the_factored_model_does_not():
    """400 pushes among 1600 transitions, 2500 updates of the full, masked and causal loss: the
    relational model predicts most fresh pushes exactly; the factored model, on the same data and
    budget, does not."""
    x, a, x_next, outcome = _physical_contacts(400, 1200, seed=0)
    tx, ta, tx_next, t_outcome = _physical_contacts(300, 300, seed=1)
    variables = EnvInfo.from_env(registry.make("physical")).variables
    action = Variable("action", "categorical", classes=25)
    right = {}
    for name, model in (("relational", RelationalDynamics(variables, action, dim=64)),
                        ("factored", FactoredDynamics(variables, action, (32, 64), (64,)))):
        torch.manual_seed(0)
        _train(model, x, a, x_next, 2500)
        with torch.no_grad():
            pred = D.mode(model.predict(tx, ta), model.layout).argmax(-1)
        hit = (pred == tx_next.argmax(-1)).all(-1).numpy()
        right[name] = (hit[t_outcome == PUSH].mean(), hit[t_outcome != PUSH].mean())
    # measured: relational 0.90 of the pushes and 0.88 of the other moves, factored 0.09 and 0.74
    assert right["relational"][0] >= 0.8 and right["relational"][1] >= 0.8, right
    assert right["factored"][0] < 0.3, right
