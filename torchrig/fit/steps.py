"""The two block steps of the SSDS fit, as functions of plain tensors (the fitter owns the state).

- :func:`reselect_candidates`: per vertex, keep the current support and fill the other candidate
  slots with the admissible bones whose weight would lower the loss fastest (most negative
  partial derivative relative to the support's weighted mean, a Frank-Wolfe criterion).
- :func:`solve_weights_qp`: the exact per-vertex QP (candidates, then the top ``K``), with
  proximal-Jacobi sweeps for the Laplacian smoothness term.
- :func:`solve_weights_softmax`: the same two stages by LBFGS / Adam on softmax logits.
- :func:`helper_step`: per-pose helper TRS by LBFGS / Adam on the helper quadratic form.

Losses are normalised by ``Q V d^2`` (``d`` the bbox diagonal) so that tolerances are unit-free.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import torch
from torch import Tensor

from torchrig.errors import InputError, TorchrigError
from torchrig.fit.qp import simplex_qp
from torchrig.fit.quadratic import (
    BoneQuadratics,
    helper_loss,
    pool_gradients,
    quadratic_loss,
    slot_error,
    vertex_error,
)
from torchrig.helper_bones import helper_local_transforms
from torchrig.rotations import quat_normalize
from torchrig.threads import cpu_threads
from torchrig.weights import laplacian_smoothness, sparse_softmax, support_logits

__all__ = [
    "FitDivergedError",
    "reselect_candidates",
    "WeightsProblem",
    "top_k_mask",
    "safeguard_weights",
    "solve_weights_qp",
    "solve_weights_softmax",
    "HelperProblem",
    "helper_step",
    "minimise",
]

_F64 = torch.float64


class FitDivergedError(TorchrigError, RuntimeError):
    """The SSDS objective became NaN or infinite, or an optimiser blew it up; the message says where."""


def minimise(
    params: list[Tensor],
    loss_fn: Callable[[], Tensor],
    method: str,
    iterations: int,
    lr: float | None,
    tolerance: float = 1e-16,
) -> float:
    """Run a fresh optimiser (``"lbfgs"`` or ``"adam"``) on ``params`` for ``iterations``; returns the final loss.

    ``tolerance``: LBFGS stops once the loss changes by less than this (absolute).

    A result worse than the start is discarded (the parameters are restored), so a block step never
    raises the loss, whatever the optimiser.

    Raises:
        FitDivergedError: the loss or the parameters became non-finite, or the optimiser multiplied
            the loss it started from by more than 100 (a learning rate far too large).
    """
    with torch.no_grad():
        start = float(loss_fn())
        saved = [p.detach().clone() for p in params]
    if iterations <= 0 or not params:
        return start
    if method == "lbfgs":
        opt = torch.optim.LBFGS(
            params,
            lr=1.0 if lr is None else lr,
            max_iter=iterations,
            history_size=20,
            line_search_fn="strong_wolfe",
            tolerance_grad=1e-14,
            tolerance_change=tolerance,
        )

        def closure() -> Tensor:
            opt.zero_grad()
            loss = loss_fn()
            loss.backward()
            return loss

        opt.step(closure)
    elif method == "adam":
        opt = torch.optim.Adam(params, lr=0.05 if lr is None else lr)
        for _ in range(iterations):
            opt.zero_grad()
            loss = loss_fn()
            loss.backward()
            opt.step()
    else:
        raise InputError(f"unknown optimiser {method!r}: expected 'lbfgs' or 'adam'")
    with torch.no_grad():
        final = float(loss_fn())
    finite = all(bool(torch.isfinite(p).all()) for p in params)
    if not (finite and math.isfinite(final)) or final > 100.0 * abs(start) + 1e-300:
        raise FitDivergedError(
            f"the {method} optimiser (lr={lr}) took the loss from {start:.6g} to {final:.6g}"
            + ("" if finite else " (non-finite parameters)")
        )
    if final > start:
        with torch.no_grad():
            for p, s0 in zip(params, saved, strict=True):
                p.copy_(s0)
        return start
    return final


def top_k_mask(w: Tensor, valid: Tensor, k: int) -> Tensor:
    """``(V, C)`` bool mask of each row's ``k`` largest valid entries of ``w (V, C)``."""
    pos = torch.topk(w.masked_fill(~valid, -1.0), min(k, w.shape[1]), dim=1).indices
    return torch.zeros_like(valid).scatter(1, pos, True) & valid


