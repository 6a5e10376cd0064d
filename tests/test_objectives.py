"""ECL objectives: what each one scores, its running scale, chunking, the registry and the action sampler."""

import pytest
import torch

from encoders.variables import Variable, Variables
from latent_ecl.ecl import distributions as D
from latent_ecl.ecl import objectives
from latent_ecl.ecl.config import DynamicsConfig, MaskConfig, RewardConfig
from latent_ecl.ecl.core import ECLCore, GoalSpec
from latent_ecl.ecl.curiosity import expected_curiosity
from latent_ecl.ecl.empowerment import empowerment_gap
from latent_ecl.ecl.factored_model import CausalView
from latent_ecl.ecl.objectives import OBJECTIVES, action_sampler, in_chunks, make_objective

D_VARS = 4


def small_core(kind="factored", goal=None):
    torch.manual_seed(0)
    variables = Variables([Variable(f"z{i}", "categorical", classes=3) for i in range(3)]
                          + [Variable("h", "continuous", dim=2)])
    core = ECLCore(variables, Variable("a", "continuous", dim=1),
                   DynamicsConfig(kind=kind, feature_dims=[8], head_dims=[8], mlp_dims=[8]),
                   MaskConfig(kind="con"), RewardConfig(hidden=[8]), goal=goal)
    if core.masks is not None:
        core.masks.cmi = torch.zeros(D_VARS, D_VARS + 1)
        core.masks.cmi[0, 1] = core.masks.cmi[1, 4] = core.masks.cmi[3, 2] = 1.0  # sparse: z0 <- z1, z1 <- a
    return core


def states(*batch, seed=1):
    g = torch.Generator().manual_seed(seed)
    x = torch.zeros(*batch, D_VARS, 3)
    x[..., :3, :] = torch.nn.functional.one_hot(torch.randint(0, 3, (*batch, 3), generator=g), 3).float()
    x[..., 3, :2] = torch.randn(*batch, 2, generator=g)
    return x, torch.rand(*batch, 1, generator=g) * 2 - 1


def test_the_registry_names_every_objective_and_refuses_unknown_ones():
    assert sorted(OBJECTIVES) == ["cau", "cur", "emp", "gap", "pred", "task"]
    core = small_core()
    assert all(make_objective(n, core).name == n for n in ("cau", "cur", "gap", "pred", "task"))
    with pytest.raises(ValueError, match="unknown objective 'curr'; valid: gap, emp, cur, cau, pred, task"):
        make_objective("curr", core)


def test_comparing_objectives_need_a_mask_but_the_task_reward_does_not():
    core = small_core("mlp")
    for name in ("gap", "cur", "cau", "pred"):
        with pytest.raises(ValueError, match=f"objective '{name}' .*no causal mode"):
            make_objective(name, core)
    x, a = states(5)
    task = make_objective("task", core)
    expected = core.reward_model(D.expected(core.model.predict(x, a), core.model.layout), a)
    assert torch.allclose(task.raw(x, a), expected) and task.raw(x, a).shape == (5,)


def test_gap_and_curiosity_are_the_two_kls_and_vanish_under_the_full_mask():
    core = small_core()
    x, a = states(6)
    view, mask = core.model.view(), core.mask()
    gap, cur = make_objective("gap", core).raw(x, a), make_objective("cur", core).raw(x, a)
    cau, pred = make_objective("cau", core).raw(x, a), make_objective("pred", core).raw(x, a)
    assert torch.allclose(gap, empowerment_gap(view, x, a, mask))
    assert torch.allclose(cur, expected_curiosity(view, x, a, mask, "cur")) and torch.equal(pred, cur)
    assert torch.allclose(cau, expected_curiosity(view, x, a, mask, "cau"))
    assert (gap > 0).all() and (cur > 0).all() and not torch.allclose(gap, cur)
    core.masks.cmi.fill_(1.0)  # every edge: the causal model is the dense one
    assert make_objective("gap", core).raw(x, a).abs().max() < 1e-5
    assert make_objective("cur", core).raw(x, a).abs().max() < 1e-5
    assert (make_objective("cau", core).raw(x, a) > 0.1).all()  # the dense model's own surprise remains


def test_targets_split_an_objective_into_parts_and_inputs_hide_the_other_variables():
    core = small_core()
    x, a = states(6)
    for name in ("gap", "cur", "cau"):
        whole = make_objective(name, core).raw(x, a)
        parts = [make_objective(name, core, targets=torch.tensor(t)).raw(x, a) for t in ([0, 1], [2, 3])]
        assert torch.allclose(parts[0] + parts[1], whole, atol=1e-5), name
    kept = torch.tensor([0, 1, 3])  # without z2, as the actor-critic imagines some blocks only
    hidden = make_objective("cur", core, targets=kept, inputs=torch.cat([kept, kept.new_tensor([D_VARS])]))
    x2 = x.clone()
    x2[..., 2, :] = x[..., 2, :].roll(1, -1)  # every z2 to another class
    assert torch.allclose(hidden.raw(x, a), hidden.raw(x2, a), atol=1e-6)
    seen = make_objective("cur", core, targets=kept)
    assert not torch.allclose(seen.raw(x, a), seen.raw(x2, a))


