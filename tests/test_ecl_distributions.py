"""ECL's per-variable distributions (`latent_ecl.ecl.distributions`) on hand-made parameters."""

import math

import torch
import torch.nn.functional as F

from encoders.variables import Variable, Variables
from latent_ecl.ecl import distributions as D

# c3: classes 3, x1: 1 value, c4: classes 4, v2: 2 values -> d = 4, P = 4
VARS = Variables([Variable("c3", "categorical", classes=3), Variable("x1", "continuous", dim=1),
                  Variable("c4", "categorical", classes=4), Variable("v2", "continuous", dim=2)])
CAT_VALID = [[1, 1, 1, 0], [0, 0, 0, 0], [1, 1, 1, 1], [0, 0, 0, 0]]
CONT_VALID = [[0, 0, 0, 0], [1, 0, 0, 0], [0, 0, 0, 0], [1, 1, 0, 0]]


def _params():
    """Hand-made params (2, d, 2P): row 0 favours c3 = 1 and c4 = 2, row 1 c3 = 0 and c4 = 0; no
    argmax of any variable falls on the last slot."""
    p = torch.zeros(2, 4, 8)
    p[0, 0, :4] = torch.tensor([0.0, 2.0, 1.0, D.NEG])
    p[1, 0, :4] = torch.tensor([3.0, -1.0, 0.5, D.NEG])
    p[0, 2, :4] = torch.tensor([0.5, -0.5, 1.5, -2.0])
    p[1, 2, :4] = torch.tensor([2.5, 0.0, -1.0, 1.0])
    p[:, 1, 0], p[:, 1, 4] = torch.tensor([0.7, -1.2]), torch.tensor([-0.3, 0.4])
    p[:, 3, :2] = torch.tensor([[1.5, -0.5], [0.25, 2.0]])
    p[:, 3, 4:6] = torch.tensor([[0.1, -0.6], [0.0, 0.3]])
    return p


def test_layout_masks_widths_and_defaults():
    layout = D.VariableLayout(VARS)
    assert layout.variables is VARS and (layout.d, layout.P, layout.param_width) == (4, 4, 8)
    assert layout.is_cat.tolist() == [True, False, True, False]
    assert layout.cat_valid.int().tolist() == CAT_VALID and layout.cont_valid.int().tolist() == CONT_VALID
    assert (layout.logstd_min, layout.logstd_max) == (-10.0, 2.0)
    assert layout.device == torch.device("cpu")


def test_layout_moves_every_mask_to_its_device_and_select_keeps_it():
    layout = D.VariableLayout(VARS).to("meta")  # a device other than the default one, without a GPU
    assert layout.device == torch.device("meta")
    assert all(t.device.type == "meta" for t in (layout.is_cat, layout.cat_valid, layout.cont_valid))
    sub = layout.select([3, 0])
    assert sub.device == torch.device("meta") and sub.cat_valid.device.type == "meta"


def test_select_takes_the_rows_of_the_chosen_variables():
    layout = D.VariableLayout(VARS, logstd_min=-3, logstd_max=1)
    sub = layout.select(torch.tensor([3, 0]))
    assert (sub.d, sub.P, sub.param_width, sub.logstd_min, sub.logstd_max) == (2, 4, 8, -3.0, 1.0)
    assert sub.is_cat.tolist() == [False, True]
    assert sub.cat_valid.int().tolist() == [CAT_VALID[3], CAT_VALID[0]]
    assert sub.cont_valid.int().tolist() == [CONT_VALID[3], CONT_VALID[0]]


def test_make_params_masks_logits_adds_the_residual_and_clamps_log_std():
    layout = D.VariableLayout(VARS)
    raw = torch.arange(32, dtype=torch.float32).view(1, 4, 8) - 16  # (1, d, 2P): -16 .. 15
    raw[0, 3, 4:6] = torch.tensor([-0.5, 7.0])
    prev = torch.full((1, 4, 4), 0.5)
    params = layout.make_params(raw, prev)
    ref = torch.zeros(1, 4, 8)
    ref[0, 0, :4] = torch.tensor([-16.0, -15.0, -14.0, D.NEG])  # logits: no residual
    ref[0, 1, :4] = raw[0, 1, :4] + 0.5  # mean + prev in every slot (slots >= dim are unused)
    ref[0, 1, 4] = -4.0  # log std inside the default range [-10, 2]
    ref[0, 2, :4] = raw[0, 2, :4]
    ref[0, 3, :4] = raw[0, 3, :4] + 0.5
    ref[0, 3, 4:6] = torch.tensor([-0.5, 2.0])  # 7 -> 2
    assert torch.equal(params, ref)
    no_prev = layout.make_params(raw, None)
    assert torch.equal(no_prev[0, 3, :4], raw[0, 3, :4]) and torch.equal(no_prev[..., 4:], params[..., 4:])


def test_make_params_clamps_log_std_to_the_layouts_bounds():
    raw = torch.zeros(3, 4, 8)
    raw[:, 1, 4] = torch.tensor([-30.0, 0.5, 30.0])
    assert D.VariableLayout(VARS).make_params(raw, None)[:, 1, 4].tolist() == [-10.0, 0.5, 2.0]
    narrow = D.VariableLayout(VARS, logstd_min=-1.0, logstd_max=0.25)
    assert narrow.make_params(raw, None)[:, 1, 4].tolist() == [-1.0, 0.25, 0.25]