def reselect_candidates(
    quad: BoneQuadratics,
    indices: Tensor,
    values: Tensor,
    allowed: Tensor,
    num_candidates: int,
) -> tuple[Tensor, Tensor, Tensor]:
    """New candidate sets: the current support first, then the most promising admissible bones.

    Args:
        quad: the weights step's quadratic forms over the ``B`` bones.
        indices, values: ``(V, C0)`` current weights per slot (zeros off the support).
        allowed: ``(V, B)`` bool admissible bones per vertex.
        num_candidates: ``C``.

    Returns:
        ``candidates (V, C)``, ``valid (V, C)``, ``w0 (V, C)`` (current weights on the new slots).
    """
    vh = quad.vh
    V, B = allowed.shape
    C = int(num_candidates)
    dense = torch.zeros(V, B, dtype=_F64, device=vh.device).scatter_add(1, indices, values.to(_F64))
    keep = dense > 0
    pool = allowed | keep
    # each vertex's pool as a short list (its admissible bones, <= C + H of the B), the current support first
    n_pool = int(pool.sum(1).max())
    rank = torch.where(keep, 2.0, torch.where(pool, 1.0, 0.0)) - torch.arange(B, device=vh.device) / (2.0 * B)
    pidx = torch.topk(rank, n_pool, dim=1).indices  # (V, P): support, then the other pool bones, by index
    pvalid = pool.gather(1, pidx)
    pkeep = keep.gather(1, pidx)
    score = torch.zeros(V, n_pool, dtype=_F64, device=vh.device)
    if n_pool > C:  # choice needed: rank by the loss derivative (Frank-Wolfe), for the pool bones only
        g = pool_gradients(quad, indices, values, pidx)  # (V, P)
        gbar = (dense.gather(1, pidx) * g).sum(1, keepdim=True)
        score = g - gbar
    score = torch.where(pvalid, score, torch.full_like(score, float("inf")))
    score = torch.where(pkeep, torch.full_like(score, -float("inf")), score)
    top, pos = torch.topk(-score, min(C, n_pool), dim=1)
    cand = pidx.gather(1, pos)
    valid = top > -float("inf")  # score +inf: not admissible
    if C > n_pool:  # more slots than admissible bones: padding
        pad = C - n_pool
        cand = torch.cat([cand, torch.zeros(V, pad, dtype=cand.dtype, device=cand.device)], 1)
        valid = torch.cat([valid, torch.zeros(V, pad, dtype=torch.bool, device=cand.device)], 1)
    cand = torch.where(valid, cand, torch.zeros_like(cand))
    w0 = torch.where(valid, dense.gather(1, cand), torch.zeros(V, C, dtype=_F64, device=vh.device))
    return cand, valid, w0


