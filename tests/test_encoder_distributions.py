"""Distributions of the world model and the actor-critic against torch.distributions and their definitions."""

import math

import pytest
import torch
import torch.nn.functional as F

from encoders.distributions import (
    Bernoulli,
    BoundedNormal,
    Gaussian,
    OneHotST,
    TwoHot,
    categorical_kl,
    twohot_bins,
    twohot_encode,
    unimix_logits,
)

td = torch.distributions


def test_default_twohot_bins_are_dreamers_255_from_minus_20_to_20():
    bins = twohot_bins()
    assert bins.shape == (255,) and bins[0] == -20.0 and bins[-1] == 20.0 and abs(float(bins[127])) < 1e-6


def test_twohot_encode_on_uneven_spacing_and_a_batch_of_sequences():
    bins = torch.tensor([-1.0, -0.5, 0.0, 0.5, 1.0])  # spacing 0.5
    x = torch.tensor([[0.25, -0.875, 2.0], [0.0, -3.0, 0.4]])  # (B, T)
    w = twohot_encode(x, bins)
    assert w.shape == (2, 3, 5)
    expected = torch.tensor([[[0, 0, 0.5, 0.5, 0], [0.75, 0.25, 0, 0, 0], [0, 0, 0, 0, 1]],
                             [[0, 0, 1, 0, 0], [1, 0, 0, 0, 0], [0, 0, 0.2, 0.8, 0]]])
    assert torch.allclose(w, expected, atol=1e-6)


def test_twohot_encode_keeps_the_dtype_and_device_of_its_input():
    x = torch.tensor([0.3, -1.7], dtype=torch.float64)
    w = twohot_encode(x, torch.linspace(-2, 2, 5, dtype=torch.float64))
    assert w.dtype == torch.float64 and torch.allclose((w * torch.linspace(-2, 2, 5)).sum(-1), x)
    assert twohot_encode(x.float().to("meta"), torch.linspace(-2, 2, 5, device="meta")).device.type == "meta"


def test_twohot_log_prob_does_not_depend_on_the_batch_shape():
    torch.manual_seed(0)
    bins = twohot_bins(41, -5, 5)
    logits, target = torch.randn(2, 3, 41), torch.randn(2, 3) * 10
    lp = TwoHot(logits, bins).log_prob(target)
    assert lp.shape == (2, 3)
    flat = TwoHot(logits.reshape(6, 41), bins).log_prob(target.reshape(6))
    assert torch.allclose(lp, flat.view(2, 3))
    assert torch.allclose(lp[1, 2], TwoHot(logits[1, 2], bins).log_prob(target[1, 2]))


def test_unimix_zero_leaves_the_logits_alone():
    logits = torch.tensor([[0.0, -200.0, 3.0]])
    assert torch.equal(unimix_logits(logits, 0.0), logits)
    assert torch.isfinite(categorical_kl(unimix_logits(logits, 0.0), torch.zeros(1, 3))).all()


def test_onehot_entropy_and_mode_match_the_categorical():
    torch.manual_seed(0)
    logits = torch.randn(3, 4, 5, requires_grad=True)  # (B, S, C)
    dist = OneHotST(logits)
    ref = td.Categorical(logits=logits).entropy().sum(-1)
    assert dist.entropy().shape == (3,) and torch.allclose(dist.entropy(), ref, atol=1e-6)
    mode = dist.mode()
    assert torch.allclose(mode.detach(), F.one_hot(logits.argmax(-1), 5).float(), atol=1e-6)
    weights = torch.randn(3, 4, 5)
    g_mode, = torch.autograd.grad((mode * weights).sum(), logits)
    g_probs, = torch.autograd.grad((torch.softmax(logits, -1) * weights).sum(), logits)
    assert torch.allclose(g_mode, g_probs, atol=1e-6)  # straight through


