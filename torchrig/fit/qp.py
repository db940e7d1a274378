"""Batched exact solver of the per-vertex weights problem: a small convex QP on the simplex.

For every vertex ``i`` (all at once, batched):

    minimise  w^T A_i w - 2 b_i^T w   subject to  w >= 0,  sum(w) = 1,  w_c = 0 where not mask_ic,

with ``A_i (C, C)`` symmetric positive semi-definite (``C`` small, e.g. 8). This is the closed-form
weights step of skinning decomposition (Le & Deng 2012/2014 solve the same per-vertex QP); the
softmax-logit optimisers of :mod:`torchrig.fit.ssds` stand in for it when asked to.

Method: primal active set (Nocedal & Wright, Algorithm 16.3) from a feasible warm start. Each
iteration solves, per vertex, the equality-constrained problem on the free set ``F``

    [A_FF  1] [ w_F]   [b_F]
    [1^T   0] [-nu ] = [ 1 ]      (stationarity A w - b = nu 1 on F, partition of unity),

then either steps towards it until a weight hits zero (that weight leaves ``F``) or, when the
solution is feasible, checks the bound multipliers ``lambda_c = (A w - b)_c - nu`` of the fixed
weights and frees the most negative one. It stops when no multiplier is negative: the KKT
conditions hold and ``w`` is the exact optimum (up to the tiny ridge that makes singular
``A_i`` — bones moving alike over the training poses — strictly convex).
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchrig.errors import InputError

__all__ = ["simplex_qp"]


def simplex_qp(
    A: Tensor,
    b: Tensor,
    mask: Tensor,
    w0: Tensor | None = None,
    max_iter: int | None = None,
    ridge: float = 1e-10,
) -> Tensor:
    """Exact per-row minimiser of ``w^T A w - 2 b^T w`` over the simplex restricted to ``mask``.

    Args:
        A: ``(V, C, C)`` symmetric PSD (float64 recommended).
        b: ``(V, C)``.
        mask: ``(V, C)`` bool, the slots that may be non-zero (each row needs one).
        w0: ``(V, C)`` feasible warm start (non-negative, zero outside ``mask``, any positive
            sum: rows are renormalised; an all-zero row starts uniform over its mask).
        max_iter: active-set iterations (default ``4 C + 10``; rows stop when optimal).
        ridge: relative ridge ``ridge * mean(diag A_i)`` added to ``A_i``.

    Returns:
        ``w (V, C)``: non-negative, rows summing to 1, exactly zero outside ``mask``.
    """
    V, C = b.shape
    if A.shape != (V, C, C) or mask.shape != (V, C):
        raise InputError(
            f"simplex_qp: expected A (V, C, C), b (V, C), mask (V, C) with V={V}, C={C}; got "
            f"{tuple(A.shape)}, {tuple(b.shape)}, {tuple(mask.shape)}"
        )
    if not bool(mask.any(1).all()):
        raise InputError("simplex_qp: every row needs at least one admissible slot")
    dt, dev = A.dtype, A.device
    max_iter = 4 * C + 10 if max_iter is None else int(max_iter)
    mf = mask.to(dt)
    eye = torch.eye(C, dtype=dt, device=dev)
    diag = torch.diagonal(A, dim1=1, dim2=2)
    scale = ((diag * mf).sum(1) / mf.sum(1)).clamp(min=torch.finfo(dt).tiny)  # (V,)
    Ar = A + (ridge * scale)[:, None, None] * eye
    tol = 1e-12 * scale  # multiplier tolerance, relative to the row's scale

    # feasible warm start
    if w0 is None:
        w = mf.clone()
    else:
        w = torch.where(mask, w0.to(dt).clamp(min=0), torch.zeros_like(mf))
        w = torch.where(w.sum(1, keepdim=True) > 0, w, mf)
    w = w / w.sum(1, keepdim=True)
    free = w > 0
    act = torch.arange(V, device=dev)  # rows not yet optimal; each iteration works on these only
    ones = torch.ones(V, 1, dtype=dt, device=dev)
    for _ in range(max_iter):
        if act.numel() == 0:
            break
        n = act.numel()
        Aa, ba, ma, wa, fa = Ar[act], b[act], mask[act], w[act], free[act]
        ff = fa.to(dt)
        # KKT matrix: A on F x F, identity on fixed slots (w_c = 0), border of ones on F
        K = torch.zeros(n, C + 1, C + 1, dtype=dt, device=dev)
        K[:, :C, :C] = Aa * (ff[:, :, None] * ff[:, None, :]) + eye * (1.0 - ff)[:, None, :]
        K[:, :C, C] = ff
        K[:, C, :C] = ff
        sol = torch.linalg.solve(K, torch.cat([ba * ff, ones[:n]], dim=1))
        ws, nu = sol[:, :C] * ff, -sol[:, C]
        # 1. infeasible EQP solution: step towards it, drop the blocking weight
        neg = fa & (ws < 0)
        has_neg = neg.any(1)
        ratio = torch.where(neg, wa / (wa - ws).clamp(min=torch.finfo(dt).tiny), torch.full_like(wa, float("inf")))
        alpha, block = ratio.min(1)
        w_new = torch.where(has_neg[:, None], wa + alpha.clamp(0.0, 1.0)[:, None] * (ws - wa), ws).clamp(min=0)
        # 2. feasible: the bound multipliers of the fixed admissible slots decide
        lam = torch.einsum("vcd,vd->vc", A[act], ws) - ba - nu[:, None]
        lam = torch.where(ma & ~fa, lam, torch.full_like(lam, float("inf")))
        lmin, enter = lam.min(1)
        optimal = ~has_neg & (lmin >= -tol[act])
        grow = ~has_neg & ~optimal
        r = torch.arange(n, device=dev)
        w_new[r[has_neg], block[has_neg]] = 0.0
        fa = fa.clone()
        fa[r[has_neg], block[has_neg]] = False
        fa[r[grow], enter[grow]] = True
        w[act] = w_new
        free[act] = fa
        act = act[~optimal]
    w = torch.where(mask, w.clamp(min=0), torch.zeros_like(w))
    return w / w.sum(1, keepdim=True)
