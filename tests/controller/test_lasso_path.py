"""The path machinery of torchrig.controller.lasso_newton: face solves (direct and inactive-set), the exact homotopy,
and path steps that finish the rows whose Newton steps cycle."""

from __future__ import annotations

import pytest
import torch
from test_lasso import _data

from torchrig.controller.lasso import _coordinate_descent, alpha_max, gram
from torchrig.controller.lasso_newton import Grams, homotopy, newton_rows, path_step, solve_faces

pytestmark = pytest.mark.numeric  # rerun under MKL_CBWR=COMPATIBLE by .ci/run

F64 = torch.float64


def _kkt_error(G: torch.Tensor, c: torch.Tensor, W: torch.Tensor, alpha: float) -> torch.Tensor:
    """Per row ``(n,)``: the largest violation of ``g = alpha sign(w)`` on the support, ``|g| <= alpha`` off it,
    relative to alpha; ``c``/``W`` ``(n, P)``, one ``G (P, P)``."""
    g = c - W @ G
    on = W != 0
    e_on = torch.where(on, (g - alpha * torch.sign(W)).abs(), torch.zeros_like(g)).amax(-1)
    e_off = (g.abs() - alpha).clamp(min=0.0).masked_fill(on, 0.0).amax(-1)
    return torch.maximum(e_on, e_off) / alpha


def _problem(seed: int = 0, N: int = 200, P: int = 40, T: int = 8):
    X, Y = _data(N=N, P=P, T=T, seed=seed, mean=1.0)  # uncentered: an ill-conditioned G, as the controller's
    G, c, yy, _, _ = gram(X, Y, False)
    return G, c.T.contiguous(), yy, torch.zeros(T, dtype=torch.long)


def test_inactive_set_solves_equal_direct_solves():
    """Small supports are solved on G_AA, large ones through H = G^-1 on the inactive set: both are G_AA^-1 r_A."""
    g = torch.Generator().manual_seed(0)
    B, P, n = 2, 30, 40
    X = torch.randn(B, 3 * P, P, generator=g, dtype=F64)
    G = X.mT @ X / (3 * P)
    gr = Grams.of(G)
    assert gr.inverse.all()
    k = torch.randint(1, P + 1, (n,), generator=g)
    act = torch.stack([torch.randperm(P, generator=g) < k[i] for i in range(n)])
    blk = torch.arange(n) % B
    rhs = torch.randn(n, P, 2, generator=g, dtype=F64)
    x, ok = solve_faces(gr, rhs, act, blk)
    assert ok.all() and bool((2 * k > P).any()) and bool((2 * k <= P).any())  # both ways were taken
    for i in range(n):
        A = act[i]
        ref = torch.linalg.solve(G[blk[i]][A][:, A], rhs[i, A])
        torch.testing.assert_close(x[i, A], ref, atol=1e-10, rtol=0)
        assert (x[i, ~A] == 0).all()


def test_homotopy_follows_the_exact_path_and_resumes_from_its_state():
    """From alpha_max (all zero) to alpha_max / 50 kink by kink: an exact KKT point equal to coordinate descent's;
    stopped every 3 kinks and resumed from its state, it reaches the same solution."""
    G, c, yy, blk = _problem(seed=1)
    gr = Grams.of(G[None])
    a0 = alpha_max(c)
    a1 = a0 / 50
    n, P = c.shape
    W, V = torch.zeros(n, P, dtype=F64), torch.zeros(n, P, dtype=F64)
    ok, reached = homotopy(gr, c, blk, a0, a1, W, V, 1000)
    assert ok.all() and torch.equal(reached, torch.full((n,), a1, dtype=F64))
    assert float(_kkt_error(G, c, W, a1).max()) < 1e-10
    slow, _, conv = _coordinate_descent(G[None], c.T[:, None, :].clone(), yy[None], a1,
                                        torch.zeros(P, 1, n, dtype=F64), 100000, 1e-14)  # fmt: skip
    assert conv
    torch.testing.assert_close(W, slow[:, 0].T, atol=1e-7, rtol=0)
    for t in range(n):  # V is the face direction G_AA^-1 s_A
        A = W[t] != 0
        torch.testing.assert_close(G[A][:, A] @ V[t, A], torch.sign(W[t, A]), atol=1e-9, rtol=0)
    Wr, Vr = torch.zeros_like(W), torch.zeros_like(V)
    state = (Wr != 0, torch.zeros_like(Wr), torch.full((n,), -1, dtype=torch.long))
    alpha, calls = torch.full((n,), a0, dtype=F64), 0
    done = torch.zeros(n, dtype=torch.bool)
    while not bool(done.all()):
        calls += 1
        done, alpha = homotopy(gr, c, blk, alpha, a1, Wr, Vr, 3, state)
        assert calls < 200
    assert calls > 2
    torch.testing.assert_close(Wr, W, atol=1e-10, rtol=0)


def test_path_step_finishes_the_rows_whose_newton_steps_cycle():
    """One long alpha step (many kinks): plain Newton steps reach no fixed point on most rows; the path step
    (Newton, then homotopy rounds) gives every row its exact solution."""
    for seed in range(3):
        G, c, yy, blk = _problem(seed=seed)
        gr = Grams.of(G[None])
        a0 = alpha_max(c)
        a1 = 0.01 * a0
        n, P = c.shape
        zero = torch.zeros(n, P, dtype=F64)
        plain, _ = newton_rows(gr, c, blk, a1, zero.clone(), zero.clone(), a0 - a1, 3)
        assert not bool(plain.all())
        W = zero.clone()
        done, V = path_step(gr, c, blk, a0, a1, W, zero.clone())
        assert done.all()
        assert float(_kkt_error(G, c, W, a1).max()) < 1e-10
        assert ((V != 0) == (W != 0)).all()