def test_onehot_samples_follow_the_probabilities_per_variable():
    torch.manual_seed(0)
    probs = torch.tensor([[0.7, 0.2, 0.1], [0.1, 0.1, 0.8]])  # (S, C)
    logits = probs.log().expand(4000, 2, 3)  # (N, S, C)
    sample = OneHotST(logits).sample()
    assert sample.shape == (4000, 2, 3) and torch.allclose(sample.sum(-1), torch.ones(4000, 2))
    assert torch.allclose(sample.mean(0), probs, atol=0.03)


def test_onehot_samples_keep_every_class_column_and_never_pass_the_last():
    torch.manual_seed(0)
    rare = OneHotST(torch.tensor([[0.0, 0.0, -40.0]]).expand(50, 1, 3))  # the last class ~never drawn
    assert rare.sample().shape == (50, 1, 3)
    assert torch.allclose(rare.mode(), torch.tensor([1.0, 0.0, 0.0]).expand(50, 1, 3), atol=1e-6)
    short = OneHotST(torch.zeros(400, 3))
    short.probs = short.probs * 0.9  # cumulative probability below some draws (as rounding can leave it)
    sample = short.sample()
    assert torch.allclose(sample.sum(-1), torch.ones(400)) and sample[:, 2].sum() > 100


def test_onehot_samples_on_the_logits_device():
    assert OneHotST(torch.zeros(2, 3, 4, device="meta")).sample().device.type == "meta"


def test_gaussian_from_params_entropy_and_samples():
    torch.manual_seed(0)
    params = torch.randn(2, 3, 8)  # (B, T, 2S)
    g = Gaussian.from_params(params)
    assert torch.equal(g.mean, params[..., :4]) and torch.equal(g.mode(), params[..., :4])
    assert torch.allclose(g.std, F.softplus(params[..., 4:]) + 0.1)
    assert Gaussian.from_params(torch.full((1, 2), -30.0)).std.item() == pytest.approx(0.1)
    assert torch.allclose(g.entropy(), td.Normal(g.mean, g.std).entropy().sum(-1), atol=1e-6)
    wide = Gaussian(torch.tensor([1.0, -2.0]).expand(20000, 2), torch.tensor([0.5, 2.0]).expand(20000, 2))
    s = wide.sample()
    assert torch.allclose(s.mean(0), torch.tensor([1.0, -2.0]), atol=0.05)
    assert torch.allclose(s.std(0), torch.tensor([0.5, 2.0]), rtol=0.05)


def test_bounded_normal_matches_a_normal_on_tanh_of_the_mean():
    torch.manual_seed(0)
    params = torch.randn(2, 5, 6) * 2  # (B, T, 2A), A = 3
    d = BoundedNormal(params)
    assert d.mean.shape == d.std.shape == (2, 5, 3)
    assert torch.allclose(d.mode(), torch.tanh(params[..., :3]))
    ref = td.Normal(torch.tanh(params[..., :3]), d.std)
    a = torch.rand(2, 5, 3) * 2 - 1
    assert torch.allclose(d.log_prob(a), ref.log_prob(a).sum(-1), atol=1e-5)
    assert torch.allclose(d.entropy(), ref.entropy().sum(-1), atol=1e-6)
    fresh = BoundedNormal(torch.zeros(1, 2))  # DreamerV3: std starts near its max
    assert fresh.std.item() == pytest.approx(0.1 + 0.9 / (1 + math.exp(-2.0)), abs=1e-6)


def test_bernoulli_log_prob_and_mean_match_torch():
    logits = torch.tensor([[-2.0, 0.0, 3.0], [1.0, -1.0, 0.5]])
    target = torch.tensor([[0.0, 1.0, 1.0], [1.0, 0.0, 0.0]])
    b = Bernoulli(logits)
    ref = td.Bernoulli(logits=logits)
    assert torch.allclose(b.mean, ref.mean)
    assert b.log_prob(target).shape == (2, 3) and torch.allclose(b.log_prob(target), ref.log_prob(target))
