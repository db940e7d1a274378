"""Closed-form similarity (or rigid) transform between point sets: Umeyama 1991 / Horn 1987.

Used to initialise a newly inserted helper bone: per pose, the similarity that best maps the
region's bind-pose vertices onto their target positions.
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchrig.errors import InputError
from torchrig.rotations import umeyama

__all__ = ["similarity_transform"]


def similarity_transform(
    src: Tensor,
    dst: Tensor,
    weights: Tensor | None = None,
    with_scale: bool = True,
) -> tuple[Tensor, Tensor, Tensor]:
    """Least-squares ``s, R, t`` minimising ``sum_n w_n ||dst_n - (s R src_n + t)||^2`` (batched).

    Umeyama (1991): with weighted means ``mu_s, mu_d``, cross-covariance
    ``Sigma = sum_n w_n (dst_n - mu_d)(src_n - mu_s)^T / sum w = U D V^T`` and
    ``E = diag(1, 1, det(U) det(V))`` (no reflection),
    ``R = U E V^T``, ``s = tr(D E) / var_s`` with ``var_s = sum_n w_n |src_n - mu_s|^2 / sum w``,
    ``t = mu_d - s R mu_s``. With ``with_scale=False``, ``s = 1`` (Kabsch / Horn rigid fit).
    The closed form is :func:`torchrig.rotations.umeyama`; this splits its ``(..., 4, 4)``
    result into the factors.

    Args:
        src: ``(..., N, 3)`` source points.
        dst: ``(..., N, 3)`` destination points (broadcast against ``src``).
        weights: optional ``(..., N)`` non-negative point weights (broadcast), default all 1.
        with_scale: estimate the scale (similarity) or fix it to 1 (rigid).

    Returns:
        ``scale (...)``, ``R (..., 3, 3)`` proper rotations, ``t (..., 3)``.
    """
    if src.shape[-1] != 3 or dst.shape[-1] != 3 or src.dim() < 2 or dst.dim() < 2:
        raise InputError(
            f"similarity_transform: src and dst must be (..., N, 3), got {tuple(src.shape)} and {tuple(dst.shape)}"
        )
    if src.shape[-2] != dst.shape[-2]:
        raise InputError(
            f"similarity_transform: src and dst need the same N, got {tuple(src.shape)} and {tuple(dst.shape)}"
        )
    N = src.shape[-2]
    if weights is not None:
        if weights.shape[-1] != N:
            raise InputError(f"similarity_transform: weights must be (..., {N}), got {tuple(weights.shape)}")
        if bool((weights < 0).any()):
            raise InputError("similarity_transform: weights must be non-negative")
        weights = weights.to(src)
    # the closed form lives in torchrig.rotations.umeyama (one implementation of the math);
    # here it is split into the factors: m[:3, :3] = s R with s >= 0 (tr(D E) >= 0), columns of norm s
    m = umeyama(src, dst, weights, with_scale=with_scale)
    sR, t = m[..., :3, :3], m[..., :3, 3]
    scale = torch.linalg.norm(sR, dim=-2).mean(-1)
    ok = (scale > torch.finfo(src.dtype).eps)[..., None, None]  # degenerate (coincident) points: R = I
    eye = torch.eye(3, dtype=src.dtype, device=src.device).expand(sR.shape)
    R = torch.where(ok, sR / scale.clamp(min=torch.finfo(src.dtype).tiny)[..., None, None], eye)
    if not with_scale:
        scale = torch.ones_like(scale)
    return scale, R, t