def test_score_squashes_by_a_running_scale_that_saves_and_loads():
    core = small_core()
    x, a = states(6)
    cur = make_objective("cur", core)
    raw = cur.raw(x, a).detach()
    score = cur.score(x, a)  # the first call sets the scale to mean |raw|
    assert torch.allclose(score, torch.tanh(raw / raw.abs().mean()), atol=1e-5)
    saved = cur.state_dict()
    assert saved["scale"] == pytest.approx(float(raw.abs().mean()))
    cur.score(x * 0.5, a, update_scale=False)
    assert cur.state_dict() == saved
    cur.score(*states(6, seed=2))
    assert cur.state_dict() != saved
    other = make_objective("cur", core)
    other.load_state_dict(saved)
    assert torch.allclose(other.score(x, a, update_scale=False), score)
    fresh = make_objective("cur", core)
    assert torch.allclose(fresh.normalise(raw), score, atol=1e-5) and fresh.state_dict() == saved
    task = make_objective("task", core)
    assert task.state_dict() == {} and torch.equal(task.score(x, a), task.raw(x, a))
    task.load_state_dict({})


def test_task_reward_scores_the_causal_mean_next_state_with_each_envs_goal():
    core = small_core(goal=GoalSpec("vector", 2))
    x, a = states(2, 3)  # (E, N, d, P) candidates of 2 envs
    goal = torch.tensor([[1.0, -1.0], [0.0, 3.0]])
    task = make_objective("task", core, goal=goal)
    got = task.raw(x, a)
    assert got.shape == (2, 3)
    for e in range(2):
        alone = make_objective("task", core, goal=goal[e:e + 1]).raw(x[e:e + 1], a[e:e + 1])
        assert torch.allclose(got[e], alone[0], atol=1e-6)
    core.reward_model.set_abstraction(core.abstraction())
    mean = CausalView(core.model, core.mask()).predict_mean(x, a)
    assert torch.allclose(got, core.reward_model(mean, a, goal[:, None]), atol=1e-6)


def test_task_reward_aligns_a_per_variable_goal_with_broadcast_candidates():
    core = small_core(goal=GoalSpec("aligned", 3))
    x, a = states(2, 1)
    a = torch.linspace(-1, 1, 6).view(2, 3, 1)  # x (E, 1, d, P) against a (E, N, A)
    goal = core.encode_goal(torch.tensor([[0.0, 1.0, 2.0], [2.0, 2.0, 0.0]]))  # (E, d, P)
    got = make_objective("task", core, goal=goal).raw(x, a)
    assert got.shape == (2, 3)
    alone = make_objective("task", core, goal=goal[1:]).raw(x[1:], a[1:])
    assert torch.allclose(got[1], alone[0], atol=1e-6)


def test_causal_empowerment_marginalises_over_the_sampled_actions():
    core = small_core()
    x, a = states(6)
    calls = []

    def sampler(K):
        calls.append(K)
        return torch.linspace(-1, 1, K)[:, None]
    emp = make_objective("emp", core, action_sampler=sampler, samples=5)
    torch.manual_seed(0)
    value = emp.raw(x, a)
    assert calls == [5] and value.shape == (6,) and torch.isfinite(value).all()
    assert make_objective("emp", core, action_sampler=sampler).samples == 16
    kept = torch.tensor([0, 1, 3])  # without z2
    core.masks.cmi[1, 2] = 1.0  # z1 <- z2: the action's child also depends on the hidden z2
    part = make_objective("emp", core, action_sampler=sampler, samples=5, targets=kept,
                          inputs=torch.cat([kept, kept.new_tensor([D_VARS])]))
    x2 = x.clone()
    x2[..., 2, :] = x[..., 2, :].roll(1, -1)
    values = []
    for xs in (x, x2):
        torch.manual_seed(0)
        values.append(part.raw(xs, a))
    assert torch.isfinite(values[0]).all() and torch.allclose(values[0], values[1], atol=1e-5)
    core.masks.cmi[1, 4] = 0.0  # no variable depends on the action: nothing to be gained
    torch.manual_seed(0)
    assert make_objective("emp", core, action_sampler=sampler, samples=5).raw(x, a).abs().max() < 1e-5


