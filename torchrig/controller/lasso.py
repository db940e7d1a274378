"""LASSO in torch: exact active-set solves on one Gram matrix per fold, vectorised over targets, and K-fold CV.

Objective, per target column ``y`` of ``Y`` (exactly scikit-learn's ``Lasso``)::

    (1 / (2N)) ||y - X w - b||^2 + alpha ||w||_1

with the intercept ``b`` obtained by centering ``X`` and ``Y`` (``fit_intercept=True``) or fixed to 0.

Solver (float64, every target and every CV fold solved together, one problem per ``(fold, target)``):

- **active-set Newton steps** first (:mod:`torchrig.controller.lasso_newton`, a primal-dual active-set /
  semismooth Newton method): guess the support and signs from ``d w + g``, solve the quadratic on
  that face exactly (batched Cholesky, problems packed by support size), repeat until the face
  repeats, which is an exact KKT point (exact zeros, gap at round-off). Along a regularisation path
  each solution also gives its face direction ``G_AA^{-1} s_A``, so the next alpha starts from the
  previous solution moved along its face (exact when no kink lies between the two alphas): 1-2
  solves per problem and alpha. Uncentered polynomial features (``fit_intercept=False``, the
  controller's default) make ``G`` ill-conditioned (condition 3e4-7e5 on the character runs), where
  coordinate descent needs hundreds of sweeps and this needs none. Large supports are solved on the
  inactive set through the fold's inverse Gram matrix (:func:`torchrig.controller.lasso_newton.solve_faces`);
- on a path, the problems whose Newton steps reach no fixed point in 3 steps (many kinks between two
  alphas: they cycle) follow the exact path instead, kink by kink (LARS-lasso homotopy,
  :func:`torchrig.controller.lasso_newton.path_step`), trying the Newton steps again every 4 kinks;
- what is still left (a cold start far from the solution, or a singular support when ``P > N``) is
  finished by the coordinate descent below, target columns that need it only: cyclic coordinate
  descent on ``G = Xc^T Xc / N`` and ``c = Xc^T yc / N`` with soft thresholding (coefficients become
  exactly zero), one coordinate at a time for all problems at once; an active set (at most 10 sweeps
  over the coordinates that are nonzero somewhere, then a full sweep); after each full sweep a
  monotone Newton step on the current support ("polish", :func:`_polish`);
- scikit-learn's stopping rule throughout: a problem is solved when its duality gap is at most
  ``tol * ||yc||^2 / N`` (the gap of ``sklearn.linear_model._cd_fast``); a warning past ``max_iter``.

:func:`lasso` from zero runs a short path from ``alpha_max`` (halving steps) so the Newton steps
start close; :func:`lasso_cv` solves the folds and the full data (one more block) along one path and
reads each target's final coefficients from the full-data path at its chosen alpha (no refit).

The solver runs on one intra-op thread (thousands of tiny ops: threads only add overhead).
"""

from __future__ import annotations

import contextlib
import math
import warnings
from dataclasses import dataclass

import torch
from torch import Tensor

from torchrig.controller.config import ControllerConfig
from torchrig.controller.lasso_newton import Grams, duality_gap, newton_rows, path_step
from torchrig.errors import InputError

#: the solvers' defaults are the ``controller`` section's (one set of defaults: :class:`ControllerConfig`)
_D = ControllerConfig()

__all__ = ["LassoConvergenceWarning", "LassoCVResult", "lasso", "lasso_cv", "alpha_max", "gram"]


_ACTIVE_SWEEPS = 10  # sweeps over the active set between full sweeps (each full sweep is followed by a polish)
_CV_IMPROVEMENT = 1e-3  # a CV error this much (relative) below the best so far is a new minimum
_POLISH_SWEEPS = 30  # a polish pass may cost (in flops) as much as this many active-set sweeps
_STEP_OVERHEAD = 20000  # the interpreter overhead of one coordinate step, in flop-equivalents (~20 us)


class LassoConvergenceWarning(UserWarning):
    """Coordinate descent stopped at ``max_iter`` before the duality gap reached ``tol``."""


