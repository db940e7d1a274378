"""torchrig.refine.prox: the soft threshold is the L1 proximal operator, in Adam's metric too."""

import pytest
import torch

from torchrig.refine.prox import adam_prox_l1_, soft_threshold

D = torch.float64

pytestmark = pytest.mark.usefixtures("one_thread")


def test_soft_threshold_is_the_prox_of_the_l1_norm():
    """``soft_threshold(x, tau) = argmin_y (y - x)^2 / 2 + tau |y|``, checked on a fine grid of y."""
    x = torch.tensor([-2.0, -0.3, 0.0, 0.1, 0.45, 3.0], dtype=D)
    tau = torch.tensor([0.5, 0.5, 0.2, 0.3, 0.4, 1.0], dtype=D)
    y = torch.linspace(-4, 4, 16001, dtype=D)[:, None]
    brute = y[(0.5 * (y - x) ** 2 + tau * y.abs()).argmin(0), 0]
    torch.testing.assert_close(soft_threshold(x, tau), brute, atol=1e-3, rtol=0)
    assert soft_threshold(x, tau)[[1, 2, 3]].tolist() == [0.0, 0.0, 0.0]  # |x| <= tau: exactly zero
    torch.testing.assert_close(soft_threshold(x, 0.0), x)
    assert soft_threshold(x, 0.25).dtype == D


def test_soft_threshold_has_the_l1_subgradient_optimality():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(200, generator=g, dtype=D)
    tau = 0.7
    y = soft_threshold(x, tau)
    nz = y != 0
    torch.testing.assert_close((x - y)[nz], tau * torch.sign(y[nz]))  # x - y = tau sign(y) off zero
    assert bool(((x - y)[~nz].abs() <= tau).all())  # |x - y| <= tau at zero


def _adam_step(values, grads, lr=0.1, steps=1):
    p = torch.nn.Parameter(values.clone())
    opt = torch.optim.Adam([p], lr=lr)
    for _ in range(steps):
        opt.zero_grad()
        p.grad = grads.clone()
        opt.step()
    return p, opt


def test_the_adam_prox_thresholds_per_coordinate_by_adams_denominator():
    p, opt = _adam_step(torch.tensor([0.5, -0.02, 0.3], dtype=D), torch.tensor([1.0, 0.01, -4.0], dtype=D), steps=3)
    before = p.detach().clone()
    st = opt.state[p]
    denom = (st["exp_avg_sq"] / (1 - 0.999 ** float(st["step"]))).sqrt() + 1e-8
    adam_prox_l1_(p, opt, 0.05)
    torch.testing.assert_close(p.detach(), soft_threshold(before, 0.1 * 0.05 / denom))
    # in Adam's metric D / lr the result is the prox: argmin_y D (y - x)^2 / (2 lr) + l1 |y|
    y = torch.linspace(-1, 1, 40001, dtype=D)[:, None]
    brute = y[(denom / (2 * 0.1) * (y - before) ** 2 + 0.05 * y.abs()).argmin(0), 0]
    torch.testing.assert_close(p.detach(), brute, atol=1e-4, rtol=0)


def test_the_adam_prox_without_state_zero_l1_and_bad_l1():
    p = torch.nn.Parameter(torch.tensor([0.05, -0.5, 0.2], dtype=D))
    opt = torch.optim.Adam([torch.nn.Parameter(torch.zeros(1, dtype=D)), p], lr=0.5)  # p in a group, no state yet
    adam_prox_l1_(p, opt, 0.0)
    assert p.detach().tolist() == [0.05, -0.5, 0.2]
    adam_prox_l1_(p, opt, 0.2)  # plain threshold lr * l1 = 0.1
    torch.testing.assert_close(p.detach(), torch.tensor([0.0, -0.4, 0.1], dtype=D))
    with pytest.raises(ValueError, match="l1 must be >= 0, got -1"):
        adam_prox_l1_(p, opt, -1.0)


def test_proximal_adam_solves_a_separable_lasso():
    """min_x sum (x - a)^2 / 2 + l1 |x|: the solution is soft_threshold(a, l1), small |a| exactly zero."""
    a = torch.tensor([1.0, -0.05, 0.08, -2.0], dtype=D)
    l1 = 0.1
    x = torch.nn.Parameter(torch.zeros(4, dtype=D))
    opt = torch.optim.Adam([x], lr=0.05)
    for _ in range(500):
        opt.zero_grad()
        (0.5 * (x - a) ** 2).sum().backward()
        opt.step()
        adam_prox_l1_(x, opt, l1)
    expected = soft_threshold(a, l1)
    torch.testing.assert_close(x.detach(), expected, atol=5e-3, rtol=0)
    assert x.detach()[1].item() == 0.0 and x.detach()[2].item() == 0.0
