"""torchrig.fit.qp.simplex_qp: the batched exact simplex QP, against closed forms and brute force."""

import math
from itertools import combinations

import pytest
import torch

from torchrig.fit.qp import simplex_qp

D = torch.float64


def _project_simplex(y):
    """Euclidean projection of each row of ``y (V, C)`` onto the simplex (sort-based, Duchi et al. 2008)."""
    u, _ = torch.sort(y, dim=1, descending=True)
    css = u.cumsum(1) - 1.0
    k = torch.arange(1, y.shape[1] + 1, dtype=y.dtype)
    rho = ((u - css / k) > 0).sum(1, keepdim=True)
    theta = css.gather(1, rho - 1) / rho
    return (y - theta).clamp(min=0)


def _brute_force_value(A, b, mask):
    """The optimum value over all supports (equality-constrained solves; singular supports skipped)."""
    C = b.shape[0]
    best = math.inf
    free = [i for i in range(C) if mask[i]]
    for n in range(1, len(free) + 1):
        for s in map(list, combinations(free, n)):
            K = torch.zeros(n + 1, n + 1, dtype=D)
            K[:n, :n], K[:n, n], K[n, :n] = A[s][:, s], 1.0, 1.0
            sol = torch.linalg.lstsq(K, torch.cat([b[s], torch.ones(1, dtype=D)])).solution
            if bool((sol[:n] >= -1e-12).all()) and abs(float(sol[:n].sum()) - 1.0) < 1e-9:
                w = torch.zeros(C, dtype=D)
                w[s] = sol[:n].clamp(min=0)
                best = min(best, float(w @ A @ w - 2 * b @ w))
    return best


def _objective(A, b, w):
    return torch.einsum("vc,vcd,vd->v", w, A, w) - 2 * (b * w).sum(1)


def _random_psd(V, C, rank, seed):
    g = torch.Generator().manual_seed(seed)
    L = torch.randn(V, rank, C, generator=g, dtype=D)
    return L.transpose(1, 2) @ L, torch.randn(V, C, generator=g, dtype=D), g


def test_identity_hessian_gives_the_euclidean_projection_onto_the_simplex():
    g = torch.Generator().manual_seed(0)
    V, C = 50, 6
    b = torch.randn(V, C, generator=g, dtype=D)
    A = torch.eye(C, dtype=D).expand(V, C, C).clone()
    w = simplex_qp(A, b, torch.ones(V, C, dtype=torch.bool))
    torch.testing.assert_close(w, _project_simplex(b), atol=1e-9, rtol=0)


def test_interior_optimum_equals_the_closed_form_kkt_solution():
    """With b = A w* + nu 1 for an interior w*, the optimum is w* (no bound active)."""
    A, _, g = _random_psd(20, 5, 8, seed=1)
    w_star = torch.rand(20, 5, generator=g, dtype=D) + 0.2
    w_star = w_star / w_star.sum(1, keepdim=True)
    b = torch.einsum("vcd,vd->vc", A, w_star) + torch.randn(20, 1, generator=g, dtype=D)
    w = simplex_qp(A, b, torch.ones(20, 5, dtype=torch.bool))
    torch.testing.assert_close(w, w_star, atol=1e-7, rtol=0)


def test_feasible_and_optimal_against_brute_force_with_singular_hessians():
    """Rank-deficient A (fewer poses than slots, duplicated bones): still the optimum value."""
    A, b, g = _random_psd(25, 5, 2, seed=2)
    A[:5, :, 4], A[:5, 4, :] = A[:5, :, 0], A[:5, 0, :]  # slot 4 duplicates slot 0 in 5 rows
    A[:5, 4, 4] = A[:5, 0, 0]
    b[:5, 4] = b[:5, 0]
    mask = torch.rand(25, 5, generator=g) > 0.2
    mask[:, 1] = True
    w = simplex_qp(A, b, mask)
    assert bool((w >= 0).all()) and bool((w[~mask] == 0).all())
    torch.testing.assert_close(w.sum(1), torch.ones(25, dtype=D), atol=1e-12, rtol=0)
    f = _objective(A, b, w)
    for i in range(25):
        best = _brute_force_value(A[i], b[i], mask[i])
        assert float(f[i]) <= best + 1e-7 * (1 + abs(best))


