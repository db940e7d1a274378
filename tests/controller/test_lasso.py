"""The LASSO solvers (torchrig.controller.lasso and .lasso_newton) against scikit-learn and the slow path."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from sklearn.linear_model import Lasso, LassoCV

from torchrig.controller.lasso import _coordinate_descent, _solve, gram, lasso, lasso_cv
from torchrig.controller.lasso_newton import duality_gap, newton_solve

pytestmark = pytest.mark.numeric  # rerun under MKL_CBWR=COMPATIBLE by .ci/run

F64 = torch.float64


def _data(N: int = 120, P: int = 24, T: int = 4, seed: int = 0, mean: float = 0.0):
    """Correlated columns (a feature and its square, as the controller's), a sparse truth, noise."""
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(N, P, generator=g, dtype=F64)
    X[:, P // 2 :] = X[:, : P - P // 2] ** 2 + 0.3 * X[:, P // 2 :] + mean  # uncentered when mean != 0
    X = X / X.std(0)
    W = torch.zeros(P, T, dtype=F64)
    for t in range(T):
        W[torch.randperm(P, generator=g)[:4], t] = torch.randn(4, generator=g, dtype=F64)
    Y = X @ W + 0.5 * torch.randn(N, T, generator=g, dtype=F64)
    return X, Y


def _folds(N: int, K: int, seed: int = 0):
    perm = torch.randperm(N, generator=torch.Generator().manual_seed(seed))
    vals = list(torch.tensor_split(perm, K))
    return [(torch.cat(vals[:k] + vals[k + 1 :]).numpy(), v.numpy()) for k, v in enumerate(vals)]


@pytest.mark.parametrize("fit_intercept", [False, True])
def test_lasso_cv_matches_sklearn_lassocv(fit_intercept):
    """Same alphas, same folds, least-CV-error rule per target: sklearn's alpha_, CV errors and coefficients."""
    X, Y = _data(mean=1.0)
    r = lasso_cv(X, Y, n_alphas=12, folds=4, rule="min", per_target=True, patience=None,
                 fit_intercept=fit_intercept, tol=1e-10)  # fmt: skip
    for t in range(Y.shape[1]):
        sk = LassoCV(alphas=r.alphas.numpy(), cv=_folds(len(X), 4), fit_intercept=fit_intercept, tol=1e-12,
                     max_iter=100000).fit(X.numpy(), Y[:, t].numpy())  # fmt: skip
        assert sk.alpha_ == pytest.approx(float(r.alpha[t]), rel=1e-12)
        np.testing.assert_allclose(r.mse[:, :, t].T.numpy(), sk.mse_path_, rtol=1e-6)
        np.testing.assert_allclose(r.coef[t].numpy(), sk.coef_, atol=1e-6, rtol=0)
        np.testing.assert_array_equal(r.coef[t].numpy() == 0, sk.coef_ == 0)


def test_cv_coefficients_read_from_the_path_equal_a_refit():
    """No refit: each target's coefficients come from the all-data path; they equal lasso() at its alpha."""
    X, Y = _data(seed=2, mean=0.5)
    r = lasso_cv(X, Y, n_alphas=15, folds=5, rule="1se", per_target=True, fit_intercept=False)
    for t in range(Y.shape[1]):
        coef, _ = lasso(X, Y[:, t : t + 1], float(r.alpha[t]), fit_intercept=False, tol=1e-10)
        torch.testing.assert_close(r.coef[t], coef[0], atol=1e-7, rtol=0)
        assert torch.equal(r.coef[t] == 0, coef[0] == 0)


def test_newton_steps_reach_the_exact_kkt_point_of_coordinate_descent():
    """The active-set Newton solve (warm-started, as on a path) and the slow coordinate-descent solve agree;
    the Newton one is an exact KKT point."""
    X, Y = _data(seed=4, mean=1.0)
    G, c, yy, _, _ = gram(X, Y, False)
    alpha = 0.05
    W = lasso(X, Y, 1.3 * alpha, fit_intercept=False)[0][None].contiguous()  # (1, T, P): the previous path point
    done, V = newton_solve(G[None], c.T[None].contiguous(), alpha, W)
    assert done.all()
    g = c.T - W[0] @ G  # KKT: g = alpha sign(w) on the support, |g| <= alpha off it
    on = W[0] != 0
    torch.testing.assert_close(g[on], alpha * torch.sign(W[0][on]), atol=1e-12, rtol=0)
    assert (g[~on].abs() <= alpha * (1 + 1e-12)).all()
    assert float(duality_gap(G[None], c.T[None], yy[None], W, alpha).max()) < 1e-12
    slow, _, ok = _coordinate_descent(G[None], c[:, None, :].clone(), yy[None], alpha,
                                      torch.zeros(X.shape[1], 1, Y.shape[1], dtype=F64), 100000, 1e-14)  # fmt: skip
    assert ok
    torch.testing.assert_close(W[0].T, slow[:, 0], atol=1e-7, rtol=0)
    # the face direction V = G_AA^-1 s_A (zero off the support): the solution moves by dalpha * V along the face
    for t in range(Y.shape[1]):
        A = on[t]
        torch.testing.assert_close(G[A][:, A] @ V[0, t, A], torch.sign(W[0, t, A]), atol=1e-10, rtol=0)
        assert (V[0, t, ~A] == 0).all()


def test_singular_supports_fall_back_to_coordinate_descent():
    """More features than samples: the Newton steps may meet singular supports; the result is still sklearn's."""
    X, Y = _data(N=20, P=40, T=3, seed=5)
    for alpha in [0.02, 0.2]:
        coef, _ = lasso(X, Y, alpha, fit_intercept=True, tol=1e-10, max_iter=100000)
        sk = Lasso(alpha=alpha, tol=1e-12, max_iter=1000000).fit(X.numpy(), Y.numpy())
        np.testing.assert_allclose(coef.numpy(), sk.coef_, atol=1e-5, rtol=0)


def test_solve_batches_folds_and_targets():
    """_solve on stacked Gram matrices equals one solve per (block, target)."""
    X, Y = _data(seed=6, mean=1.0)
    blocks = [gram(X[i::2], Y[i::2], False) for i in range(2)]
    G = torch.stack([b[0] for b in blocks])
    c = torch.stack([b[1] for b in blocks])
    yy = torch.stack([b[2] for b in blocks])
    W, _ = _solve(G, c, yy, 0.03, None, 5000, 1e-10)
    for b in range(2):
        for t in range(Y.shape[1]):
            one, _ = _solve(G[b : b + 1], c[b : b + 1, :, t : t + 1], yy[b : b + 1, t : t + 1], 0.03, None, 5000, 1e-10)
            torch.testing.assert_close(W[b, :, t], one[0, :, 0], atol=1e-12, rtol=0)