def test_mean_from_raw_equals_probabilities_and_residual_means():
    layout = D.VariableLayout(VARS)
    g = torch.Generator().manual_seed(0)
    raw, prev = torch.randn(5, 4, 8, generator=g), torch.randn(5, 4, 4, generator=g)
    got = layout.mean_from_raw(raw, prev)
    ref = torch.zeros(5, 4, 4)
    ref[:, 0, :3] = torch.softmax(raw[:, 0, :3], -1)
    ref[:, 2] = torch.softmax(raw[:, 2, :4], -1)
    ref[:, 1, 0] = raw[:, 1, 0] + prev[:, 1, 0]
    ref[:, 3, :2] = raw[:, 3, :2] + prev[:, 3, :2]
    assert torch.allclose(got, ref, atol=1e-6)
    assert torch.allclose(got, D.expected(layout.make_params(raw, prev), layout), atol=1e-6)


def test_nll_of_a_hand_computed_example():
    layout = D.VariableLayout(VARS)
    p = _params()
    target = torch.zeros(2, 4, 4)
    target[0, 0, 1] = target[1, 0, 2] = target[0, 2, 3] = target[1, 2, 0] = 1
    target[:, 1, 0] = torch.tensor([0.2, -1.0])
    target[:, 3, :2] = torch.tensor([[1.0, 0.0], [0.5, 1.0]])
    got = D.nll(p, target, layout)
    for b in range(2):
        for i, n in ((0, 3), (2, 4)):  # -log softmax of the target class among the valid ones
            logits = p[b, i, :n]
            ref = torch.logsumexp(logits, 0) - logits[target[b, i].argmax()]
            assert math.isclose(got[b, i], float(ref), rel_tol=1e-5)
        for i, n in ((1, 1), (3, 2)):  # Normal log densities of the valid values
            ref = sum(0.5 * ((target[b, i, k] - p[b, i, k]) / p[b, i, 4 + k].exp()) ** 2 + p[b, i, 4 + k]
                      + 0.5 * math.log(2 * math.pi) for k in range(n))
            assert math.isclose(got[b, i], float(ref), rel_tol=1e-5)


def test_expected_and_mode_of_a_hand_computed_example():
    layout = D.VariableLayout(VARS)
    p = _params()
    means = torch.zeros(2, 4, 4)
    means[:, 1, 0] = torch.tensor([0.7, -1.2])
    means[:, 3, :2] = torch.tensor([[1.5, -0.5], [0.25, 2.0]])
    e = D.expected(p, layout)
    assert torch.allclose(e[:, 0, :3], F.softmax(p[:, 0, :3], -1)) and (e[:, 0, 3] == 0).all()
    assert torch.allclose(e[:, 2], F.softmax(p[:, 2, :4], -1))
    assert torch.equal(e[:, [1, 3]], means[:, [1, 3]])
    m = D.mode(p, layout)
    onehots = torch.zeros(2, 4, 4)
    onehots[0, 0, 1] = onehots[1, 0, 0] = onehots[0, 2, 2] = onehots[1, 2, 0] = 1
    assert m.dtype == p.dtype and torch.equal(m, onehots + means)


def test_straight_through_sample_is_one_hot_with_the_gumbel_softmax_gradient_at_unit_temperature():
    layout = D.VariableLayout(VARS)
    p = _params().requires_grad_(True)
    torch.manual_seed(0)
    s = D.sample(p, layout)  # the default draw is the straight-through one
    w = torch.randn(2, 4, 4)  # weights of a linear loss sum(w * s)
    (s * w).sum().backward()
    # the same noise, drawn in the order gumbel_softmax then randn_like draw it
    torch.manual_seed(0)
    first, logstd = p.detach()[..., :4], p.detach()[..., 4:]
    gumbel = -torch.empty_like(first).exponential_().log()
    eps = torch.randn_like(first)
    soft = F.softmax(first + gumbel, -1)  # (2, d, P), tau = 1
    hard = F.one_hot(soft.argmax(-1), 4).float()
    cat = torch.tensor([True, False, True, False])
    assert torch.allclose(s[:, cat], hard[:, cat], atol=1e-6)
    assert ((s[:, cat] - s[:, cat].round()).abs() < 1e-6).all()  # exactly one-hot, not soft
    cont = first + logstd.exp() * eps
    assert torch.allclose(s[:, 1, 0], cont[:, 1, 0]) and torch.allclose(s[:, 3, :2], cont[:, 3, :2])
    assert (s[:, 1, 1:] == 0).all() and (s[:, 3, 2:] == 0).all() and (s[:, 0, 3] == 0).all()
    # d sum(w * softmax(l)) / dl = soft * (w - sum(soft * w))
    ref = soft * (w - (soft * w).sum(-1, keepdim=True))
    assert torch.allclose(p.grad[:, cat, :4], ref[:, cat], atol=1e-5)


def test_plain_sample_draws_one_hots_at_the_categorical_probabilities():
    layout = D.VariableLayout(VARS).select([0, 2])  # c3 and c4 only
    p = _params()[:, [0, 2]]
    p[:, 1, 0] = 30.0  # c4 is almost surely 0: no draw uses the last slot
    torch.manual_seed(1)
    s = D.sample(p.repeat(1500, 1, 1), layout, straight_through=False)  # (N, 2, P)
    assert s.shape == (3000, 2, 4) and s.dtype == p.dtype
    assert (s[:, 1, 0] == 1).all() and (s[:, 0, 3] == 0).all()
    assert torch.equal(s[:, 0].sum(-1), torch.ones(3000))
    freq = s[:, 0, :3].view(1500, 2, 3).mean(0)  # rows alternate between the two params
    assert torch.allclose(freq, F.softmax(p[:, 0, :3], -1), atol=0.04)
