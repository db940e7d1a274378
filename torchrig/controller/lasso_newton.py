"""Exact LASSO solves by a primal-dual active-set (semismooth Newton) method, batched over problems.

Problem ``i`` (one Gram matrix per block ``b = blk[i]``, shared by all the block's targets): minimise over
``w (P,)``::

    w^T G w / 2 - c^T w + alpha |w|_1            (the normalised sklearn objective less |y|^2 / 2N)

Optimality (KKT) with ``g = c - G w``: ``g_j = alpha sign(w_j)`` where ``w_j != 0`` and ``|g_j| <= alpha``
where ``w_j = 0``. Equivalently ``w = soft(w + g / d, alpha / d)`` with ``d = diag(G)`` (the fixed point
of coordinate descent). One Newton step (Ito and Kunisch 2008, "PDAS"): from the current ``w`` take

    z = d w + g,   A = {j : |z_j| > alpha},   s = sign(z_A),   solve G_AA w_A = c_A - alpha s,   w_I = 0

and stop when ``A`` and ``s`` repeat; a repeated ``(A, s)`` satisfies the KKT conditions exactly (up to
round-off), so the solution has exact zeros and needs no tolerance. It is not globally convergent: on a
regularisation path :func:`path_step` splits an alpha step whose Newton steps do not reach a fixed point
(many kinks of the path between the two alphas, common on ill-conditioned ``G``) into two geometric half
steps, recursively, so each piece starts close to its solution; what is still left is handed back (the
caller finishes it by coordinate descent, :mod:`torchrig.controller.lasso`).

The face systems ``G_AA x = r_A`` (:func:`solve_faces`) are solved in the cheaper of two ways, problems
packed by size into batched Cholesky factorisations: directly on the support (``k = |A|`` unknowns), or,
for large supports, on the inactive set ``I`` (``P - k`` unknowns) through the block's inverse
``H = G^{-1}`` (shared by all targets): with ``r`` zero on ``I``, ``x = H (r + mu)`` where
``H_II mu_I = -(H r)_I`` (the Schur complement identity ``(G_AA)^{-1} = H_AA - H_AI H_II^{-1} H_IA``).
Late on a path most features are active, so the second is the cheap one.

Layout: ``G (B, P, P)``; problems are rows: ``c``/``W`` ``(n, P)`` with ``blk (n,)`` their blocks
(:func:`newton_solve` keeps the ``(B, T, P)`` layout, problem ``(b, t)`` is row ``b * T + t``).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["Grams", "duality_gap", "homotopy", "newton_rows", "newton_solve", "padded_gram", "path_step", "solve_faces"]

_MAX_ELEMENTS = 1 << 21  # matrix elements per packed Cholesky batch
_GROW, _PAD = 1.5, 8  # a packed batch takes sizes up to _GROW * (its smallest) + _PAD
_INVERSE_COND = 1e10  # the inactive-set (Schur) solves are used where cond(G) is below this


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
    """``(B, P + 1, P + 1)``: ``G (B, P, P)`` with a zero row and column appended (where packed sets pad)."""
    B, P, _ = G.shape
    Gp = G.new_zeros(B, P + 1, P + 1)
    Gp[:, :P, :P] = G
    return Gp


@dataclass
class Grams:
    """The per-block matrices the solves use: ``G (B, P, P)``, ``d (B, P)`` its diagonal, ``usable (B, P)``
    (non-constant columns), ``Ge`` (:func:`padded_gram`), ``H (B, P, P)`` the inverses (zero where a block
    is too ill-conditioned: ``inverse (B,)`` False there), ``He`` their padded form."""

    G: Tensor
    d: Tensor
    usable: Tensor
    Ge: Tensor
    H: Tensor
    inverse: Tensor
    He: Tensor

    @classmethod
    def of(cls, G: Tensor) -> Grams:
        """Build from ``G (B, P, P)`` float64 (one Cholesky factorisation and inverse per block)."""
        B, P, _ = G.shape
        d = torch.diagonal(G, dim1=1, dim2=2)
        usable = d > 1e-12 * d.amax(-1, keepdim=True).clamp(min=1e-300)  # constant columns stay 0
        inverse = torch.zeros(B, dtype=torch.bool)
        H = torch.zeros_like(G)
        if P:
            L, info = torch.linalg.cholesky_ex(G)
            eye = torch.eye(P, dtype=G.dtype)
            Hc = torch.cholesky_inverse(torch.where((info == 0)[:, None, None], L, eye))  # (no error where singular)
            ev = torch.linalg.eigvalsh(G)  # (B, P): the condition number decides whether H is accurate enough
            inverse = (info == 0) & (ev[:, 0] * _INVERSE_COND > ev[:, -1]) & torch.isfinite(Hc).flatten(1).all(-1)
            H = torch.where(inverse[:, None, None], Hc, H)
        return cls(G, d, usable, padded_gram(G), H, inverse, padded_gram(H))


def _times(M: Tensor, X: Tensor, blk: Tensor) -> Tensor:
    """``X[i] @ M[blk[i]]`` for rows ``X (n, P)`` (``M (B, P, P)`` symmetric), one GEMM per block."""
    out = torch.empty_like(X)
    if blk.numel() > 1 and not bool((blk[1:] >= blk[:-1]).all()):
        for b in torch.unique(blk).tolist():
            rows = torch.nonzero(blk == b)[:, 0]
            out[rows] = X[rows] @ M[b]
        return out
    i = 0  # rows sorted by block (as the solvers keep them): contiguous slices
    for b, n in enumerate(torch.bincount(blk, minlength=M.shape[0]).tolist()):
        if n:
            torch.matmul(X[i : i + n], M[b], out=out[i : i + n])
        i += n
    return out


def _packed_solve(Mp: Tensor, rhs: Tensor, sets: Tensor, blk: Tensor) -> tuple[Tensor, Tensor]:
    """Solve ``M_SS x_S = rhs_S`` per row on its set ``sets (n, P)``; ``M = Mp[blk, :P, :P]``.

    ``Mp (B, P + 1, P + 1)`` (:func:`padded_gram`: a zero row and column appended), ``rhs (n, P, R)``. Problems
    are packed by set size into batched Cholesky factorisations, padded with unit pivots. Returns
    ``x (n, P, R)`` (zero off the set) and ``ok (n,)`` (factorised, finite).
    """
    n, P = sets.shape
    R = rhs.shape[-1]
    Q = P + 1
    xq = rhs.new_zeros(n, Q, R)  # row P: where the padding slots write (dropped)
    rq = torch.cat([rhs, rhs.new_zeros(n, 1, R)], 1)  # (n, Q, R): a zero right-hand side for the padding
    ok = torch.ones(n, dtype=torch.bool)
    k = sets.sum(-1)
    order = torch.argsort(k, stable=True)
    ks = k[order].tolist()
    first = torch.argsort((~sets).to(torch.int8), dim=-1, stable=True)  # (n, P): each row's set first
    Mf = Mp.reshape(-1)
    i = 0
    while i < n:
        if ks[i] == 0:
            i += 1
            continue
        # a chunk of problems of similar size (at most _GROW ks[i] + _PAD), padded to its largest
        end = bisect.bisect_right(ks, _GROW * ks[i] + _PAD, i + 1)
        end = max(i + 1, min(end, i + _MAX_ELEMENTS // ks[end - 1] ** 2))
        m = ks[end - 1]
        rows = order[i:end]
        i = end
        inside = torch.arange(m) < k[rows][:, None]
        idx = torch.where(inside, first[rows, :m], P)  # (r, m): the set; padding slots -> the zero row/column P
        off = blk[rows][:, None] * (Q * Q) + idx * Q  # (r, m) row offsets into Mp
        M = torch.take(Mf, off[:, :, None] + idx[:, None, :])  # (r, m, m) = M_SS, zero-padded
        M.diagonal(dim1=1, dim2=2).add_((~inside).to(M.dtype))  # unit pivots on the padding
        b = rq[rows[:, None], idx]  # (r, m, R)
        L, info = torch.linalg.cholesky_ex(M)
        sol = torch.linalg.solve_triangular(L.mT, torch.linalg.solve_triangular(L, b, upper=False), upper=True)
        good = (info == 0) & torch.isfinite(sol).flatten(1).all(-1)
        xq[rows[:, None], idx] = sol * good[:, None, None]
        ok[rows] = good
    return xq[:, :P], ok


def solve_faces(gr: Grams, rhs: Tensor, act: Tensor, blk: Tensor) -> tuple[Tensor, Tensor]:
    """Solve ``G_AA x_A = rhs_A``, ``x_I = 0`` per row on its support ``act (n, P)``; ``rhs (n, P, R)``.

    Small supports directly, large ones (more active than inactive features, where the block has an accurate
    inverse) on the inactive set through ``H = G^{-1}`` (module docstring). Returns ``x (n, P, R)``, ``ok (n,)``.
    """
    n, P = act.shape
    k = act.sum(-1)
    schur = gr.inverse[blk] & (2 * k > P)
    x = torch.zeros_like(rhs)
    ok = torch.ones(n, dtype=torch.bool)
    direct = torch.nonzero(~schur)[:, 0]
    if direct.numel():
        x[direct], ok[direct] = _packed_solve(gr.Ge, rhs[direct], act[direct], blk[direct])
    rows = torch.nonzero(schur)[:, 0]
    if rows.numel():
        a, bl = act[rows], blk[rows]
        r = rhs[rows] * a[:, :, None]  # (m, P, R), zero on I
        R = r.shape[-1]
        y = _times(gr.H, r.transpose(1, 2).reshape(-1, P), bl.repeat_interleave(R)).view(-1, R, P).transpose(1, 2)
        mu, good = _packed_solve(gr.He, -y, ~a, bl)  # H_II mu_I = -(H r)_I, mu zero on A
        xs = y + _times(gr.H, mu.transpose(1, 2).reshape(-1, P), bl.repeat_interleave(R)).view(-1, R, P).transpose(1, 2)
        x[rows] = xs * a[:, :, None]
        ok[rows] = good & torch.isfinite(xs).flatten(1).all(-1)
    return x, ok


def newton_rows(
    gr: Grams,
    c: Tensor,
    blk: Tensor,
    alpha: float,
    W: Tensor,
    V: Tensor | None = None,
    dalpha: float | Tensor = 0.0,
    steps: int = 12,
    face: tuple[Tensor, Tensor] | None = None,
) -> tuple[Tensor, Tensor]:
    """Active-set Newton steps for every row problem, from ``W (n, P)`` (modified in place); ``c (n, P)``.

    With ``V`` (the ``direction`` returned for the previous solution ``W``, at ``alpha + dalpha``) the start
    is ``W + dalpha V``: the previous solution moved along its face, which is this alpha's solution unless
    the path crossed a kink (then the steps start from it; a zero ``V`` row with a nonzero ``W`` row means no
    known face; ``face``: the support and signs ``(n, P)`` that ``W`` solves, default ``W != 0`` and
    ``sign(W)``). ``dalpha`` may be one per row ``(n,)``. Returns ``done (n,)`` (an exact KKT point; the other
    rows keep their starting ``W``) and ``direction (n, P)``: ``G_AA^{-1} s_A`` on each done row's face (0 elsewhere).
    """
    n, P = c.shape
    W0 = W.clone()
    d, usable = gr.d[blk], gr.usable[blk]
    if V is None:  # solved: W's row solves the face system of (prev_act, prev_sgn) at this alpha
        solved = torch.zeros(n, dtype=torch.bool)
        prev_act = torch.zeros(n, P, dtype=torch.bool)
        prev_sgn = torch.zeros(n, P, dtype=W.dtype)
        V = torch.zeros_like(W)
    else:
        prev_act, prev_sgn = (W != 0, torch.sign(W)) if face is None else (face[0].clone(), face[1].clone())
        solved = ~prev_act.any(-1) | (V != 0).any(-1)
        W += (dalpha[:, None] if torch.is_tensor(dalpha) else dalpha) * V
        V = V.clone()
    # z = d w + g: the coordinate-descent fixed point argument, scaled; (A, s) from it
    z = W * d + (c - _times(gr.G, W, blk))
    act = (z.abs() > alpha) & usable
    sgn = torch.where(act, torch.sign(z), torch.zeros((), dtype=z.dtype))
    done = solved & (act == prev_act).all(-1) & (sgn == prev_sgn).all(-1)  # (A, s) repeated at a face solution
    todo = torch.nonzero(~done)[:, 0]
    for _ in range(steps):  # only the rows solved in the last step change
        if todo.numel() == 0:
            break
        a, s = act[todo], sgn[todo]
        x, ok = solve_faces(gr, torch.stack([c[todo], s], -1), a, blk[todo])  # u = G^-1 c, v = G^-1 s
        v = x[..., 1]
        w = x[..., 0] - alpha * v
        V[todo], W[todo] = v, w
        zt = w * d[todo] + (c[todo] - _times(gr.G, w, blk[todo]))
        at = (zt.abs() > alpha) & usable[todo]
        st = torch.where(at, torch.sign(zt), torch.zeros((), dtype=z.dtype))
        same = ok & (at == a).all(-1) & (st == s).all(-1)
        done[todo] = same
        act[todo], sgn[todo] = at, st
        todo = todo[~same & ok]  # a failed factorisation (singular support) leaves the row to the caller
    keep = ~done
    W[keep] = W0[keep]
    V[keep] = 0.0
    return done, V


def homotopy(
    gr: Grams,
    c: Tensor,
    blk: Tensor,
    a_from: float | Tensor,
    a_to: float,
    W: Tensor,
    V: Tensor,
    max_events: int,
    state: tuple[Tensor, Tensor, Tensor] | None = None,
) -> tuple[Tensor, Tensor]:
    """The exact path (LARS-lasso homotopy) from the solutions ``W (n, P)`` at ``a_from`` on their faces ``V``
    to ``a_to``, event by event (``W`` and ``V`` modified in place; all rows together, one face solve each
    per event).

    On a face ``(A, s)`` the solution moves as ``w(alpha) = w + (a - alpha) v`` and the correlations as
    ``g(alpha) = g - (a - alpha) G v``; the next kink is the first coefficient of ``A`` reaching 0 (it leaves
    ``A``) or the first ``|g_j|``, ``j`` outside ``A``, reaching ``alpha`` (it joins ``A`` with the sign of
    ``g_j``), after which the face is solved anew at the kink. Returns ``ok (n,)``: ``a_to`` reached within
    ``max_events`` kinks (then ``W`` is the solution there, ``V`` its face; else ``W`` and ``V`` are those at
    the last kink reached), and that alpha ``(n,)`` (-inf where a face was singular; ``a_from`` may also be one
    per row). ``state``: each row's
    face ``(act (n, P), sgn (n, P), last (n,))`` (``last`` the feature of its last kink, -1: none), default from
    ``W``; updated in place, so that a later call goes on from where this one stopped.
    """
    n, P = W.shape
    if state is None:
        state = (W != 0, torch.sign(W), torch.full((n,), -1, dtype=torch.long))
    act, sgn, jl = state  # jl: the feature of each row's last kink (not taken again at once), -1: none
    alpha = torch.as_tensor(a_from, dtype=W.dtype).expand(n).clone()
    ok = torch.zeros(n, dtype=torch.bool)
    usable = gr.usable[blk]
    rows = torch.arange(n)
    inf = torch.full((), math.inf, dtype=W.dtype)
    cols = torch.arange(P)
    for _ in range(max_events):
        w, v, a, b = W[rows], V[rows], act[rows], blk[rows]
        al = alpha[rows][:, None]
        g, u = c[rows] - _times(gr.G, w, b), _times(gr.G, v, b)
        # event times t >= 0 (alpha = al - t); the feature of the last event only beyond round-off
        last = cols == jl[rows][:, None]
        floor = torch.where(last, 1e-9 * al, 0.0)
        drop = torch.where(a & (w * v < 0), -w / v, inf)
        drop = torch.where((drop > floor) | (~last & (drop == 0)), drop, inf)
        up, down = (g - al) / (u - 1.0), (g + al) / (u + 1.0)  # g - t u = +-(alpha - t)
        up = torch.where(torch.isfinite(up) & ((up > floor) | (~last & (up == 0))), up, inf)
        down = torch.where(torch.isfinite(down) & ((down > floor) | (~last & (down == 0))), down, inf)
        out = ~a & usable[rows]
        add = torch.where(out, torch.minimum(up, down), inf)
        add = torch.where(out & (floor == 0) & (g.abs() > al), 0.0, add)  # already past its kink
        td, jd = drop.min(-1)
        ta, ja = add.min(-1)
        t = torch.minimum(td, ta)
        fin = al[:, 0] - t <= a_to
        if bool(fin.any()):
            f = rows[fin]
            W[f] += (alpha[f] - a_to)[:, None] * V[f]
            ok[f] = True
        ev = ~fin
        rows, t, td, ta, jd, ja = rows[ev], t[ev], td[ev], ta[ev], jd[ev], ja[ev]
        if rows.numel() == 0:
            break
        alpha[rows] -= t
        W[rows] += t[:, None] * V[rows]
        dropping = td <= ta
        jl[rows] = torch.where(dropping, jd, ja)
        r_d, j_d = rows[dropping], jd[dropping]
        act[r_d, j_d] = False
        sgn[r_d, j_d] = 0.0
        r_a, j_a = rows[~dropping], ja[~dropping]
        gj = c[r_a, j_a] - (W[r_a] * gr.G[blk[r_a], j_a]).sum(-1)
        act[r_a, j_a] = True
        sgn[r_a, j_a] = torch.sign(gj)
        x, good = solve_faces(gr, torch.stack([c[rows], sgn[rows]], -1), act[rows], blk[rows])
        V[rows] = x[..., 1]
        W[rows] = x[..., 0] - alpha[rows][:, None] * x[..., 1]
        alpha[rows[~good]] = -math.inf  # a singular face: given up (left to the caller)
        rows = rows[good]
    alpha[ok] = a_to
    return ok, alpha


def path_step(
    gr: Grams,
    c: Tensor,
    blk: Tensor,
    a_from: float,
    a_to: float,
    W: Tensor,
    V: Tensor,
    steps: int = 3,
    events: int = 4,
    rounds: int = 50,
) -> tuple[Tensor, Tensor]:
    """Move the rows' solutions ``W (n, P)`` at ``a_from`` (faces ``V``) to ``a_to`` (``W`` in place).

    Newton steps (:func:`newton_rows`) from the face prediction; rows that reach no fixed point in ``steps``
    (several kinks of the path in between, on an ill-conditioned ``G``) follow the exact path instead
    (:func:`homotopy`) for ``events`` kinks, then try the Newton steps again from there, up to ``rounds``
    times (the kinks per round doubling, up to 16 ``events``: a row with many kinks left tries less often).
    Returns ``done (n,)`` and the faces ``(n, P)`` (0 where not done; there ``W`` is a warm start).
    """
    done, Vn = newton_rows(gr, c, blk, a_to, W, V, a_from - a_to, steps)
    known = (V != 0).any(-1) | (W == 0).all(-1)  # rows whose face is known
    rows = torch.nonzero(~done & known)[:, 0] if a_from > a_to else torch.zeros(0, dtype=torch.long)
    if rows.numel() == 0:
        return done, Vn
    Wr, Vr, cr, br = W[rows], V[rows].clone(), c[rows], blk[rows]
    alpha = torch.full((rows.numel(),), float(a_from), dtype=W.dtype)
    ok = torch.zeros(rows.numel(), dtype=torch.bool)
    go = torch.arange(rows.numel())
    act, sgn, last = Wr != 0, torch.sign(Wr), torch.full((rows.numel(),), -1, dtype=torch.long)
    for r in range(rounds):
        Wg, Vg, st = Wr[go], Vr[go], (act[go], sgn[go], last[go])
        reached, alpha[go] = homotopy(gr, cr[go], br[go], alpha[go], a_to, Wg, Vg, events << min(r, 4), st)
        Wr[go], Vr[go], act[go], sgn[go], last[go] = Wg, Vg, *st
        alive = torch.isfinite(alpha[go])  # not given up on a singular face
        go, Wg, Vg, reached = go[alive], Wg[alive], Vg[alive], reached[alive]
        if go.numel() == 0:
            break
        # from the kink reached: Newton steps to a_to (at a_to itself: the KKT check, no solve where exact)
        Wt = Wg.clone()
        # (against the homotopy's face: on an ill-conditioned G a feature that joined may move with the wrong sign)
        fin, Vt = newton_rows(gr, cr[go], br[go], a_to, Wt, Vg, alpha[go] - a_to, steps, (act[go], sgn[go]))
        Wr[go[fin]], Vr[go[fin]] = Wt[fin], Vt[fin]
        ok[go[fin]] = True
        go = go[~fin & ~reached & (alpha[go] > a_to)]
        if go.numel() == 0:
            break
    W[rows], Vn[rows] = Wr, Vr * ok[:, None]
    done[rows] = ok
    return done, Vn


def newton_solve(
    G: Tensor,
    c: Tensor,
    alpha: float,
    W: Tensor,
    V: Tensor | None = None,
    dalpha: float = 0.0,
    steps: int = 12,
    gr: Grams | None = None,
) -> tuple[Tensor, Tensor]:
    """:func:`newton_rows` in the ``(B, T, P)`` layout: ``G (B, P, P)``, ``c``/``W``/``V`` ``(B, T, P)`` float64,
    ``alpha > 0``, ``W`` modified in place. Returns ``done (B, T)`` and ``direction (B, T, P)``."""
    B, T, P = c.shape
    gr = Grams.of(G) if gr is None else gr
    blk = torch.arange(B).repeat_interleave(T)
    Wf = W.view(B * T, P)
    done, Vf = newton_rows(gr, c.reshape(B * T, P), blk, alpha, Wf, None if V is None else V.reshape(B * T, P),
                           dalpha, steps)  # fmt: skip
    return done.view(B, T), Vf.view(B, T, P)
