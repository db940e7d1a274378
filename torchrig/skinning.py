"""Skinning kernels: skinning matrices, linear blend skinning (LBS) and dual-quaternion skinning (DQS).

Weights are **sparse**: per vertex ``K`` bone indices ``(V, K)`` and values ``(V, K)``
(non-negative, summing to one; padding slots have weight 0).

:func:`lbs` has two kernels with the same result. The gather kernel blends the ``K`` matrices each
vertex uses (``(Q, V, 3, 4)`` gathered per influence: memory-bound, linear in ``K``); the GEMM
kernel writes LBS as one matrix product over all poses::

    v'_qi = sum_b W_ib M_qb [v_i; 1] = sum_{b, c} M_qb[:, c] U_{i, 4b + c},   U_{i, 4b + c} = W_ib [v_i; 1]_c

i.e. ``(V, 4B) @ (4B, 3Q)`` with the dense weights ``W (V, B)`` folded into ``U``. It does ``B / K`` times
the multiply-adds but runs at BLAS speed: measured (``python -m torchrig.bench.lbs_timing``) 10-50x
faster from 16 poses on, about even at 4-8 and slower for one pose (building ``U`` dominates), so
:func:`lbs` uses it for shared bind vertices and at least ``GEMM_MIN_POSES`` poses.
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchrig.errors import InputError
from torchrig.rotations import matrix_to_dual_quat, quat_conjugate, quat_multiply, quat_rotate

__all__ = [
    "GEMM_MIN_POSES",
    "skinning_transforms",
    "lbs",
    "lbs_gather",
    "lbs_gemm",
    "dqs",
    "check_sparse_weights",
    "top_k_weights",
    "sparse_to_dense",
]


def skinning_transforms(globals_: Tensor, inverse_bind: Tensor, mesh_inverse: Tensor | None = None) -> Tensor:
    """glTF skinning matrices ``inv(mesh global) @ G_j @ IBM_j``.

    Args:
        globals_: ``(..., B, 4, 4)`` global bone transforms of the pose.
        inverse_bind: ``(B, 4, 4)`` inverse bind matrices.
        mesh_inverse: ``(4, 4)`` inverse global transform of the skinned mesh node (identity if None).

    Returns:
        ``(..., B, 4, 4)``: maps bind-space vertices to posed mesh-space vertices.
    """
    if inverse_bind.shape != globals_.shape[-3:]:
        raise InputError(
            f"skinning_transforms: inverse_bind must have shape {tuple(globals_.shape[-3:])}, "
            f"got {tuple(inverse_bind.shape)}"
        )
    m = globals_ @ inverse_bind
    return m if mesh_inverse is None else mesh_inverse @ m


def check_sparse_weights(vertices: Tensor, indices: Tensor, weights: Tensor, num_bones: int) -> None:
    """Raise a ValueError naming the problem unless ``indices``/``weights`` are valid ``(V, K)``."""
    V = vertices.shape[0]
    if vertices.dim() != 2 or vertices.shape[1] != 3:
        raise InputError(f"vertices: expected shape (V, 3), got {tuple(vertices.shape)}")
    if indices.shape != weights.shape or indices.dim() != 2 or indices.shape[0] != V:
        raise InputError(
            f"skin weights: expected indices and weights of shape (V={V}, K), "
            f"got {tuple(indices.shape)} and {tuple(weights.shape)}"
        )
    if indices.numel() and (int(indices.min()) < 0 or int(indices.max()) >= num_bones):
        raise InputError(
            f"skin weights: bone indices must lie in [0, {num_bones}), "
            f"got range [{int(indices.min())}, {int(indices.max())}]"
        )


def _check_transforms(transforms: Tensor) -> None:
    if transforms.dim() < 3 or transforms.shape[-2:] != (4, 4):
        raise InputError(f"transforms: expected shape (..., B, 4, 4), got {tuple(transforms.shape)}")


GEMM_MIN_POSES = 8  # poses from which lbs uses the GEMM kernel (module docstring)


def lbs(vertices: Tensor, transforms: Tensor, indices: Tensor, weights: Tensor) -> Tensor:
    """Linear blend skinning ``v'_i = sum_k w_ik M_{idx_ik} v_i``: :func:`lbs_gemm` for ``(V, 3)`` vertices
    and at least ``GEMM_MIN_POSES`` poses, else :func:`lbs_gather` (same arguments and result).
    """
    Q = transforms[..., 0, 0, 0].numel() if transforms.dim() >= 3 else 0
    if vertices.dim() == 2 and Q >= GEMM_MIN_POSES:
        return lbs_gemm(vertices, transforms, indices, weights)
    return lbs_gather(vertices, transforms, indices, weights)


def lbs_gemm(vertices: Tensor, transforms: Tensor, indices: Tensor, weights: Tensor) -> Tensor:
    """LBS as one GEMM ``(V, 4B) @ (4B, 3Q)`` (module docstring); ``vertices (V, 3)`` shared by all poses.

    Args:
        vertices: ``(V, 3)`` bind-space vertices.
        transforms: ``(..., B, 4, 4)`` skinning matrices (``Q`` = the product of the leading dimensions).
        indices, weights: ``(V, K)`` sparse weights.

    Returns:
        ``(..., V, 3)`` skinned vertices (contiguous).
    """
    _check_transforms(transforms)
    check_sparse_weights(vertices, indices, weights, transforms.shape[-3])
    lead, B, V = transforms.shape[:-3], transforms.shape[-3], vertices.shape[0]
    M = transforms[..., :3, :].reshape(-1, B, 3, 4)  # (Q, B, 3, 4)
    Q = M.shape[0]
    dense = torch.zeros(V, B, dtype=weights.dtype, device=weights.device).scatter_add(1, indices, weights)
    vh = torch.cat([vertices, torch.ones_like(vertices[:, :1])], dim=1)  # (V, 4) homogeneous
    U = (dense.to(vertices.dtype)[:, :, None] * vh[:, None, :]).reshape(V, 4 * B)  # U_{i, 4b+c} = W_ib vh_ic
    out = U @ M.permute(1, 3, 0, 2).reshape(4 * B, Q * 3)  # (V, 3Q)
    return out.reshape(V, Q, 3).transpose(0, 1).contiguous().reshape(*lead, V, 3)


def lbs_gather(vertices: Tensor, transforms: Tensor, indices: Tensor, weights: Tensor) -> Tensor:
    """Linear blend skinning by gathering each vertex's ``K`` matrices.

    Args:
        vertices: ``(V, 3)`` bind-space vertices, or ``(..., V, 3)`` per pose (broadcast against the
            leading dimensions of ``transforms``; e.g. corrective shapes added before skinning).
        transforms: ``(..., B, 4, 4)`` skinning matrices.
        indices: ``(V, K)`` long bone indices.
        weights: ``(V, K)`` weights.

    Returns:
        ``(..., V, 3)`` skinned vertices.
    """
    _check_transforms(transforms)
    if vertices.dim() < 2 or vertices.shape[-1] != 3:
        raise InputError(f"vertices: expected shape (V, 3) or (..., V, 3), got {tuple(vertices.shape)}")
    bind = vertices if vertices.dim() == 2 else vertices.new_empty(vertices.shape[-2:])  # shape check only
    check_sparse_weights(bind, indices, weights, transforms.shape[-3])
    # 1. blend the top 3x4 rows of the K gathered matrices: A_i = sum_k w_ik M_idx_ik  (..., V, 3, 4)
    m = transforms[..., :3, :]
    blended = None
    for k in range(indices.shape[1]):
        term = m.index_select(-3, indices[:, k]) * weights[:, k, None, None]
        blended = term if blended is None else blended + term
    # 2. apply: A_i [v_i; 1]  (..., V, 3)
    return (blended[..., :3] @ vertices[..., None])[..., 0] + blended[..., 3]


def dqs(vertices: Tensor, transforms: Tensor, indices: Tensor, weights: Tensor) -> Tensor:
    """Dual-quaternion skinning (Kavan et al. 2008) of the rigid part of the skinning matrices.

    Each influence's dual quaternion is sign-aligned with the vertex's first influence before
    blending (shortest path), the blend is normalised, then applied. Scale in ``transforms``
    is ignored (DQS blends rigid motions); shapes as in :func:`lbs`.

    Returns:
        ``(..., V, 3)`` skinned vertices.
    """
    _check_transforms(transforms)
    check_sparse_weights(vertices, indices, weights, transforms.shape[-3])
    # 1. dual quaternions of every bone  (..., B, 4) x 2
    real, dual = matrix_to_dual_quat(transforms)
    # 2. gather, sign-align to the first influence, blend  (..., V, 4) x 2
    r0 = real.index_select(-2, indices[:, 0])
    br = torch.zeros_like(r0)
    bd = torch.zeros_like(r0)
    for k in range(indices.shape[1]):
        rk, dk = real.index_select(-2, indices[:, k]), dual.index_select(-2, indices[:, k])
        sign = torch.where((rk * r0).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(rk)
        w = weights[:, k, None] * sign
        br = br + w * rk
        bd = bd + w * dk
    # 3. normalise (Kavan: divide by |real|, drop the dual part along real) and apply
    n = torch.linalg.norm(br, dim=-1, keepdim=True).clamp(min=1e-12)
    br, bd = br / n, bd / n
    bd = bd - (br * bd).sum(-1, keepdim=True) * br
    t = 2.0 * quat_multiply(bd, quat_conjugate(br))[..., :3]
    return quat_rotate(br, vertices) + t


def top_k_weights(dense: Tensor, k: int, eps: float = 0.0) -> tuple[Tensor, Tensor]:
    """Keep the ``k`` largest weights per row of ``(V, B)`` and renormalise: ``(V, k)`` indices, values.

    Rows whose kept weights sum to zero get all weight on their largest entry.
    """
    if dense.dim() != 2:
        raise InputError(f"top_k_weights: expected shape (V, B), got {tuple(dense.shape)}")
    k = min(k, dense.shape[1])
    values, indices = torch.topk(dense.clamp(min=0), k, dim=1)
    values = torch.where(values > eps, values, torch.zeros_like(values))
    s = values.sum(1, keepdim=True)
    fallback = torch.zeros_like(values)
    fallback[:, 0] = 1.0
    values = torch.where(s > 0, values / s.clamp(min=1e-30), fallback)
    return indices, values


def sparse_to_dense(indices: Tensor, weights: Tensor, num_bones: int) -> Tensor:
    """Dense ``(V, B)`` weights from sparse ``(V, K)`` indices and values (duplicates add up)."""
    out = torch.zeros(indices.shape[0], num_bones, dtype=weights.dtype, device=weights.device)
    return out.scatter_add(1, indices, weights)
