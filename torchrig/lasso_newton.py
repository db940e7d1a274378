"""Exact LASSO solves by a primal-dual active-set (semismooth Newton) method, batched over problems.

Problem ``b`` (one Gram matrix per block, shared by all its targets): minimise over ``w (P,)``::

    w^T G w / 2 - c^T w + alpha |w|_1            (the normalised sklearn objective less |y|^2 / 2N)

Optimality (KKT) with ``g = c - G w``: ``g_j = alpha sign(w_j)`` where ``w_j != 0`` and ``|g_j| <= alpha``
where ``w_j = 0``. Equivalently ``w = soft(w + g / d, alpha / d)`` with ``d = diag(G)`` (the fixed point
of coordinate descent). One Newton step (Ito and Kunisch 2008, "PDAS"): from the current ``w`` take

    z = d w + g,   A = {j : |z_j| > alpha},   s = sign(z_A),   solve G_AA w_A = c_A - alpha s,   w_I = 0

and stop when ``A`` and ``s`` repeat; a repeated ``(A, s)`` satisfies the KKT conditions exactly (up to
round-off), so the solution has exact zeros and needs no tolerance. Warm-started along a
regularisation path it takes 1-3 steps per alpha, each one batched Cholesky solve per problem on its
support (problems packed by support size). It is not globally convergent: problems that have not
reached a fixed point after ``steps`` are handed back (the caller finishes them by coordinate
descent, :mod:`torchrig.lasso`).

Layout here: ``G (B, P, P)``, ``c``/``W`` ``(B, T, P)`` (problem-major: row ``(b, t)`` is one problem).
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["newton_solve", "duality_gap", "padded_gram"]

_MAX_ELEMENTS = 1 << 21  # matrix elements per packed Cholesky batch


def duality_gap(G: Tensor, c: Tensor, yy: Tensor, W: Tensor, alpha: float) -> Tensor:
    """scikit-learn's duality gap ``(B, T)`` of the normalised objective; ``c``/``W`` ``(B, T, P)``, ``yy (B, T)``."""
    g = c - W @ G  # X^T r / N (G symmetric)
    wc = (W * c).sum(-1)
    r2 = (yy - 2.0 * wc + (W * (c - g)).sum(-1)).clamp(min=0.0)  # |r|^2 / N
    ry = yy - wc  # r^T y / N
    dual = g.abs().amax(-1) if g.shape[-1] else torch.zeros_like(yy)
    const = torch.where(dual > alpha, alpha / dual.clamp(min=1e-300), torch.ones_like(dual))
    return 0.5 * r2 * (1.0 + const * const) + alpha * W.abs().sum(-1) - const * ry


def padded_gram(G: Tensor) -> Tensor:
    """``(B, 2P, 2P)``: ``G (B, P, P)`` with an identity block appended (the padding of packed supports)."""
    B, P, _ = G.shape
    Ge = torch.zeros(B, 2 * P, 2 * P, dtype=G.dtype)
    Ge[:, :P, :P] = G
    Ge[:, P:, P:] = torch.eye(P, dtype=G.dtype)
    return Ge


