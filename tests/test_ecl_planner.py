"""CEM planner, state abstraction, empowerment and curiosity on known cases."""

import math

import torch

from encoders.variables import Variable, Variables
from latent_ecl.ecl import distributions as D
from latent_ecl.ecl.abstraction import state_abstraction
from latent_ecl.ecl.curiosity import RunningScale, expected_curiosity, observed_curiosity
from latent_ecl.ecl.empowerment import causal_empowerment, empowerment_gap
from latent_ecl.ecl.factored_model import FactoredDynamics
from latent_ecl.policies.cem import CEM


def test_cem_finds_the_optimum_of_a_quadratic_batched_over_envs():
    torch.manual_seed(0)
    target = torch.tensor([[0.3, -0.5], [-0.7, 0.2], [0.0, 0.9]])  # one optimum per env, (E, A)
    cem = CEM(Variable("action", "continuous", dim=2), candidates=64, iterations=8, top=16, horizon=3)

    def score(actions):  # (E, N, H, A) -> (E, N)
        return -((actions - target[:, None, None]) ** 2).sum((-1, -2))

    best = cem.plan(score, envs=3, explore=False)
    assert best.shape == (3, 2)
    assert torch.allclose(best, target, atol=0.05), best


def test_cem_discrete_picks_the_best_first_action():
    torch.manual_seed(1)
    n, H = 7, 3
    values = torch.randn(2, H, n)  # per env, step and action
    cem = CEM(Variable("action", "categorical", classes=n), candidates=64, iterations=5, top=16, horizon=H)

    def score(actions):  # one-hot (E, N, H, n)
        return (actions * values[:, None]).sum((-1, -2))

    best = cem.plan(score, envs=2, explore=False)
    assert torch.equal(best, values[:, 0].argmax(-1))


def test_state_abstraction_keeps_controllable_variables_and_their_ancestors():
    # 0 -> 1 (action controls 1), 2 -> 0, 3 isolated, 4 <- 1
    m = torch.zeros(5, 6, dtype=torch.bool)
    m[1, 0] = m[0, 2] = m[4, 1] = True
    m[1, 5] = True
    keep = state_abstraction(m | torch.eye(5, 6, dtype=torch.bool))
    assert keep.tolist() == [True, True, True, False, True]


VARS = Variables([Variable("a", "categorical", classes=3), Variable("b", "continuous", dim=1)])
ACTION = Variable("action", "categorical", classes=4)


def test_empowerment_gap_and_curiosity_vanish_for_the_dense_mask():
    torch.manual_seed(2)
    model = FactoredDynamics(VARS, ACTION, feature_dims=(8,), head_dims=(8,))
    view = model.view()
    x = torch.zeros(5, 2, 3)
    x[:, 0, 1] = 1
    x[:, 1, 0] = torch.randn(5)
    a = torch.eye(4)[torch.randint(0, 4, (5,))]
    full = torch.ones(2, 3, dtype=torch.bool)
    assert torch.allclose(empowerment_gap(view, x, a, full), torch.zeros(5), atol=1e-6)
    assert torch.allclose(expected_curiosity(view, x, a, full), torch.zeros(5), atol=1e-6)
    sparse = torch.eye(2, 3, dtype=torch.bool)
    assert (empowerment_gap(view, x, a, sparse) > 0).all()
    x_next = D.sample(model.predict(x, a), model.layout)
    got = observed_curiosity(view, x, a, x_next, sparse)
    ref = (D.nll(model.predict(x, a, sparse), x_next, model.layout)
           - D.nll(model.predict(x, a), x_next, model.layout)).sum(-1)
    assert torch.allclose(got, ref, atol=1e-5)


def test_causal_empowerment_is_zero_without_action_edges_and_bounded_by_log_k():
    torch.manual_seed(3)
    model = FactoredDynamics(VARS, ACTION, feature_dims=(8,), head_dims=(8,))
    view = model.view()
    x = torch.zeros(6, 2, 3)
    x[:, 0, 0] = 1
    a = torch.eye(4)[torch.randint(0, 4, (6,))]
    samples = torch.eye(4)
    no_action = torch.tensor([[1, 1, 0], [1, 1, 0]], dtype=torch.bool)
    assert torch.allclose(causal_empowerment(view, x, a, no_action, samples), torch.zeros(6), atol=1e-5)
    with_action = torch.ones(2, 3, dtype=torch.bool)
    emp = causal_empowerment(view, x, a, with_action, samples)
    assert (emp <= math.log(4) + 1e-5).all()
    # with action edges, actions that lead to different next states carry information
    with torch.no_grad():
        model.act_table.mul_(20.0)  # strong action features: each action picks its own next state
    xs, acts = x.repeat(100, 1, 1), a.repeat(100, 1)  # a one-sample estimate per row: average many
    emp = causal_empowerment(model.view(), xs, acts, with_action, samples)
    assert emp.mean() > 0.1 and (emp <= math.log(4) + 1e-5).all()  # measured 0.19; a constant 0 fails


def test_running_scale_squashes_to_unit_range():
    s = RunningScale(tau=0.0)
    out = s(torch.tensor([1.0, -2.0, 4.0]))
    assert (out.abs() < 1).all() and s.scale == torch.tensor([1.0, 2.0, 4.0]).mean().item()


def test_causal_empowerment_equals_its_formula_with_the_same_samples():
    """Against a per-action loop on an (E, N) batch with K != N != d, so every reduction axis counts."""
    torch.manual_seed(4)
    model = FactoredDynamics(VARS, ACTION, feature_dims=(8,), head_dims=(8,))
    with torch.no_grad():
        model.act_table.mul_(5.0)
    view = model.view()
    E, N, K = 4, 3, 6
    x = torch.zeros(E, 1, 2, 3)
    x[:, 0, 0, 1] = 1
    x[:, 0, 1, 0] = torch.randn(E)
    a = torch.eye(4)[torch.randint(0, 4, (E, N))]  # (E, N, A)
    samples = torch.eye(4)[torch.tensor([0, 1, 2, 3, 1, 2])]  # (K, A)
    mask = torch.ones(2, 3, dtype=torch.bool)
    torch.manual_seed(5)
    got = causal_empowerment(view, x, a, mask, samples)
    torch.manual_seed(5)  # the same draw of s' ~ P_causal(. | s, a)
    with torch.no_grad():
        p = view.predict(x, a, mask)
        s_next = D.sample(p, view.layout, straight_through=False)  # (E, N, d, P)
        log_p = -D.nll(p, s_next, view.layout).sum(-1)  # (E, N)
        log_pk = torch.stack([-D.nll(view.predict(x, samples[k].expand(E, N, 4), mask), s_next,
                                     view.layout).sum(-1) for k in range(K)], -1)  # (E, N, K)
        ref = log_p - (torch.logsumexp(log_pk, -1) - math.log(K))
    assert got.shape == (E, N)
    assert torch.allclose(got, ref, atol=1e-5), (got, ref)