def safeguard_weights(
    quad: BoneQuadratics, problem: WeightsProblem, w: Tensor, alternatives: list[tuple[Tensor, Tensor]]
) -> tuple[Tensor, Tensor, Tensor]:
    """Per vertex, keep the best of the new slot weights ``w (V, C)`` and sparse ``alternatives``.

    The top-``K`` truncation of a weights step is not monotone; comparing each vertex's error with
    that of the weights the step started from (and of those before the last insertion) makes the
    loss non-increasing from round to round, insertions included (with ``fit.helper_prior = 0``: the
    displacement prior lets a helper step trade data loss for a smaller prior). An alternative must beat the
    new weights by more than the rounding of the quadratic forms (``1e-12 c_i``).

    Args:
        quad: the quadratic forms over all bones.
        problem: the step's per-vertex quadratics over its candidates (``w (V, C)`` its solution).
        alternatives: ``(indices (V, K), values (V, K))`` pairs over the same bones.

    Returns:
        ``candidates``, ``valid``, ``w`` (rows taken from an alternative hold its ``K`` bones,
        valid where its weight is positive).
    """
    candidates, valid, c = problem.candidates, problem.valid, quad.c
    e = slot_error(w, problem.A, problem.b, c)
    noise = 1e-12 * c
    V, C = candidates.shape
    for ia, wa in alternatives:
        ea = vertex_error(quad, ia, wa)
        better = ea < e - noise
        if not bool(better.any()):
            continue
        pad = C - ia.shape[1]
        ia_c = torch.cat([ia, ia.new_zeros(V, pad)], 1)
        wa_c = torch.cat([wa.to(w.dtype), w.new_zeros(V, pad)], 1)
        candidates = torch.where(better[:, None], ia_c, candidates)
        valid = torch.where(better[:, None], wa_c > 0, valid)
        w = torch.where(better[:, None], wa_c, w)
        e = torch.where(better, ea, e)
    return candidates, valid, w


def _neighbour_sums(edges: Tensor, candidates: Tensor, w: Tensor) -> tuple[Tensor, Tensor]:
    """``n_ic = sum_{j in N(i)} w_j[bone candidates_ic]`` ``(V, C)`` and vertex degrees ``(V,)``."""
    V = candidates.shape[0]
    a, b = edges[:, 0], edges[:, 1]
    src = torch.cat([a, b])
    dst = torch.cat([b, a])
    same = (candidates[src][:, :, None] == candidates[dst][:, None, :]).to(w.dtype)
    contrib = torch.einsum("ecd,ed->ec", same, w[dst])
    n = torch.zeros(V, candidates.shape[1], dtype=w.dtype, device=w.device).index_add_(0, src, contrib)
    deg = torch.zeros(V, dtype=w.dtype, device=w.device).index_add_(0, src, torch.ones_like(src, dtype=w.dtype))
    return n, deg


@dataclass(frozen=True)
class WeightsProblem:
    """One weights step's problem: per-vertex quadratics over ``C`` candidate bones and the constraints.

    Attributes:
        A, b: ``(V, C, C)`` and ``(V, C)``: vertex ``i``'s error is ``w^T A_i w - 2 b_i . w + c_i``
            (:func:`torchrig.fit.quadratic.vertex_quadratic`).
        candidates, valid: ``(V, C)`` the candidate bones and which slots are admissible.
        w0: ``(V, C)`` the weights the step starts from (kept on locked rows).
        k: at most ``k`` non-zeros per row.
        lock: ``(V,)`` bool, rows that keep ``w0``.
        smoothness: ``lambda'``, the Laplacian term's weight in the data term's units (0: off).
        edges: ``(E, 2)`` mesh edges (the smoothness term's), or None.
    """

    A: Tensor
    b: Tensor
    candidates: Tensor
    valid: Tensor
    w0: Tensor
    k: int
    lock: Tensor
    smoothness: float = 0.0
    edges: Tensor | None = None