def _solve_on_supports(Ge: Tensor, rhs: Tensor, act: Tensor, prob: Tensor, T: int) -> tuple[Tensor, Tensor]:
    """Solve ``G_AA x = rhs_A`` for each problem in ``prob`` (flat ``b * T + t``) on its support ``act``.

    ``Ge (B, 2P, 2P)`` (:func:`padded_gram`), ``rhs (m, P, R)`` (``R`` right-hand sides), ``act (m, P)`` (rows
    of ``prob``). Returns ``x (m, P, R)`` (zero off the support) and ``ok (m,)`` (the factorisation
    succeeded and ``x`` is finite).
    """
    m, P = act.shape
    R = rhs.shape[-1]
    x = torch.zeros_like(rhs)
    ok = torch.ones(m, dtype=torch.bool)
    k = act.sum(-1)
    order = torch.argsort(k, stable=True)
    ks = k[order].tolist()
    Gf = Ge.reshape(-1)
    i = 0
    while i < m:
        if ks[i] == 0:
            i += 1
            continue
        end = i + 1  # a chunk of problems of similar support size, padded to its largest
        while end < m and (end - i + 1) * ks[end] ** 2 <= _MAX_ELEMENTS and ks[end] <= 1.25 * ks[i] + 4:
            end += 1
        n = ks[end - 1]
        rows = order[i:end]
        i = end
        idx = torch.argsort((~act[rows]).to(torch.int8), dim=-1, stable=True)[:, :n]  # (r, n): support first
        slot = torch.arange(n)
        idx = torch.where(slot < k[rows][:, None], idx, P + slot)  # padding slot i -> unit pivot P + i
        off = (prob[rows] // T)[:, None] * (4 * P * P) + idx * (2 * P)  # (r, n) row offsets into Ge
        M = torch.take(Gf, off[:, :, None] + idx[:, None, :])  # (r, n, n) = G_AA, identity-padded
        b = rhs[rows].gather(1, idx.clamp(max=P - 1)[:, :, None].expand(-1, -1, R))  # (r, n, R)
        b = b * (slot < k[rows][:, None])[:, :, None]
        L, info = torch.linalg.cholesky_ex(M)
        sol = torch.linalg.solve_triangular(L.mT, torch.linalg.solve_triangular(L, b, upper=False), upper=True)
        good = (info == 0) & torch.isfinite(sol).flatten(1).all(-1)
        xr = torch.zeros(len(rows), P + n, R, dtype=rhs.dtype)
        xr.scatter_(1, idx[:, :, None].expand(-1, -1, R), sol * good[:, None, None])
        x[rows] = xr[:, :P]
        ok[rows] = good
    return x, ok


def newton_solve(
    G: Tensor,
    c: Tensor,
    alpha: float,
    W: Tensor,
    V: Tensor | None = None,
    dalpha: float = 0.0,
    steps: int = 12,
    Ge: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Active-set Newton steps for every problem, from ``W`` (modified in place).

    ``G (B, P, P)``, ``c``/``W`` ``(B, T, P)`` float64, ``alpha > 0``. With ``V`` (the ``direction`` returned
    for the previous solution ``W``, at ``alpha + dalpha``) the start is ``W + dalpha V``: the previous
    solution moved along its face, which is this alpha's solution unless the path crossed a kink (then
    the steps start from it; a zero ``V`` row with a nonzero ``W`` row means no known face).

    Returns ``done (B, T)``: the problems whose active set and signs repeated at a face solution (an
    exact KKT point); the others keep their starting rows of ``W`` (the method is not monotone); and
    ``direction (B, T, P)``: ``G_AA^{-1} s_A`` on the final face of each done problem (0 elsewhere),
    so that ``W + (alpha - alpha') direction`` is the solution at ``alpha'`` while the face holds.
    """
    B, T, P = c.shape
    Ge = padded_gram(G) if Ge is None else Ge
    W0 = W.clone()
    d = torch.diagonal(G, dim1=1, dim2=2)  # (B, P)
    usable = (d > 1e-12 * d.amax(-1, keepdim=True).clamp(min=1e-300))[:, None, :]  # constant columns stay 0
    failed = torch.zeros(B, T, dtype=torch.bool)
    # solved: W's row solves the face system of (prev_act, prev_sgn) at this alpha
    if V is None:
        solved = torch.zeros(B, T, dtype=torch.bool)
        prev_act = torch.zeros(B, T, P, dtype=torch.bool)
        prev_sgn = torch.zeros(B, T, P, dtype=W.dtype)
        V = torch.zeros_like(W)
    else:
        prev_act, prev_sgn = W != 0, torch.sign(W)
        solved = ~prev_act.any(-1) | (V != 0).any(-1)
        W += dalpha * V
        V = V.clone()
    Wf, Vf, cf = W.view(B * T, P), V.view(B * T, P), c.reshape(B * T, P)
    z = W * d[:, None, :] + (c - W @ G)  # d w + g: the coordinate-descent fixed point argument, scaled
    zf = z.view(B * T, P)
    todo = torch.zeros(0, dtype=torch.long)  # the rows solved in the previous step
    for step in range(steps + 1):
        if step:  # only the rows solved in the last step changed
            for blk in range(B):
                rows = todo[(todo // T) == blk]
                if rows.numel():
                    zf[rows] = Wf[rows] * d[blk] + (cf[rows] - Wf[rows] @ G[blk])
        act = (z.abs() > alpha) & usable
        sgn = torch.where(act, torch.sign(z), torch.zeros((), dtype=z.dtype))
        same = (act == prev_act).all(-1) & (sgn == prev_sgn).all(-1)
        done = solved & same  # (A, s) repeated at a face solution: the KKT conditions hold
        todo = torch.nonzero((~done & ~failed).reshape(-1))[:, 0]
        if todo.numel() == 0 or step == steps:
            break
        a, s = act.reshape(B * T, P)[todo], sgn.reshape(B * T, P)[todo]
        x, ok = _solve_on_supports(Ge, torch.stack([cf[todo], s], -1), a, todo, T)  # u = G^-1 c, v = G^-1 s
        Vf[todo] = x[..., 1]
        Wf[todo] = x[..., 0] - alpha * x[..., 1]
        prev_act.view(B * T, P)[todo] = a
        prev_sgn.view(B * T, P)[todo] = s
        solved.view(-1)[todo] = ok
        failed.view(-1)[todo[~ok]] = True
    keep = ~done
    W[keep] = W0[keep]
    V[keep] = 0.0
    return done, V