def test_the_result_satisfies_the_kkt_conditions():
    A, b, g = _random_psd(30, 6, 10, seed=3)
    mask = torch.rand(30, 6, generator=g) > 0.3
    mask[:, 0] = True
    w = simplex_qp(A, b, mask)
    grad = torch.einsum("vcd,vd->vc", A, w) - b  # half the gradient
    support = w > 1e-12
    nu = (grad * support).sum(1) / support.sum(1)  # the common value on the support
    scale = torch.diagonal(A, dim1=1, dim2=2).mean(1)
    gap = (grad - nu[:, None]) / scale[:, None]
    assert float(gap[support].abs().max()) < 1e-6  # stationary on the support
    assert float(gap[mask & ~support].min()) > -1e-6  # no admissible slot would lower the loss


def test_the_warm_start_does_not_change_a_strictly_convex_optimum():
    A, b, g = _random_psd(15, 5, 9, seed=4)
    mask = torch.ones(15, 5, dtype=torch.bool)
    w_uniform = simplex_qp(A, b, mask)
    w0 = torch.rand(15, 5, generator=g, dtype=D) * 3  # any positive sum: renormalised
    w0[:3] = 0.0  # an all-zero row starts uniform
    w0[3:6, 1:] = 0.0  # a vertex of the simplex
    torch.testing.assert_close(simplex_qp(A, b, mask, w0=w0), w_uniform, atol=1e-9, rtol=0)


def test_zero_iterations_return_the_normalised_feasible_warm_start():
    A, b, g = _random_psd(6, 4, 5, seed=5)
    mask = torch.tensor([[True, True, False, True]] * 6)
    w0 = torch.rand(6, 4, generator=g, dtype=D)
    w = simplex_qp(A, b, mask, w0=w0, max_iter=0)
    expected = w0 * mask
    torch.testing.assert_close(w, expected / expected.sum(1, keepdim=True))


def test_a_single_admissible_slot_is_one_hot():
    A, b, _ = _random_psd(4, 3, 3, seed=6)
    mask = torch.zeros(4, 3, dtype=torch.bool)
    mask[torch.arange(4), torch.tensor([0, 2, 1, 2])] = True
    assert torch.equal(simplex_qp(A, b, mask), mask.to(D))


def test_permuting_the_slots_permutes_the_solution():
    A, b, g = _random_psd(10, 5, 7, seed=7)
    mask = torch.rand(10, 5, generator=g) > 0.3
    mask[:, 2] = True
    p = torch.tensor([3, 0, 4, 2, 1])
    w = simplex_qp(A, b, mask)
    wp = simplex_qp(A[:, p][:, :, p], b[:, p], mask[:, p])
    torch.testing.assert_close(wp, w[:, p], atol=1e-9, rtol=0)


def test_float32_inputs_give_a_float32_feasible_answer():
    A, b, _ = _random_psd(8, 4, 6, seed=8)
    mask = torch.ones(8, 4, dtype=torch.bool)
    w32 = simplex_qp(A.float(), b.float(), mask)
    assert w32.dtype == torch.float32
    assert bool((w32 >= 0).all())
    torch.testing.assert_close(w32.sum(1), torch.ones(8), atol=1e-6, rtol=0)
    torch.testing.assert_close(w32.double(), simplex_qp(A, b, mask), atol=1e-3, rtol=0)


def test_bad_shapes_and_empty_masks_are_refused():
    A, b, _ = _random_psd(3, 4, 5, seed=9)
    mask = torch.ones(3, 4, dtype=torch.bool)
    with pytest.raises(ValueError, match=r"expected A \(V, C, C\).*\(3, 3, 3\)"):
        simplex_qp(A[:, :3, :3], b, mask)
    with pytest.raises(ValueError, match="mask"):
        simplex_qp(A, b, mask[:, :3])
    mask[1] = False
    with pytest.raises(ValueError, match="at least one admissible slot"):
        simplex_qp(A, b, mask)