def solve_weights_qp(problem: WeightsProblem, sweeps: int = 8) -> Tensor:
    """Exact weights step: per-vertex QP over the ``C`` candidates, keep the top ``k``, re-solve.

    With ``smoothness = lambda' > 0`` (already scaled to the data term's units) the coupled term
    ``lambda' sum_edges ||w_a - w_b||^2`` is handled by ``sweeps`` proximal-Jacobi sweeps: vertex
    ``i`` minimises its data term plus ``lambda' sum_{j in N(i)} ||w_i - w_j||^2`` (neighbours
    frozen) plus ``rho_i ||w_i - w_i^old||^2`` with ``rho_i = lambda' deg_i``, which adds
    ``(lambda' + rho) deg``-type diagonals to ``A_i`` and the neighbour sums to ``b_i``.
    Rows in ``lock`` come back as ``w0``.

    Returns:
        ``(V, C)`` slot weights (at most ``k`` non-zeros per row).
    """
    A, b, candidates, valid, w0 = problem.A, problem.b, problem.candidates, problem.valid, problem.w0
    k, lock, smoothness, edges = problem.k, problem.lock, problem.smoothness, problem.edges

    def two_stage(A_: Tensor, b_: Tensor, start: Tensor) -> Tensor:
        wc = simplex_qp(A_, b_, valid, start)
        # rows with at most k non-zeros are already optimal on their top-k support
        rows = torch.nonzero((wc > 0).sum(1) > k)[:, 0]
        if rows.numel():
            sup = top_k_mask(wc[rows], valid[rows], k)
            wc = wc.clone()
            wc[rows] = simplex_qp(A_[rows], b_[rows], sup, wc[rows] * sup)
        return wc

    if smoothness <= 0.0 or edges is None or edges.numel() == 0:
        w = two_stage(A, b, w0)
        return torch.where(lock[:, None], w0, w)
    w = w0
    eye = torch.eye(A.shape[1], dtype=A.dtype, device=A.device)
    for _ in range(max(1, sweeps)):
        n, deg = _neighbour_sums(edges, candidates, w)
        rho = smoothness * deg
        A_s = A + ((smoothness * deg + rho)[:, None, None]) * eye
        b_s = b + smoothness * n + rho[:, None] * w
        w = torch.where(lock[:, None], w0, two_stage(A_s, b_s, w))
    return w


def solve_weights_softmax(
    problem: WeightsProblem, c: Tensor, norm: float, *, method: str, iterations: int, lr: float | None
) -> Tensor:
    """Weights step by autograd on softmax logits: all ``C`` candidates, then the top ``k``.

    ``c (V,)`` the quadratics' constants, ``norm`` the loss normalisation (``Q V d^2``), ``method`` ``"lbfgs"``
    or ``"adam"`` with ``iterations`` per stage at learning rate ``lr``. Non-support candidates restart at
    relative weight 1e-3 so that they receive gradient. Returns ``(V, C)`` slot weights (locked rows: ``w0``).
    """
    A, b, candidates, valid, w0 = problem.A, problem.b, problem.candidates, problem.valid, problem.w0
    k, lock, smoothness, edges = problem.k, problem.lock, problem.smoothness, problem.edges
    z0 = support_logits(w0, 1e-3, exact=lock)
    z = z0.clone().to(_F64).requires_grad_(True)

    def loss_for(support: Tensor) -> Callable[[], Tensor]:
        def f() -> Tensor:
            zz = torch.where(lock[:, None], z0.to(_F64), z)
            _, w = sparse_softmax(zz, candidates, valid, k, support)
            loss = quadratic_loss(w, A, b, c)
            if smoothness > 0 and edges is not None and edges.numel():
                loss = loss + smoothness * laplacian_smoothness(candidates, w, edges)
            return loss / norm

        return f

    minimise([z], loss_for(valid), method, iterations, lr)
    sup = top_k_mask(z.detach().masked_fill(~valid, -1e30), valid, k)
    minimise([z], loss_for(sup), method, iterations, lr)
    with torch.no_grad():
        _, w = sparse_softmax(z, candidates, valid, k, sup)
    return torch.where(lock[:, None], w0, w.to(_F64))


