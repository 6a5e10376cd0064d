"""Distributions and pure losses against their reference formulas."""

import math

import numpy as np
import pytest
import torch

from encoders.distributions import (
    BoundedNormal,
    OneHotST,
    TwoHot,
    categorical_kl,
    gaussian_kl,
    symexp,
    symlog,
    twohot_bins,
    twohot_encode,
    unimix_logits,
)
from encoders.losses import gaussian_nll, image_mse, kl_balance, twohot_nll
from latent_ecl.policies.returns import lambda_returns, percentile_range


def test_symlog_symexp_reference_and_inverse():
    x = torch.tensor([-100.0, -2.5, -1e-3, 0.0, 0.7, 1000.0])
    ref = torch.tensor([float(np.sign(v)) * math.log(1 + abs(v)) for v in x.tolist()])
    assert torch.allclose(symlog(x), ref)
    assert torch.allclose(symexp(symlog(x)), x, rtol=1e-5, atol=1e-6)


def test_twohot_encode_reference():
    bins = torch.tensor([-2.0, -1.0, 0.0, 1.0, 2.0])
    w = twohot_encode(torch.tensor([0.25, -1.0, 5.0, -7.0]), bins)
    expected = torch.tensor([[0, 0, 0.75, 0.25, 0], [0, 1, 0, 0, 0], [0, 0, 0, 0, 1], [1, 0, 0, 0, 0]])
    assert torch.allclose(w, expected)
    x = torch.randn(1000) * 1.5
    w = twohot_encode(x, bins)
    assert torch.allclose(w.sum(-1), torch.ones(1000))
    assert torch.allclose((w * bins).sum(-1), x.clamp(-2, 2), atol=1e-5)  # expectation is exact


def test_twohot_nll_and_mean_reference():
    bins = twohot_bins(255)
    logits = torch.randn(7, 255)
    target = torch.tensor([0.0, 1.0, -3.0, 10.0, 123.0, -0.4, 2.2])
    weights = twohot_encode(symlog(target), bins)
    ref = -(weights * torch.log_softmax(logits, -1)).sum(-1)
    assert torch.allclose(twohot_nll(logits, target, bins), ref)
    # a distribution concentrated on symlog(5) has mean 5
    one = torch.full((1, 255), -1e9)
    i = int(torch.argmin((bins - symlog(torch.tensor(5.0))).abs()))
    one[0, i] = 0.0
    assert torch.allclose(TwoHot(one, bins).mean, symexp(bins[i]).reshape(1))


def test_categorical_and_gaussian_kl_reference():
    p, q = torch.randn(4, 3, 6), torch.randn(4, 3, 6)
    ref = torch.distributions.kl_divergence(torch.distributions.Categorical(logits=p),
                                            torch.distributions.Categorical(logits=q))
    assert torch.allclose(categorical_kl(p, q), ref, atol=1e-6)
    m1, s1, m2, s2 = torch.randn(5), torch.rand(5) + 0.1, torch.randn(5), torch.rand(5) + 0.1
    normal = torch.distributions.Normal
    ref = torch.distributions.kl_divergence(normal(m1, s1), normal(m2, s2))
    assert torch.allclose(gaussian_kl(m1, s1, m2, s2), ref, atol=1e-5)


def test_kl_balance_free_bits_and_gradient_routing():
    post = torch.randn(8, 4, 5, requires_grad=True)
    prior = torch.randn(8, 4, 5, requires_grad=True)
    dyn = categorical_kl(post.detach(), prior).sum(-1)
    rep = categorical_kl(post, prior.detach()).sum(-1)
    loss = kl_balance(dyn, rep, 0.5, 0.1, free_nats=1.0)
    ref = 0.5 * torch.clamp(dyn, min=1.0) + 0.1 * torch.clamp(rep, min=1.0)
    assert torch.allclose(loss, ref)
    # dyn trains only the prior, rep only the posterior
    g_prior, = torch.autograd.grad(kl_balance(dyn, rep, 1.0, 0.0, 0.0).sum(), prior, retain_graph=True)
    g_post = torch.autograd.grad(kl_balance(dyn, rep, 1.0, 0.0, 0.0).sum(), post, allow_unused=True,
                                 retain_graph=True)[0]
    assert g_prior.abs().sum() > 0 and (g_post is None or g_post.abs().sum() == 0)
    # below the free nats there is no gradient at all
    small = torch.tensor([0.3], requires_grad=True)
    g, = torch.autograd.grad(kl_balance(small, small, 0.5, 0.1, 1.0).sum(), small)
    assert g.item() == 0.0


def test_unimix_and_straight_through():
    logits = torch.tensor([[[20.0, -20.0, -20.0, -20.0]]], requires_grad=True)
    mixed = unimix_logits(logits, 0.01)
    probs = mixed.exp()
    assert torch.allclose(probs.sum(-1), torch.ones(1, 1))
    assert probs.min() >= 0.01 / 4 - 1e-7
    sample = OneHotST(mixed).sample()
    assert set(sample.detach().unique().tolist()) <= {0.0, 1.0} or torch.allclose(sample.detach().sum(-1), 1)
    (sample * torch.arange(4.0)).sum().backward()
    assert logits.grad.abs().sum() > 0  # straight-through gradient reaches the logits


def test_lambda_returns_reference():
    torch.manual_seed(0)
    H, N, gamma = 6, 3, 0.9
    r, v, c = torch.randn(H, N), torch.randn(H + 1, N), (torch.rand(H, N) > 0.2).float()
    # lambda = 1: discounted reward sum bootstrapped with v_H
    ret = lambda_returns(r, v, c, gamma, 1.0)
    ref = v[-1].clone()
    for t in reversed(range(H)):
        ref = r[t] + gamma * c[t] * ref
    assert torch.allclose(ret[0], ref, atol=1e-5)
    # lambda = 0: one-step TD targets
    assert torch.allclose(lambda_returns(r, v, c, gamma, 0.0), r + gamma * c * v[1:], atol=1e-6)


def test_misc_losses():
    a, b = torch.rand(2, 3, 4, 4, 3), torch.rand(2, 3, 4, 4, 3)
    assert torch.allclose(image_mse(a, b), ((a - b) ** 2).reshape(2, 3, -1).sum(-1))
    m, ls, x = torch.randn(5, 2), torch.randn(5, 2) * 0.3, torch.randn(5, 2)
    ref = -torch.distributions.Normal(m, ls.exp()).log_prob(x).sum(-1)
    assert torch.allclose(gaussian_nll(m, ls, x), ref, atol=1e-5)
    x = torch.arange(101.0)
    assert percentile_range(x).item() == pytest.approx(90.0)


def test_bounded_normal_policy():
    params = (torch.randn(64, 4) * 3).requires_grad_()
    d = BoundedNormal(params)
    a = d.rsample()
    assert a.abs().max() <= 1.0 and d.std.min() >= 0.1 - 1e-6 and d.std.max() <= 1.0 + 1e-6
    a.sum().backward()
    assert params.grad.abs().sum() > 0