def _check_xy(X: Tensor, Y: Tensor) -> None:
    if X.dim() != 2:
        raise InputError(f"lasso: X must have shape (N, P), got {tuple(X.shape)}")
    if Y.dim() != 2 or Y.shape[0] != X.shape[0]:
        raise InputError(f"lasso: Y must have shape ({X.shape[0]}, T), got {tuple(Y.shape)}")
    if not (bool(torch.isfinite(X).all()) and bool(torch.isfinite(Y).all())):
        raise InputError("lasso: X and Y must be finite")


def gram(X: Tensor, Y: Tensor, fit_intercept: bool = True) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Sufficient statistics in float64: ``G (P, P)``, ``c (P, T)``, ``yy (T,)``, ``x_mean (P,)``, ``y_mean (T,)``.

    ``G = Xc^T Xc / N``, ``c = Xc^T Yc / N``, ``yy = |Yc|^2 / N`` per column; ``Xc``, ``Yc`` are centered
    when ``fit_intercept`` (the means are returned), else equal to ``X``, ``Y`` (zero means).
    """
    X, Y = X.double(), Y.double()
    N = X.shape[0]
    x_mean = X.mean(0) if fit_intercept else X.new_zeros(X.shape[1])
    y_mean = Y.mean(0) if fit_intercept else Y.new_zeros(Y.shape[1])
    Xc, Yc = X - x_mean, Y - y_mean
    return Xc.T @ Xc / N, Xc.T @ Yc / N, (Yc * Yc).sum(0) / N, x_mean, y_mean


def alpha_max(c: Tensor) -> float:
    """Smallest ``alpha`` for which all coefficients are zero: ``max |c|`` over ``(..., P, T)``."""
    return float(c.abs().max()) if c.numel() else 0.0


def _duality_gap(G: Tensor, c: Tensor, yy: Tensor, W: Tensor, alpha: float) -> Tensor:
    """Duality gap ``(B, T)`` of the normalised objective; ``W``, ``c`` are ``(P, B, T)``, ``G (B, P, P)``."""
    g = c - torch.einsum("bij,jbt->ibt", G, W)  # X^T r / N
    wc = (W * c).sum(0)
    r2 = (yy - 2.0 * wc + (W * (c - g)).sum(0)).clamp(min=0.0)  # |r|^2 / N
    ry = yy - wc  # r^T y / N
    dual = g.abs().amax(0)
    const = torch.where(dual > alpha, alpha / dual.clamp(min=1e-300), torch.ones_like(dual))
    return 0.5 * r2 * (1.0 + const * const) + alpha * W.abs().sum(0) - const * ry


def _objective(M: Tensor, c: Tensor, w: Tensor, alpha: float) -> Tensor:
    """``w^T M w / 2 - w^T c + alpha |w|_1`` per problem (the objective less ``|yc|^2 / 2N``).

    ``M (..., n, n)``, ``c``/``w`` ``(..., n)`` -> ``(...)``.
    """
    return 0.5 * (w * (M @ w[..., None])[..., 0]).sum(-1) - (w * c).sum(-1) + alpha * w.abs().sum(-1)


def _polish(
    G: Tensor, c: Tensor, W: Tensor, alpha: float, budget: float, passes: int = 4, max_elements: int = 1 << 21
) -> None:
    """Active-set Newton steps on the current support and signs (in place; never raises the objective).

    On the support ``A`` with signs ``s`` the LASSO objective is the quadratic whose minimiser ``w*``
    solves ``G_AA w_A = c_A - alpha s_A``. The step goes from ``w`` towards ``w*``, stopping where a
    coefficient first reaches zero (which is set exactly to zero and leaves the support): along that
    segment the signs hold, so the objective decreases monotonically (a homotopy / active-set step).
    Coordinate descent alone converges slowly on correlated features; this makes the solve exact
    once the support is found. Problems are taken by increasing support size ``k`` (packed in
    chunks padded to their largest ``k``, Cholesky solves) while their total ``k^3 / 3`` stays within
    ``budget`` (flops per pass); the rest are left to coordinate descent. ``G (B, P, P)``,
    ``c``/``W`` ``(P, B, T)``.
    """
    P, B, T = W.shape
    on_all = (W != 0).permute(1, 2, 0).reshape(B * T, P)  # one row per problem (b, t)
    k_all = on_all.sum(-1)
    order = torch.argsort(k_all, stable=True)
    ks = k_all[order]
    cost = torch.cumsum(ks.double() ** 3 / 3.0, 0)
    first = int(torch.searchsorted(ks, torch.tensor(1)))
    stop = int(torch.searchsorted(cost, torch.tensor(float(budget), dtype=torch.float64), right=True))
    i = first
    while i < stop:
        n = int(ks[i])
        end = min(stop, i + max(1, max_elements // (n * n)))
        while end - i > 1 and (end - i) * int(ks[end - 1]) ** 2 > max_elements:
            end = i + max(1, (end - i) // 2)
        n = int(ks[end - 1])
        prob = order[i:end]
        i = end
        b, t = (prob // T)[:, None], (prob % T)[:, None]
        idx = torch.argsort((~on_all[prob]).to(torch.int8), dim=-1, stable=True)[:, :n]  # (m, n): support first
        valid = torch.arange(n) < k_all[prob][:, None]
        zero = torch.zeros((), dtype=W.dtype)
        w0 = W[idx, b, t]
        w = torch.where(valid, w0, zero)
        cu = torch.where(valid, c[idx, b, t], zero)
        M = G[b[:, :, None], idx[:, :, None], idx[:, None, :]]  # (m, n, n)
        M = torch.where(valid[:, :, None] & valid[:, None, :], M, zero)
        for _ in range(passes):
            on = w != 0
            sgn = torch.sign(w)
            Ma = M * (on[:, :, None] & on[:, None, :]) + torch.diag_embed((~on).to(M.dtype))
            L, info = torch.linalg.cholesky_ex(Ma)
            rhs = torch.where(on, cu - alpha * sgn, zero)
            sol = torch.cholesky_solve(rhs[..., None], L)[..., 0]
            ok = (info == 0) & torch.isfinite(sol).all(-1)
            sol = torch.where(ok[:, None] & on, sol, zero)
            flip = on & (torch.sign(sol) != sgn)
            ratio = torch.where(flip, w / torch.where(flip, w - sol, torch.ones_like(w)), torch.full_like(w, 2.0))
            tau = ratio.amin(-1, keepdim=True).clamp(max=1.0)  # (m, 1)
            new = torch.where(on, w + tau * (sol - w), zero)
            new = torch.where(flip & (ratio <= tau), zero, new)  # the blocking coefficient(s) leave the support
            better = ok & (_objective(M, cu, new, alpha) <= _objective(M, cu, w, alpha))
            w = torch.where(better[:, None], new, w)
            if not bool((better & (tau[:, 0] < 1.0)).any()):
                break  # every accepted step reached its face minimiser
        W[idx, b, t] = torch.where(valid, w, w0)


def _coordinate_descent(
    G: Tensor, c: Tensor, yy: Tensor, alpha: float, W: Tensor, max_iter: int, tol: float
) -> tuple[Tensor, int, bool]:
    """Solve a batch of LASSO problems in place.

    Args:
        G: ``(B, P, P)`` Gram matrices; c: ``(P, B, T)``; yy: ``(B, T)``; W: ``(P, B, T)`` start (modified).

    Returns:
        ``(W, sweeps, converged)``.
    """
    P = c.shape[0]
    if P == 0 or c.numel() == 0:
        return W, 0, True
    Gp = G.permute(2, 1, 0).contiguous()  # Gp[j] = column j of every G: (P, B)
    diag = torch.diagonal(G, dim1=1, dim2=2).T.contiguous()  # (P, B)
    usable = diag > 1e-12 * diag.max().clamp(min=1e-300)  # constant columns keep a zero coefficient
    inv = torch.where(usable, 1.0 / diag.clamp(min=1e-300), torch.zeros_like(diag))
    diag_c, inv_c = diag[:, :, None].contiguous(), inv[:, :, None].contiguous()  # (P, B, 1)
    W[~usable] = 0.0
    g = c - torch.einsum("bij,jbt->ibt", G, W)  # X^T r / N: the negated gradient of the smooth part
    thr = tol * yy + 1e-13 * (1.0 + yy)

    def converged() -> bool:
        return bool((_duality_gap(G, c, yy, W, alpha) <= thr).all())

    all_coords = list(range(P))
    coords, full, phase = all_coords, True, 0
    for sweep in range(1, max_iter + 1):
        phase += 1
        W_start = W.clone()
        for j in coords:
            wj = W[j]
            rho = torch.addcmul(g[j], diag_c[j], wj)  # the correlation of coordinate j with its partial residual
            new = (rho - rho.clamp(-alpha, alpha)) * inv_c[j]  # soft threshold: exactly 0 for |rho| <= alpha
            if torch.equal(new, wj):
                continue
            g.addcmul_(Gp[j][:, :, None], (new - wj)[None], value=-1.0)
            W[j] = new
        d_max = float((W - W_start).abs().max())
        w_max = float(W.abs().max())
        if full:
            if alpha == 0.0:  # least squares: no useful dual, stop on the step size
                if d_max <= tol * w_max:
                    return W, sweep, True
            elif converged():
                return W, sweep, True
            active = [j for j in all_coords if bool((W[j] != 0).any())]
            if alpha > 0.0 and active:
                budget = _POLISH_SWEEPS * len(active) * (P * c.shape[1] * c.shape[2] + _STEP_OVERHEAD)
                _polish(G, c, W, alpha, budget=budget)
                if converged():
                    return W, sweep, True
            g = c - torch.einsum("bij,jbt->ibt", G, W)  # also clears round-off drift
            if active:
                coords, full, phase = active, False, 0
        elif d_max <= tol * w_max or w_max == 0.0 or phase >= _ACTIVE_SWEEPS:
            coords, full = all_coords, True
    return W, max_iter, False


@contextlib.contextmanager
def _one_thread():
    """Run with one intra-op thread: the solver is thousands of tiny ops, for which threads only add
    overhead (and stall badly on a busy machine). Restores the previous setting."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def _solve(
    G: Tensor,
    c: Tensor,
    yy: Tensor,
    alpha: float,
    W0: Tensor | None,
    max_iter: int,
    tol: float,
    V0: Tensor | None = None,
    dalpha: float = 0.0,
    gr: Grams | None = None,
) -> tuple[Tensor, Tensor]:
    """Batched solve: ``G (B, P, P)``, ``c (B, P, T)``, ``yy (B, T)``, ``W0 (B, P, T)`` -> ``W (B, P, T)``.

    Active-set Newton steps first (:func:`torchrig.controller.lasso_newton.path_step`: exact, 1-3 Cholesky solves per
    problem from a warm start, the alpha step split where they reach no fixed point); the problems they leave
    (a singular support, or a duality gap above the tolerance) are finished by coordinate descent, target
    column by column. Also returns each solution's face direction ``(B, P, T)`` (0 where coordinate descent
    finished); ``V0`` is that of ``W0``, found at ``alpha + dalpha`` (a path step), ``gr`` the blocks'
    matrices (:class:`torchrig.controller.lasso_newton.Grams`, built here if None).
    """
    B, P, T = c.shape
    W = c.new_zeros(c.shape) if W0 is None else W0.to(c).clone()
    with _one_thread():
        need = torch.ones(B, T, dtype=torch.bool)
        V = torch.zeros_like(W)
        if alpha > 0.0 and P and T:
            gr = Grams.of(G) if gr is None else gr
            cm = c.transpose(1, 2).reshape(B * T, P)  # one row per problem (b, t)
            Wm = W.transpose(1, 2).reshape(B * T, P)
            blk = torch.arange(B).repeat_interleave(T)
            if V0 is None or dalpha <= 0.0:
                Vm0 = None if V0 is None else V0.transpose(1, 2).reshape(B * T, P)
                done, Vm = newton_rows(gr, cm, blk, alpha, Wm, Vm0, dalpha)
            else:
                done, Vm = path_step(gr, cm, blk, alpha + dalpha, alpha, Wm, V0.transpose(1, 2).reshape(B * T, P))
            thr = tol * yy + 1e-13 * (1.0 + yy)
            Wb = Wm.view(B, T, P)
            need = ~(done.view(B, T) & (duality_gap(G, cm.view(B, T, P), yy, Wb, alpha) <= thr))
            W = Wb.transpose(1, 2).contiguous()
            V = (Vm.view(B, T, P) * ~need[:, :, None]).transpose(1, 2).contiguous()
        cols = torch.nonzero(need.any(0))[:, 0]
        ok = True
        if cols.numel():
            cp = c[:, :, cols].permute(1, 0, 2).contiguous()
            Wp = W[:, :, cols].permute(1, 0, 2).contiguous()
            Wp, _, ok = _coordinate_descent(G, cp, yy[:, cols], alpha, Wp, max_iter, tol)
            W[:, :, cols] = Wp.permute(1, 0, 2)
            V[:, :, cols] *= ~need[:, None, cols]
    if not ok:
        warnings.warn(
            f"lasso: coordinate descent did not reach the duality gap tol={tol} in max_iter={max_iter} sweeps "
            f"(alpha={alpha:.3g}); increase max_iter or tol",
            LassoConvergenceWarning,
            stacklevel=3,
        )
    return W, V