def test_in_chunks_cuts_only_a_shared_batch_and_keeps_its_shape():
    sizes = []

    def fn(x, a):
        sizes.append(len(x))
        return x.sum((-1, -2)) * a[..., 0]
    x, a = states(2, 5)
    whole = fn(x, a)
    sizes.clear()
    got = in_chunks(fn, x, a, 3)
    assert sizes == [3, 3, 3, 1] and got.shape == (2, 5) and torch.allclose(got, whole)
    sizes.clear()
    assert torch.allclose(in_chunks(fn, x, a, 10), whole) and sizes == [2]  # fits in one chunk
    x1, a1 = x.flatten(0, 1), a.flatten(0, 1)  # a batch of one dimension
    sizes.clear()
    assert torch.allclose(in_chunks(fn, x1, a1, 4), whole.flatten()) and sizes == [4, 4, 2]
    xb = x[:, :1]  # (2, 1, d, P) against a (2, 5, A): one call on the broadcast batch
    expected = fn(xb, a)
    sizes.clear()
    got = in_chunks(fn, xb, a, 1)
    assert sizes == [2] and got.shape == (2, 5) and torch.allclose(got, expected)


def test_states_per_chunk_counts_the_restricted_features_and_is_at_least_one(monkeypatch):
    core = small_core()
    width = core.model.feature_width
    monkeypatch.setattr(objectives, "CHUNK_BYTES", 4 * 2 * 3 * width * 5 * 7)
    part = make_objective("cur", core, targets=torch.tensor([0, 3]), inputs=torch.tensor([0, 1, 4]))
    assert part.states_per_chunk(5) == 7 and part.states_per_chunk() == 35
    assert make_objective("cur", core).states_per_chunk(5) == 7 * 6 // 20
    monkeypatch.setattr(objectives, "CHUNK_BYTES", 1)
    cur = make_objective("cur", core)
    assert cur.states_per_chunk() == 1
    x, a = states(3, 2)
    monkeypatch.setattr(objectives, "CHUNK_BYTES", 10 ** 12)
    whole = cur.raw(x, a)
    monkeypatch.setattr(objectives, "CHUNK_BYTES", 1)
    assert torch.allclose(cur.raw(x, a), whole, atol=1e-6)


def test_discrete_action_samples_are_distinct_one_hots_until_they_must_repeat():
    action = Variable("a", "categorical", classes=4)
    sample = action_sampler(action, generator=torch.Generator().manual_seed(0))
    three = sample(3)
    assert three.shape == (3, 4) and torch.equal(three.sum(-1), torch.ones(3))
    assert len(set(three.argmax(-1).tolist())) == 3
    assert sorted(sample(4).argmax(-1).tolist()) == [0, 1, 2, 3]
    assert all(sample(1).shape == (1, 4) for _ in range(8))
    many = sample(50)
    assert many.shape == (50, 4) and torch.equal(many.sum(-1), torch.ones(50))
    assert set(many.argmax(-1).tolist()) == {0, 1, 2, 3}


def test_continuous_action_samples_are_uniform_in_their_bounds():
    action = Variable("a", "continuous", dim=2)
    sample = action_sampler(action, low=[-2.0, 0.0], high=[2.0, 0.5],
                            generator=torch.Generator().manual_seed(0))
    u = sample(4000)
    assert u.shape == (4000, 2) and u.dtype == torch.float32
    assert (u[:, 0] >= -2).all() and (u[:, 0] <= 2).all() and (u[:, 1] >= 0).all() and (u[:, 1] <= 0.5).all()
    assert u[:, 0].mean().abs() < 0.1 and abs(float(u[:, 1].mean()) - 0.25) < 0.02
    assert u[:, 0].min() < -1.9 and u[:, 1].max() > 0.48
    default = action_sampler(action)(2000)
    assert default.min() >= -1 and default.max() <= 1 and default.min() < -0.95 and default.max() > 0.95


def test_action_samples_follow_their_generator_not_the_global_seed():
    for action in (Variable("a", "categorical", classes=5), Variable("a", "continuous", dim=2)):
        draws = []
        for global_seed in (0, 1):
            torch.manual_seed(global_seed)
            sample = action_sampler(action, generator=torch.Generator().manual_seed(7))
            draws.append((sample(3), sample(9)))
        assert all(torch.equal(p, q) for p, q in zip(*draws)), action.kind


def test_action_samples_are_made_on_the_samplers_device():
    for action in (Variable("a", "categorical", classes=4), Variable("a", "continuous", dim=2)):
        sample = action_sampler(action, low=[-1.0, 0.0], high=[1.0, 2.0], device="meta")
        for K in (3, 9):  # categorical: distinct classes, then repeats
            assert sample(K).device.type == "meta" and sample(K).shape == (K, action.width)
