"""Curiosity bonuses against closed forms of torch.distributions, and the running-scale squash."""

import math

import pytest
import torch

from encoders.variables import Variable, Variables
from latent_ecl.ecl import distributions as D
from latent_ecl.ecl.curiosity import RunningScale, expected_curiosity, observed_curiosity
from latent_ecl.ecl.factored_model import FactoredDynamics

td = torch.distributions
# c3: classes 3, v2: 2 values -> d = 2, P = 3
VARS = Variables([Variable("c3", "categorical", classes=3), Variable("v2", "continuous", dim=2)])
ACTION = Variable("action", "categorical", classes=2)


class _FixedView:
    """A view that predicts given causal and dense params and records the masks it was asked for."""

    def __init__(self, causal, dense):
        self.layout = D.VariableLayout(VARS)
        self.targets = torch.arange(2)
        self.causal, self.dense, self.masks = causal, dense, None

    def predict_many(self, x, a, masks):
        self.masks = masks
        return [self.causal if m is not None else self.dense for m in masks]


def _params(seed):
    g = torch.Generator().manual_seed(seed)
    layout = D.VariableLayout(VARS)
    return layout.make_params(torch.randn(4, 2, 6, generator=g), torch.randn(4, 2, 3, generator=g))


def _dists(params):
    """params (B, d, 2P) -> (Categorical of c3, Independent Normal of v2)."""
    return (td.Categorical(logits=params[:, 0, :3]),
            td.Independent(td.Normal(params[:, 1, :2], params[:, 1, 3:5].exp()), 1))


def test_expected_curiosity_is_kl_of_dense_from_causal_and_cau_is_the_cross_entropy():
    causal, dense = _params(0), _params(1)
    view = _FixedView(causal, dense)
    mask = torch.eye(2, 3, dtype=torch.bool)
    x, a = torch.zeros(4, 2, 3), torch.zeros(4, 2)
    cur = expected_curiosity(view, x, a, mask)
    assert view.masks[0] is mask and view.masks[1] is None
    kl = sum(td.kl_divergence(p, q) for p, q in zip(_dists(dense), _dists(causal)))  # KL(dense || causal)
    assert cur.shape == (4,) and torch.allclose(cur, kl, atol=1e-5)
    cau = expected_curiosity(view, x, a, mask, kind="cau")
    entropy = sum(p.entropy() for p in _dists(dense))
    assert torch.allclose(cau, kl + entropy, atol=1e-5)


def test_expected_curiosity_refuses_an_unknown_kind_by_name():
    view = _FixedView(_params(0), _params(1))
    with pytest.raises(ValueError, match=r"^curiosity kind 'gap' is not one of cur, cau$"):
        expected_curiosity(view, torch.zeros(4, 2, 3), torch.zeros(4, 2), torch.ones(2, 3, dtype=torch.bool),
                           kind="gap")


def test_observed_curiosity_is_the_nll_gap_of_the_views_targets_and_carries_no_gradient():
    torch.manual_seed(0)
    model = FactoredDynamics(VARS, ACTION, feature_dims=(8,), head_dims=(8,))
    view = model.view(targets=torch.tensor([1]))  # v2 only
    x = torch.zeros(5, 2, 3)
    x[:, 0, 2] = 1
    x[:, 1, :2] = torch.randn(5, 2)
    a = torch.eye(2)[torch.tensor([0, 1, 1, 0, 1])]
    x_next = torch.randn(5, 2, 3)
    mask = torch.eye(2, 3, dtype=torch.bool)
    got = observed_curiosity(view, x, a, x_next, mask)
    assert got.shape == (5,) and not got.requires_grad
    with torch.no_grad():
        causal, dense = model.predict(x, a, mask)[:, 1], model.predict(x, a)[:, 1]  # (B, 2P)
    normal = [td.Independent(td.Normal(p[:, :2], p[:, 3:5].exp()), 1) for p in (causal, dense)]
    ref = -normal[0].log_prob(x_next[:, 1, :2]) + normal[1].log_prob(x_next[:, 1, :2])
    assert torch.allclose(got, ref, atol=1e-5)


def test_running_scale_starts_at_the_first_mean_and_then_follows_an_ema():
    s = RunningScale()  # tau 0.99
    out = s(torch.tensor([1.0, -3.0]))  # mean |x| = 2
    assert s.scale == 2.0 and torch.allclose(out, torch.tanh(torch.tensor([1.0, -3.0]) / 2.0))
    s.update(torch.tensor([-6.0, 6.0]))
    assert math.isclose(s.scale, 0.99 * 2.0 + 0.01 * 6.0)
    fast = RunningScale(tau=0.5)
    fast.update(torch.tensor([4.0]))
    fast.update(torch.tensor([-1.0]))
    fast(torch.tensor([3.0]))
    assert math.isclose(fast.scale, 0.5 * (0.5 * 4.0 + 0.5 * 1.0) + 0.5 * 3.0)


def test_running_scale_without_update_keeps_its_scale_and_eps_guards_a_zero_scale():
    s = RunningScale()
    s.load_state_dict({"scale": 0.0})
    out = s(torch.tensor([1e-6, -2e-6]), update=False)
    assert s.state_dict() == {"scale": 0.0}
    assert torch.allclose(out, torch.tanh(torch.tensor([1.0, -2.0])), atol=1e-4)
