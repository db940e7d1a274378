"""Quadratic forms of the SSDS objective: what makes each block step independent of Q (or V).

Notation: ``X_qb (3, 4)`` the top rows of bone ``b``'s skinning matrix in pose ``q``,
``v~_i = (v_i, 1)`` the homogeneous bind vertex, ``y_qi`` the target.

**Weights step** (helpers frozen). For vertex ``i`` with candidate bones ``c_1..c_C`` let
``P_qi = [X_{q,c_1} v~_i, ..., X_{q,c_C} v~_i] (3, C)``. Then

    sum_q ||y_qi - P_qi w_i||^2 = w_i^T A_i w_i - 2 b_i^T w_i + c_i,
    A_i[c, d] = sum_q (X_qc v~_i) . (X_qd v~_i) = v~_i^T S_{cd} v~_i,   S_{cd} = sum_q X_qc^T X_qd  (4, 4)
    b_i[c]    = sum_q (X_qc v~_i) . y_qi       = v~_i . T_{ic},        T_{ic} = sum_q X_qc^T y_qi   (4,)
    c_i       = sum_q ||y_qi||^2.

``S`` is a ``(B, B, 4, 4)`` Gram over bones (``O(Q B^2)``), ``T`` one GEMM
``(V, 3Q) @ (3Q, 4B)``; afterwards every optimiser iteration costs ``O(V C^2)``, independent
of ``Q``.

The same forms give every vertex's error for given weights (:func:`vertex_error`), so a round
never runs a skinning pass over all ``Q x V`` (pose, vertex) pairs.

**Helper step** (weights frozen). With ``r_qi = y_qi - sum_j w_ij M_qj v~_i`` the residual of the
skeleton part and ``W (V, H)`` the helper weights,

    sum_{q,i} ||r_qi - sum_h w_ih X_qh v~_i||^2
        = sum_q [ sum_{h,g} tr(X_qh S^H_{hg} X_qg^T) - 2 sum_h tr(X_qh R_qh^T) ] + c,
    S^H_{hg} = sum_i w_ih w_ig v~_i v~_i^T  (4, 4),   R_qh = sum_i w_ih r_qi v~_i^T  (3, 4),

so every iteration costs ``O(Q H^2)``, independent of ``V`` (``R`` itself is one GEMM, see
:func:`helper_quadratic`).

All accumulations are float64 (the quadratic forms subtract large, nearly equal numbers).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from torchrig.errors import InputError
from torchrig.skinning import lbs

__all__ = [
    "BoneQuadratics",
    "pose_chunks",
    "vertex_chunks",
    "homogeneous",
    "target_matrix",
    "bone_gram",
    "vertex_bone_correlation",
    "extend_quadratics",
    "vertex_quadratic",
    "quadratic_loss",
    "slot_error",
    "pool_gradients",
    "vertex_sse",
    "vertex_error",
    "helper_quadratic",
    "add_displacement_prior",
    "helper_loss",
]

_F64 = torch.float64


@dataclass(frozen=True)
class BoneQuadratics:
    """The weights step's quadratic forms over ``B`` bones for ``V`` vertices (see the module docstring).

    Attributes:
        vh: ``(V, 4)`` homogeneous bind vertices.
        S: ``(B, B, 4, 4)`` the bones' Gram.
        T: ``(V, B, 4)`` the vertex-bone correlations.
        c: ``(V,)`` ``sum_q |y_qi|^2``.
    """

    vh: Tensor
    S: Tensor
    T: Tensor
    c: Tensor

    def rows(self, rows: Tensor) -> BoneQuadratics:
        """The same forms restricted to the vertices ``rows (N,)``."""
        return BoneQuadratics(self.vh[rows], self.S, self.T[rows], self.c[rows])


def pose_chunks(num_poses: int, num_vertices: int, budget: int = 1_000_000) -> list[slice]:
    """Slices of the pose axis so that a chunk holds about ``budget`` (pose, vertex) pairs."""
    step = max(1, budget // max(1, num_vertices))
    return [slice(i, min(i + step, num_poses)) for i in range(0, num_poses, step)]


def vertex_chunks(num_vertices: int, per_vertex: int, budget: int = 4_000_000) -> list[slice]:
    """Slices of the vertex axis so that a chunk holds about ``budget`` numbers (``per_vertex`` each)."""
    step = max(1, budget // max(1, per_vertex))
    return [slice(i, min(i + step, num_vertices)) for i in range(0, num_vertices, step)]


def _rows(X: Tensor) -> Tensor:
    """Top ``(3, 4)`` rows of ``(..., 4, 4)`` (or pass ``(..., 3, 4)`` through), in float64."""
    if X.shape[-2:] == (4, 4):
        X = X[..., :3, :]
    if X.shape[-2:] != (3, 4):
        raise InputError(f"expected transforms of shape (..., 4, 4) or (..., 3, 4), got {tuple(X.shape)}")
    return X.to(_F64)


def homogeneous(vertices: Tensor) -> Tensor:
    """``(V, 4)`` float64 ``(v, 1)`` of ``(V, 3)`` vertices."""
    v = vertices.to(_F64)
    return torch.cat([v, torch.ones_like(v[:, :1])], dim=1)


def bone_gram(X: Tensor, X2: Tensor | None = None) -> Tensor:
    """``S_bd = sum_q X_qb^T X2_qd``: ``(B, B2, 4, 4)`` float64 from transforms ``(Q, B, 4, 4)``, ``(Q, B2, 4, 4)``."""
    R = _rows(X)
    R2 = R if X2 is None else _rows(X2)
    return torch.einsum("qbra,qdrc->bdac", R, R2)


def target_matrix(targets: Tensor) -> Tensor:
    """Targets ``(Q, V, 3)`` as the float64 matrix ``Y (V, 3Q)`` (row ``i`` = ``y_0i, y_1i, ...``).

    The layout of every GEMM below; ``24 Q V`` bytes, built in vertex chunks.
    """
    if targets.dim() != 3 or targets.shape[-1] != 3:
        raise InputError(f"target_matrix: expected targets of shape (Q, V, 3), got {tuple(targets.shape)}")
    Q, V, _ = targets.shape
    out = torch.empty(V, 3 * Q, dtype=_F64, device=targets.device)
    for sl in vertex_chunks(V, 3 * Q):
        out[sl] = targets[:, sl].to(_F64).permute(1, 0, 2).reshape(-1, 3 * Q)
    return out


def vertex_bone_correlation(Y: Tensor, X: Tensor) -> Tensor:
    """``T_ib = sum_q X_qb^T y_qi``: ``(V, B, 4)`` float64, one GEMM ``Y (V, 3Q) @ (3Q, 4B)``.

    Args:
        Y: ``(V, 3Q)`` from :func:`target_matrix`.
        X: ``(Q, B, 4, 4)`` skinning transforms.
    """
    R = _rows(X)  # (Q, B, 3, 4)
    Q, B = R.shape[:2]
    if Y.dim() != 2 or Y.shape[1] != 3 * Q:
        raise InputError(f"vertex_bone_correlation: Y must be (V, {3 * Q}) for {Q} poses, got {tuple(Y.shape)}")
    Xr = R.permute(0, 2, 1, 3).reshape(Q * 3, B * 4)
    return (Y @ Xr).reshape(-1, B, 4)


def extend_quadratics(S_joints: Tensor, T_joints: Tensor, M: Tensor, Xh: Tensor, Y: Tensor) -> tuple[Tensor, Tensor]:
    """Gram ``S (B, B, 4, 4)`` and correlations ``T (V, B, 4)`` over joints then helpers.

    The joints' blocks ``S_joints (J, J, 4, 4)``, ``T_joints (V, J, 4)`` are fixed for a fit; the
    helper blocks come from the helpers' skinning matrices ``Xh (Q, H, 4, 4)`` (joints' ``M
    (Q, J, 4, 4)``, targets ``Y (V, 3Q)``): ``S_hj = sum_q Xh_qh^T M_qj``, ``S_jh = S_hj^T``.
    """
    S_hj = bone_gram(Xh, M)  # (H, J, 4, 4)
    top = torch.cat([S_joints, S_hj.transpose(0, 1).transpose(2, 3)], 1)
    S = torch.cat([top, torch.cat([S_hj, bone_gram(Xh)], 1)], 0)
    return S, torch.cat([T_joints, vertex_bone_correlation(Y, Xh)], 1)


def vertex_quadratic(vh: Tensor, S: Tensor, T: Tensor, candidates: Tensor) -> tuple[Tensor, Tensor]:
    """Per-vertex ``A_i (C, C)`` and ``b_i (C,)`` of the weights step for candidate bones ``(V, C)``.

    Args:
        vh: ``(V, 4)`` homogeneous bind vertices (float64).
        S: ``(B, B, 4, 4)`` from :func:`bone_gram`.
        T: ``(V, B, 4)`` from :func:`vertex_bone_correlation`.
        candidates: ``(V, C)`` long.

    Returns:
        ``A (V, C, C)``, ``b (V, C)`` float64.
    """
    V, C = candidates.shape
    B = S.shape[0]
    Sf = S.reshape(B, B, 16)
    vv = (vh[:, :, None] * vh[:, None, :]).reshape(V, 16)
    A = torch.empty(V, C, C, dtype=_F64, device=vh.device)
    if B * B <= 2 * C * C:  # few bones: every pair by one GEMM, then gather the candidate pairs
        St = Sf.reshape(B * B, 16).T
        pair = (candidates[:, :, None] * B + candidates[:, None, :]).reshape(V, C * C)
        for sl in vertex_chunks(V, B * B):
            A[sl] = (vv[sl] @ St).gather(1, pair[sl]).reshape(-1, C, C)
    else:  # many bones: gather the candidate pairs' 4x4 blocks
        for sl in vertex_chunks(V, C * C * 16):
            c = candidates[sl]
            A[sl] = torch.einsum("vcdk,vk->vcd", Sf[c[:, :, None], c[:, None, :]], vv[sl])
    b = torch.einsum("vck,vk->vc", T.gather(1, candidates[:, :, None].expand(V, C, 4)), vh)
    return A, b


def quadratic_loss(w: Tensor, A: Tensor, b: Tensor, c: Tensor) -> Tensor:
    """``sum_i w_i^T A_i w_i - 2 b_i . w_i + c_i`` for slot weights ``w (V, C)`` (float64 scalar)."""
    w = w.to(_F64)
    return torch.einsum("vc,vcd,vd->", w, A, w) - 2.0 * (b * w).sum() + c.sum()


def slot_error(w: Tensor, A: Tensor, b: Tensor, c: Tensor) -> Tensor:
    """Per-vertex ``w_i^T A_i w_i - 2 b_i . w_i + c_i`` ``(V,)`` (clamped at 0) for slot weights ``w (V, C)``."""
    w = w.to(_F64)
    return (torch.einsum("vc,vcd,vd->v", w, A, w) - 2.0 * (b * w).sum(1) + c).clamp(min=0.0)


def pool_gradients(quad: BoneQuadratics, indices: Tensor, values: Tensor, bones: Tensor) -> Tensor:
    """Derivative of vertex ``i``'s loss w.r.t. the weight of each bone in its list ``bones (V, P)``: ``(V, P)``.

    ``g_ip = 2 (sum_k w_ik v~_i^T S_{b_ip, idx_ik} v~_i - v~_i . T_{i b_ip})`` for the current sparse
    weights ``values (V, K)`` on ``indices (V, K)``, over the non-zero weights only (a gather of
    ``(V, P, K')`` blocks, ``K'`` the largest support), not all ``B`` bones. Used to pick new candidates
    (Frank-Wolfe style: bones with ``g_ip`` below the weighted mean gradient would lower the loss if
    given weight).
    """
    vh, S, T = quad.vh, quad.S, quad.T
    V = indices.shape[0]
    B = S.shape[0]
    w = values.to(_F64)
    kmax = max(1, int((w > 0).sum(1).max()))
    wk, pos = torch.topk(w, kmax, dim=1)  # the support (zeros where a row has fewer)
    ik = indices.gather(1, pos)
    Sf = S.reshape(B, B, 16)
    vv = (vh[:, :, None] * vh[:, None, :]).reshape(V, 16)
    P = bones.shape[1]
    g = torch.empty(V, P, dtype=_F64, device=vh.device)
    for sl in vertex_chunks(V, P * kmax * 16):
        Sc = Sf[bones[sl][:, :, None], ik[sl][:, None, :]]  # (Vc, P, K', 16)
        g[sl] = ((Sc @ vv[sl][:, None, :, None])[..., 0] * wk[sl][:, None, :]).sum(-1)
    lin = (T.gather(1, bones[:, :, None].expand(V, P, 4)) * vh[:, None, :]).sum(-1)
    return 2.0 * (g - lin)


def vertex_sse(vertices: Tensor, targets: Tensor, X: Tensor, indices: Tensor, values: Tensor) -> Tensor:
    """Per-vertex squared error ``sum_q ||y_qi - LBS(v_i)||^2``: ``(V,)`` float64 (chunked over poses)."""
    Q, V, _ = targets.shape
    out = torch.zeros(V, dtype=_F64, device=targets.device)
    for sl in pose_chunks(Q, V):
        pred = lbs(vertices, X[sl], indices, values)
        out += ((targets[sl] - pred).to(_F64) ** 2).sum((0, 2))
    return out


def vertex_error(quad: BoneQuadratics, indices: Tensor, values: Tensor) -> Tensor:
    """Per-vertex ``sum_q ||y_qi - sum_k w_ik X_{q,idx_ik} v~_i||^2`` from the quadratic forms: ``(V,)`` float64.

    Equals :func:`vertex_sse` (up to float64 rounding, clamped at 0) at ``O(V K^2)`` cost, for weights
    ``values (V, K)`` on ``indices (V, K)``.
    """
    A, b = vertex_quadratic(quad.vh, quad.S, quad.T, indices)
    return slot_error(values, A, b, quad.c)


def helper_quadratic(vh: Tensor, Y: Tensor, Wj: Tensor, Wh: Tensor, M: Tensor) -> tuple[Tensor, Tensor]:
    """``S^H (H, H, 4, 4)`` and ``R (Q, H, 3, 4)`` of the helper step without forming residuals.

    ``R_qh = sum_i w_ih r_qi v~_i^T`` with ``r_qi = y_qi - sum_j w_ij M_qj v~_i`` splits into
    ``sum_i y_qi (w_ih v~_i)^T`` (one GEMM ``(3Q, V) @ (V, 4H)``) minus
    ``sum_j M_qj Z_jh`` with ``Z_jh = sum_i w_ij w_ih v~_i v~_i^T`` ``(J, H, 4, 4)``.

    Args:
        vh: ``(V, 4)`` homogeneous bind vertices of the affected vertices.
        Y: ``(V, 3Q)`` their targets (rows of :func:`target_matrix`).
        Wj: ``(V, J)`` their joint weights (dense over joints).
        Wh: ``(V, H)`` their helper weights.
        M: ``(Q, J, 4, 4)`` joint skinning matrices.
    """
    Wj, Wh = Wj.to(_F64), Wh.to(_F64)
    V, H, Q, J = Wh.shape[0], Wh.shape[1], Y.shape[1] // 3, Wj.shape[1]
    wv = (Wh[:, :, None] * vh[:, None, :]).reshape(V, H * 4)  # rows (w_ih v~_i)_h  (V, 4H)
    SH = (wv.T @ wv).reshape(H, 4, H, 4).permute(0, 2, 1, 3)  # S^H_hg = sum_i (w_ih v~_i)(w_ig v~_i)^T
    R = (Y.T @ wv).reshape(Q, 3, H, 4).permute(0, 2, 1, 3)  # sum_i y_qi (w_ih v~_i)^T
    wjwh = (Wj[:, :, None] * Wh[:, None, :]).reshape(V, J * H)
    Z = (wjwh.T @ (vh[:, :, None] * vh[:, None, :]).reshape(V, 16)).reshape(J, H, 4, 4)
    R = R - torch.einsum("qjca,jhab->qhcb", _rows(M), Z)
    return SH, R


def add_displacement_prior(
    SH: Tensor, R: Tensor, vh: Tensor, Wh: Tensor, X0: Tensor, *, nu: float
) -> tuple[Tensor, Tensor, float]:
    """Add the helpers' displacement prior to the helper step's quadratic form ``(SH, R)``.

    The prior is ``nu sum_q sum_h sum_{i: w_ih > 0} ||(X_qh - X0_qh) v~_i||^2``: how far helper ``h`` would move
    the vertices it influences away from ``X0`` (its parent joint's skinning matrix, i.e. moving rigidly with
    the parent, the helper's rest) if its weight were 1. The data term weights that displacement by
    ``w_ih^2``, so without the prior a helper can trade weight for amplitude (tiny weights, huge transforms)
    for no loss; the prior fixes the amplitude. It is quadratic in ``X``: ``S^H_hh += nu U_h`` and
    ``R_qh += nu X0_qh U_h`` with ``U_h = sum_{i: w_ih > 0} v~_i v~_i^T``, plus the constant
    ``nu sum_qh tr(X0_qh U_h X0_qh^T)`` (returned, so that ``helper_loss + energy + constant`` stays the
    data term plus the prior, ``>= 0``).

    Args:
        SH, R: ``(H, H, 4, 4)`` and ``(Q, H, 3, 4)`` from :func:`helper_quadratic`.
        vh: ``(V, 4)`` homogeneous bind vertices of the affected vertices; Wh: ``(V, H)`` their helper weights.
        X0: ``(Q, H, 4|3, 4)`` the helpers' parent skinning matrices.
        nu: the prior's weight (``>= 0``; 0 returns the inputs).

    Returns:
        ``SH``, ``R`` (new tensors) and the constant.
    """
    if nu <= 0:
        return SH, R, 0.0
    vh, X0 = vh.to(_F64), _rows(X0)
    U = torch.einsum("ih,ia,ib->hab", (Wh > 0).to(_F64), vh, vh)  # (H, 4, 4)
    SH = SH.clone()
    h = torch.arange(SH.shape[0], device=SH.device)
    SH[h, h] += nu * U
    X0U = X0 @ U  # (Q, H, 3, 4)
    return SH, R + nu * X0U, nu * float((X0U * X0).sum())


def helper_loss(Xh: Tensor, SH: Tensor, R: Tensor) -> Tensor:
    """``sum_q [sum_{hg} tr(X_qh S_hg X_qg^T) - 2 sum_h tr(X_qh R_qh^T)]`` for ``Xh (Q, H, 4|3, 4)``.

    The helper step's loss up to a constant (the skeleton residual energy). Evaluated as
    ``sum_{q,c} p_qc S p_qc^T`` with ``p_qc = (X_q1[c, :], ..., X_qH[c, :])`` ``(4H,)`` and
    ``S = [S^H_hg]`` ``(4H, 4H)``: one matmul.
    """
    X = _rows(Xh)
    Q, H = X.shape[:2]
    P = X.permute(0, 2, 1, 3).reshape(Q * 3, H * 4)
    Sbig = SH.permute(0, 2, 1, 3).reshape(H * 4, H * 4)
    return ((P @ Sbig) * P).sum() - 2.0 * (X * R).sum()