def _solve_cold(G: Tensor, c: Tensor, yy: Tensor, alpha: float, max_iter: int, tol: float) -> Tensor:
    """:func:`_solve` from zero, through a short warm-started path ``alpha_max -> alpha`` (halving steps),
    where the Newton steps start close to each solution. Shapes as in :func:`_solve`."""
    a_max = alpha_max(c)
    if not (alpha > 0.0 and a_max > 2.0 * alpha):
        return _solve(G, c, yy, alpha, None, max_iter, tol)[0]
    steps = min(40, math.ceil(math.log2(a_max / alpha)))
    path = torch.logspace(math.log10(a_max), math.log10(alpha), steps + 1, dtype=torch.float64).tolist()
    gr = Grams.of(G)
    W, V = None, None
    for prev, a in zip(path[:-1], path[1:], strict=True):
        W, V = _solve(G, c, yy, a, W, max_iter, tol if a == path[-1] else max(tol, 1e-4), V, prev - a, gr)
    return W


def _check_solver_args(alpha: float, max_iter: int, tol: float) -> None:
    if not (isinstance(alpha, (int, float)) and math.isfinite(alpha) and alpha >= 0):
        raise InputError(f"lasso: alpha must be a finite number >= 0, got {alpha!r}")
    if int(max_iter) < 1:
        raise InputError(f"lasso: max_iter must be >= 1, got {max_iter}")
    if not tol > 0:
        raise InputError(f"lasso: tol must be > 0, got {tol}")