@dataclass(kw_only=True)
class HelperProblem:
    """One helper step's problem: the per-pose helper TRS it starts from and the quadratic form it minimises.

    The skinning matrix of helper ``h`` in pose ``q`` is ``left_qh @ (T R S)_qh @ right_h``; the loss is
    :func:`torchrig.fit.quadratic.helper_loss` ``(X, SH, R)`` of the rows ``X = (left (T R S) right)[:3]``.
    Built by keyword (``HelperProblem(translation=..., ...)``); shared by :func:`helper_step` and
    :func:`torchrig.fit.helper_lm.helper_step_lm`.

    Fields:
        translation: ``(Q, H, 3)`` start translations (local, under the parent joint).
        rotation: ``(Q, H, 4)`` start rotations (quaternions xyzw).
        log_scale: ``(Q, H, 3)`` start log-scales (ignored if ``rigid``).
        left: ``(Q, H, 4, 4)`` ``inv(mesh) G_{q,p(h)}``.
        right: ``(H, 4, 4)`` the helpers' inverse bind ``IBM_h``.
        SH: ``(H, H, 4, 4)`` and R: ``(Q, H, 3, 4)``: the helper quadratic form (:func:`helper_quadratic`).
        energy: the affected vertices' skeleton-residual energy (the loss with zero helper weights); the
            reported loss is ``(helper_loss + energy + constant) / energy``, so it starts near 1.
        rigid: fix every scale to 1 (default False).
        unit: length unit of the translations, the bbox diagonal (default 1.0).
        constant: the rest of the objective's constant (the displacement prior's,
            :func:`torchrig.fit.quadratic.add_displacement_prior`; default 0), so that
            ``helper_loss + energy + constant`` is the data term plus the prior, ``>= 0``.
        max_log_scale: the log-scales stay within ``+-max_log_scale`` (default 6.0, ``fit.max_log_scale``).
    """

    translation: Tensor
    rotation: Tensor
    log_scale: Tensor
    left: Tensor
    right: Tensor
    SH: Tensor
    R: Tensor
    energy: float
    rigid: bool = False
    unit: float = 1.0
    constant: float = 0.0
    max_log_scale: float = 6.0

    def select(self, helpers: Sequence[int], energy: float) -> HelperProblem:
        """The sub-problem of ``helpers`` (a group sharing no vertex with the others): own ``energy``, constant 0."""
        i = torch.as_tensor(list(helpers), device=self.translation.device)
        trs = {
            "translation": self.translation[:, i],
            "rotation": self.rotation[:, i],
            "log_scale": self.log_scale[:, i],
        }
        form = {"left": self.left[:, i], "right": self.right[i], "SH": self.SH[i][:, i], "R": self.R[:, i]}
        return replace(self, **trs, **form, energy=float(energy), constant=0.0)


def helper_step(
    problem: HelperProblem, method: str, iterations: int, lr: float | None
) -> tuple[Tensor, Tensor, Tensor, float]:
    """Optimise per-pose helper TRS on the helper quadratic form (float64, fresh optimiser).

    ``method``: ``"lbfgs"`` or ``"adam"``, run for ``iterations`` with learning rate ``lr``.
    Translations are optimised in units of ``problem.unit`` (the bbox diagonal) for conditioning. The loss
    is divided by ``problem.energy``, so it starts near 1 and LBFGS stops at a relative change of 1e-10.

    Returns:
        ``translation (Q, H, 3)``, unit ``rotation (Q, H, 4)``, ``log_scale (Q, H, 3)`` (zeros if
        ``rigid``), and the final relative loss.
    """
    p = problem
    unit, rigid, energy, SH, R = p.unit, p.rigid, p.energy, p.SH, p.R
    offset = float(energy) + float(p.constant)
    t = (p.translation.detach().to(_F64) / unit).clone().requires_grad_(True)
    q = quat_normalize(p.rotation.detach().to(_F64)).clone().requires_grad_(True)
    ls = p.log_scale.detach().to(_F64).clone().requires_grad_(not rigid)
    left, right = p.left.to(_F64), p.right.to(_F64)

    bound = float(p.max_log_scale)

    def f() -> Tensor:
        s = torch.ones_like(ls) if rigid else torch.exp(ls.clamp(-bound, bound))
        X = left @ helper_local_transforms(t * unit, q, s) @ right
        return (helper_loss(X, SH, R) + offset) / scale

    scale = max(float(energy), 1e-300)
    params = [t, q] if rigid else [t, q, ls]
    with cpu_threads(1, t.device):  # (Q, H)-sized tensors: one thread is always fastest
        loss = minimise(params, f, method, iterations, lr, tolerance=1e-10)
    out_ls = torch.zeros_like(ls) if rigid else ls.detach().clamp(-bound, bound)
    return (t.detach() * unit), quat_normalize(q.detach()), out_ls, loss