def lasso(
    X: Tensor,
    Y: Tensor,
    alpha: float,
    *,
    fit_intercept: bool = _D.fit_intercept,
    max_iter: int = _D.max_iter,
    tol: float = _D.tol,
    coef_init: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """L1-penalised least squares, one problem per column of ``Y`` (sklearn ``Lasso`` objective).

    Args:
        X: ``(N, P)`` design matrix; Y: ``(N, T)`` targets.
        alpha: penalty (>= 0) in the units of ``X`` and ``Y``.
        fit_intercept: center ``X``/``Y`` and fit an intercept (else the intercept is 0).
        max_iter: maximum number of coordinate sweeps.
        tol: stop when every target's duality gap is ``<= tol * |yc|^2 / N``.
        coef_init: ``(T, P)`` warm start.

    Returns:
        ``coef (T, P)`` (exact zeros where not selected) and ``intercept (T,)``, in ``X``'s dtype.
    """
    _check_xy(X, Y)
    _check_solver_args(alpha, max_iter, tol)
    N, P = X.shape
    T = Y.shape[1]
    if coef_init is not None and tuple(coef_init.shape) != (T, P):
        raise InputError(f"lasso: coef_init must have shape ({T}, {P}), got {tuple(coef_init.shape)}")
    G, c, yy, x_mean, y_mean = gram(X, Y, fit_intercept)
    if coef_init is None:
        W = _solve_cold(G[None], c[None], yy[None], float(alpha), int(max_iter), float(tol))[0]  # (P, T)
    else:
        W0 = coef_init.double().T[None]
        W = _solve(G[None], c[None], yy[None], float(alpha), W0, int(max_iter), float(tol))[0][0]
    intercept = y_mean - x_mean @ W
    return W.T.to(X.dtype).contiguous(), intercept.to(X.dtype)


@dataclass
class LassoCVResult:
    """Outcome of :func:`lasso_cv`.

    Attributes:
        alpha: the selected penalty (one of ``alphas``), or ``(T,)`` one per target (``per_target``).
        index: its position in ``alphas`` (an int, or ``(T,)`` long).
        alphas: ``(A,)`` the path, decreasing (as far as it was evaluated: see ``patience``).
        mse: ``(K, A, T)`` held-out mean squared error per fold, alpha and target (``inf`` where a
            target had left the path early, see ``patience``).
        coef: ``(T, P)``, intercept: ``(T,)``: the fit on all data at the selected alpha(s).
    """

    alpha: float | Tensor
    index: int | Tensor
    alphas: Tensor
    mse: Tensor
    coef: Tensor
    intercept: Tensor


def _select(mse: Tensor, rule: str) -> int:
    """Index into a decreasing path from per-fold errors ``(K, A)``: least mean, or the 1-SE rule."""
    mean = mse.mean(0)
    best = int(torch.argmin(mean))
    if rule == "1se":
        se = mse[:, best].std() / math.sqrt(mse.shape[0])
        best = int(torch.nonzero(mean <= mean[best] + se)[0, 0])  # alphas decrease: the first is the largest
    return best


def lasso_cv(
    X: Tensor,
    Y: Tensor,
    *,
    n_alphas: int = _D.n_alphas,
    alpha_min_ratio: float = _D.alpha_min_ratio,
    alphas: Tensor | None = None,
    folds: int = _D.cv_folds,
    rule: str = _D.cv_rule,
    per_target: bool = _D.cv_per_target,
    patience: int | None = _D.cv_patience,
    seed: int = _D.cv_seed,
    fit_intercept: bool = _D.fit_intercept,
    max_iter: int = _D.max_iter,
    tol: float = _D.tol,
) -> LassoCVResult:
    """K-fold cross-validated LASSO over a log-spaced ``alpha`` path with warm starts.

    The path runs from ``alpha_max`` (all coefficients zero on the full data) down to
    ``alpha_min_ratio * alpha_max`` in ``n_alphas`` log-spaced steps (or is given as ``alphas``).
    Folds are contiguous blocks of a permutation drawn from ``torch.Generator().manual_seed(seed)``
    (deterministic; training sets are often ordered by joint, so unshuffled folds would be wrong).
    All folds are solved together, warm-started from the previous alpha. The CV error of an alpha
    is the held-out MSE, per fold; it is averaged over the targets (one shared alpha) or, with
    ``per_target``, kept per target (one alpha each: targets differ in noise). ``rule="min"`` picks
    the alpha with the least mean error over folds; ``rule="1se"`` the largest alpha whose mean error
    is within one standard error (fold std / sqrt(K)) of that minimum (sparser). The path stops
    early once ``patience`` consecutive alphas brought no new minimum of the mean error (for every
    target, with ``per_target``): small alphas give dense, slow solves that CV rarely picks
    (``patience=None`` runs the whole path). The returned fit uses all the data: it is solved along
    the same path as the folds (one more block of the batch) and read off at each target's alpha.

    Args:
        X: ``(N, P)``, Y: ``(N, T)``; other arguments as in :func:`lasso`.
    """
    _check_xy(X, Y)
    _check_solver_args(1.0, max_iter, tol)
    if rule not in ("min", "1se"):
        raise InputError(f'lasso_cv: rule must be "min" or "1se", got {rule!r}')
    N, P = X.shape
    T = Y.shape[1]
    if N < 2:
        raise InputError(f"lasso_cv: need at least 2 samples, got {N}")
    if int(folds) < 2:
        raise InputError(f"lasso_cv: folds must be >= 2, got {folds}")
    K = min(int(folds), N)
    with _one_thread():
        G_all, c_all, yy_all, xm_all, ym_all = gram(X, Y, fit_intercept)
        if alphas is None:
            a_max = alpha_max(c_all)
            if a_max == 0.0:  # nothing to explain (no targets, or constant ones): all coefficients are zero
                z = torch.zeros(T, dtype=torch.long) if per_target else 0
                return LassoCVResult(
                    z * 0.0 if per_target else 0.0, z, torch.zeros(1, dtype=torch.float64),
                    torch.zeros(K, 1, T, dtype=torch.float64), X.new_zeros(T, P), ym_all.to(X.dtype),
                )  # fmt: skip
            lo, hi = math.log10(a_max * alpha_min_ratio), math.log10(a_max)
            alphas = torch.logspace(hi, lo, int(n_alphas), dtype=torch.float64)
        else:
            alphas = torch.as_tensor(alphas, dtype=torch.float64).flatten().sort(descending=True).values
            if alphas.numel() == 0 or bool((alphas < 0).any()):
                raise InputError(f"lasso_cv: alphas must be a non-empty list of values >= 0, got {alphas.tolist()}")
        perm = torch.randperm(N, generator=torch.Generator().manual_seed(int(seed)))
        val_sets = list(torch.tensor_split(perm, K))
        stats = []
        for k in range(K):
            train = torch.cat(val_sets[:k] + val_sets[k + 1 :])
            stats.append(gram(X[train], Y[train], fit_intercept))
        # block k < K: fold k's training set; block K: all the data (its path gives the final fit)
        G = torch.stack([st[0] for st in stats] + [G_all])
        c = torch.stack([st[1] for st in stats] + [c_all])
        yy = torch.stack([st[2] for st in stats] + [yy_all])
        Xv = [X.double()[idx] - stats[k][3] for k, idx in enumerate(val_sets)]  # centered as fold k's fit
        Yv = [Y.double()[idx] - stats[k][4] for k, idx in enumerate(val_sets)]
        A = alphas.numel()
        mse = torch.full((K, A, T), math.inf, dtype=torch.float64)
        path = torch.zeros(A, P, T, dtype=torch.float64)  # the all-data solution at every alpha (live targets)
        W = torch.zeros(K + 1, P, T, dtype=torch.float64)
        V = torch.zeros_like(W)  # each solution's face direction: W + (alpha_prev - alpha) V predicts the next
        prev = float(alphas[0])
        gr = Grams.of(G)
        live = torch.arange(T)  # targets still on the path (all of them unless per_target)
        best = torch.full((T if per_target else 1,), math.inf, dtype=torch.float64)
        since = torch.zeros_like(best, dtype=torch.long)  # alphas since the last new minimum
        for a, alpha in enumerate(alphas.tolist()):
            sel = slice(None) if live.numel() == T else live
            Wp, Vp = W[:, :, sel], V[:, :, sel]
            Wl, Vl = _solve(G, c[:, :, sel], yy[:, sel], alpha, Wp, max_iter, tol, Vp, prev - alpha, gr)
            W[:, :, live], V[:, :, live], prev = Wl, Vl, alpha
            path[a][:, live] = Wl[K]
            for k in range(K):
                res = Yv[k][:, live] - Xv[k] @ Wl[k]
                mse[k, a, live] = (res**2).mean(0)
            err = mse[:, a].mean(0) if per_target else mse[:, a].mean().reshape(1)
            improved = err < best * (1.0 - _CV_IMPROVEMENT)
            best = torch.where(improved, err, best)
            since = torch.where(improved, torch.zeros_like(since), since + 1)
            if patience is not None:
                if bool((since >= int(patience)).all()):
                    alphas, mse, path = alphas[: a + 1], mse[:, : a + 1], path[: a + 1]
                    break
                if per_target:
                    live = torch.nonzero(since < int(patience))[:, 0]
        if per_target:
            index = torch.tensor([_select(mse[:, :, t], rule) for t in range(T)], dtype=torch.long)
        else:
            index = torch.full((T,), _select(mse.mean(-1), rule), dtype=torch.long)
        # the fit on all data at each target's alpha: read from the path (a target leaves the path only
        # after its chosen alpha, so that solution is there)
        coef = path[index, :, torch.arange(T)].T if T else torch.zeros(P, 0, dtype=torch.float64)  # (P, T)
        intercept = ym_all - xm_all @ coef
    if per_target:
        alpha, index_out = alphas[index], index
    else:
        index_out = int(index[0]) if T else 0
        alpha = float(alphas[index_out])
    return LassoCVResult(alpha, index_out, alphas, mse, coef.T.contiguous().to(X.dtype), intercept.to(X.dtype))
