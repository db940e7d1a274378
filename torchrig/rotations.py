"""Rotation math: quaternions, matrices, rotation vectors, TRS transforms, dual quaternions.

Every function is pure and batched over any number of leading dimensions ``...``; float32
and float64 both work and gradients stay finite at the identity and at 180 degrees.

Conventions (one for the whole package):

- quaternions are ``(x, y, z, w)`` (glTF order), Hamilton product, unit norm, acting on
  column vectors: ``v' = q v q*``;
- a rotation vector (axis-angle) is ``axis * angle`` in radians, shape ``(..., 3)``;
- transforms are ``(..., 4, 4)`` homogeneous matrices and a TRS transform is ``T @ R @ S``;
- "canonical" quaternions have ``w >= 0`` (``q`` and ``-q`` are the same rotation).

No other module of torchrig reimplements any of this.
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchrig.errors import InputError

__all__ = [
    "quat_identity",
    "quat_normalize",
    "quat_standardize",
    "quat_conjugate",
    "quat_multiply",
    "quat_rotate",
    "quat_to_matrix",
    "matrix_to_quat",
    "rotvec_to_quat",
    "quat_to_rotvec",
    "axis_angle_to_quat",
    "quat_slerp",
    "quat_angle",
    "random_quat",
    "swing_twist",
    "trs_to_matrix",
    "matrix_to_trs",
    "matrix_to_dual_quat",
    "dual_quat_to_matrix",
    "transform_points",
    "umeyama",
]

_SMALL = 1e-6


def _check_last(x: Tensor, n: int, name: str) -> None:
    if x.shape[-1] != n:
        raise InputError(f"{name}: expected shape (..., {n}), got {tuple(x.shape)}")


def quat_identity(*shape: int, dtype: torch.dtype = torch.float32, device=None) -> Tensor:
    """Identity quaternions ``(0, 0, 0, 1)`` of shape ``(*shape, 4)``."""
    q = torch.zeros(*shape, 4, dtype=dtype, device=device)
    q[..., 3] = 1.0
    return q


def quat_normalize(q: Tensor, eps: float = 1e-12) -> Tensor:
    """Unit quaternions ``(..., 4)``; a zero quaternion stays finite (returns ~0)."""
    _check_last(q, 4, "quat_normalize")
    return q / torch.sqrt((q * q).sum(-1, keepdim=True) + eps)


def quat_standardize(q: Tensor) -> Tensor:
    """The representative with ``w >= 0`` of each quaternion ``(..., 4)``."""
    _check_last(q, 4, "quat_standardize")
    return torch.where(q[..., 3:4] < 0, -q, q)


def quat_conjugate(q: Tensor) -> Tensor:
    """Conjugate ``(-x, -y, -z, w)`` of ``(..., 4)``: the inverse of a unit quaternion."""
    _check_last(q, 4, "quat_conjugate")
    return torch.cat([-q[..., :3], q[..., 3:]], dim=-1)


def quat_multiply(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product ``a * b`` of ``(..., 4)`` quaternions (broadcasting): rotate by b, then a."""
    _check_last(a, 4, "quat_multiply(a)")
    _check_last(b, 4, "quat_multiply(b)")
    ax, ay, az, aw = a.unbind(-1)
    bx, by, bz, bw = b.unbind(-1)
    return torch.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        dim=-1,
    )


def quat_rotate(q: Tensor, v: Tensor) -> Tensor:
    """Rotate vectors ``v (..., 3)`` by unit quaternions ``q (..., 4)`` (broadcasting)."""
    _check_last(q, 4, "quat_rotate(q)")
    _check_last(v, 3, "quat_rotate(v)")
    shape = torch.broadcast_shapes(q.shape[:-1], v.shape[:-1])
    q, v = q.expand(shape + (4,)), v.expand(shape + (3,))
    u, w = q[..., :3], q[..., 3:]
    # v' = v + 2w (u x v) + 2 u x (u x v)
    uv = torch.cross(u, v, dim=-1)
    return v + 2.0 * (w * uv + torch.cross(u, uv, dim=-1))


def quat_to_matrix(q: Tensor) -> Tensor:
    """Rotation matrices ``(..., 3, 3)`` of quaternions ``(..., 4)`` (normalised first)."""
    _check_last(q, 4, "quat_to_matrix")
    x, y, z, w = quat_normalize(q).unbind(-1)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    m = torch.stack(
        [
            1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
            2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
            2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
        ],
        dim=-1,
    )  # fmt: skip
    return m.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(m: Tensor) -> Tensor:
    """Canonical (``w >= 0``) unit quaternions ``(..., 4)`` of rotation matrices ``(..., 3, 3)``.

    Shepperd's method: of the four algebraically equal formulas, use per element the one
    whose divisor is largest, so the result and its gradient are finite for any rotation.
    """
    if m.shape[-2:] != (3, 3):
        raise InputError(f"matrix_to_quat: expected shape (..., 3, 3), got {tuple(m.shape)}")
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    # 4*|component|^2 for (x, y, z, w)
    sq = torch.stack([1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22, 1 + m00 + m11 + m22], -1)
    r = torch.sqrt(torch.clamp(sq, min=_SMALL))  # 2*|component|, clamped away from 0
    # candidate quaternions, each row scaled by 2*component (row i is exact when i is largest)
    cand = torch.stack(
        [
            torch.stack([r[..., 0] ** 2, m01 + m10, m02 + m20, m21 - m12], -1),
            torch.stack([m01 + m10, r[..., 1] ** 2, m12 + m21, m02 - m20], -1),
            torch.stack([m02 + m20, m12 + m21, r[..., 2] ** 2, m10 - m01], -1),
            torch.stack([m21 - m12, m02 - m20, m10 - m01, r[..., 3] ** 2], -1),
        ],
        dim=-2,
    ) / (2.0 * r[..., None])
    best = sq.argmax(-1)
    q = torch.gather(cand, -2, best[..., None, None].expand(best.shape + (1, 4))).squeeze(-2)
    return quat_standardize(quat_normalize(q))


def rotvec_to_quat(v: Tensor) -> Tensor:
    """Unit quaternions ``(..., 4)`` of rotation vectors ``v = axis * angle (..., 3)``.

    ``q = (sin(t/2) v/t, cos(t/2))``; a Taylor expansion of ``sin(t/2)/t`` near ``t = 0``
    keeps the gradient finite at the identity.
    """
    _check_last(v, 3, "rotvec_to_quat")
    t2 = (v * v).sum(-1, keepdim=True)
    small = t2 < 1e-8
    t = torch.sqrt(torch.where(small, torch.ones_like(t2), t2))
    half_sinc = torch.where(small, 0.5 - t2 / 48.0, torch.sin(0.5 * t) / t)
    cos = torch.where(small, 1.0 - t2 / 8.0, torch.cos(0.5 * t))
    return torch.cat([v * half_sinc, cos], dim=-1)


def quat_to_rotvec(q: Tensor) -> Tensor:
    """Rotation vectors ``(..., 3)`` (angle in ``[0, pi]``) of unit quaternions ``(..., 4)``.

    Inverse of :func:`rotvec_to_quat` on canonical quaternions. Finite gradient at the identity
    (Taylor branch) and at 180 degrees (``atan2`` is smooth there).
    """
    _check_last(q, 4, "quat_to_rotvec")
    q = quat_standardize(q)
    u, w = q[..., :3], q[..., 3:]
    s2 = (u * u).sum(-1, keepdim=True)
    small = s2 < 1e-8
    s = torch.sqrt(torch.where(small, torch.ones_like(s2), s2))
    angle_over_s = torch.where(
        small,
        2.0 / w.clamp(min=_SMALL) * (1.0 - s2 / (3.0 * w.clamp(min=_SMALL) ** 2)),
        2.0 * torch.atan2(s, w) / s,
    )
    return u * angle_over_s


def axis_angle_to_quat(axis: Tensor, angle: Tensor) -> Tensor:
    """Quaternions ``(..., 4)`` from axes ``(..., 3)`` (normalised here) and angles ``(...)``."""
    _check_last(axis, 3, "axis_angle_to_quat")
    axis = axis / torch.linalg.norm(axis, dim=-1, keepdim=True).clamp(min=1e-12)
    half = 0.5 * angle[..., None]
    return torch.cat([axis * torch.sin(half), torch.cos(half)], dim=-1)


def quat_angle(a: Tensor, b: Tensor | None = None) -> Tensor:
    """Geodesic angle in ``[0, pi]`` between rotations ``a`` and ``b`` (or from identity): ``(...)``."""
    _check_last(a, 4, "quat_angle")
    rel = a if b is None else quat_multiply(quat_conjugate(a), b)
    # 2 atan2(|u|, |w|) rather than 2 acos(|w|): accurate for small angles and a finite gradient
    # (zero, a subgradient) at the identity, where acos' derivative is infinite
    return 2.0 * torch.atan2(torch.linalg.norm(rel[..., :3], dim=-1), rel[..., 3].abs())


def quat_slerp(a: Tensor, b: Tensor, t: Tensor | float) -> Tensor:
    """Spherical interpolation from ``a`` to ``b`` (``(..., 4)``) at ``t`` (broadcast), shortest arc."""
    a, b = quat_normalize(a), quat_normalize(b)
    t = torch.as_tensor(t, dtype=a.dtype, device=a.device)
    b = torch.where((a * b).sum(-1, keepdim=True) < 0, -b, b)
    rel = quat_multiply(quat_conjugate(a), b)
    return quat_multiply(a, rotvec_to_quat(quat_to_rotvec(rel) * t[..., None]))


def random_quat(
    *shape: int,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float32,
    device=None,
) -> Tensor:
    """Uniformly distributed (Haar) random rotations ``(*shape, 4)``, canonical (Shoemake 1992)."""
    u = torch.rand(*shape, 3, generator=generator, dtype=torch.float64, device=device)
    a, b = torch.sqrt(1 - u[..., 0]), torch.sqrt(u[..., 0])
    t1, t2 = 2 * torch.pi * u[..., 1], 2 * torch.pi * u[..., 2]
    q = torch.stack([a * torch.sin(t1), a * torch.cos(t1), b * torch.sin(t2), b * torch.cos(t2)], -1)
    return quat_standardize(q).to(dtype)


def swing_twist(q: Tensor, axis: Tensor) -> tuple[Tensor, Tensor]:
    """Decompose ``q = swing * twist`` about a unit ``axis`` (broadcast to ``(..., 3)``).

    Returns ``(swing_angle (...), twist_angle (...))``: the swing angle in ``[0, pi]`` is the
    rotation of the axis itself, the twist angle in ``(-pi, pi]`` the signed rotation about it.
    """
    _check_last(q, 4, "swing_twist(q)")
    _check_last(axis, 3, "swing_twist(axis)")
    q = quat_standardize(quat_normalize(q))
    axis = axis / torch.linalg.norm(axis, dim=-1, keepdim=True)
    proj = (q[..., :3] * axis).sum(-1)
    twist_angle = 2.0 * torch.atan2(proj, q[..., 3])
    twist_angle = torch.pi - torch.remainder(torch.pi - twist_angle, 2 * torch.pi)  # into (-pi, pi]
    moved = quat_rotate(q, axis.expand(q.shape[:-1] + (3,)))
    # atan2(|a x m|, a . m) rather than acos(a . m): finite gradient at zero and 180-degree swing
    sin = torch.linalg.norm(torch.cross(axis.expand_as(moved), moved, dim=-1), dim=-1)
    return torch.atan2(sin, (moved * axis).sum(-1)), twist_angle


def trs_to_matrix(t: Tensor, q: Tensor, s: Tensor | None = None) -> Tensor:
    """Homogeneous ``T @ R @ S`` of ``(..., 3)``, ``(..., 4)``, ``(..., 3)`` (broadcast): ``(..., 4, 4)``."""
    _check_last(t, 3, "trs_to_matrix(t)")
    r = quat_to_matrix(q)
    if s is not None:
        _check_last(s, 3, "trs_to_matrix(s)")
        r = r * s[..., None, :]  # scale the columns: R @ diag(s)
    shape = torch.broadcast_shapes(r.shape[:-2], t.shape[:-1])
    top = torch.cat([r.expand(shape + (3, 3)), t.expand(shape + (3,))[..., None]], dim=-1)
    bottom = torch.zeros(shape + (1, 4), dtype=top.dtype, device=top.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def matrix_to_trs(m: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Split ``(..., 4, 4)`` affine transforms into ``t (..., 3)``, ``q (..., 4)``, ``s (..., 3)``.

    Exact for ``T @ R @ S`` with positive scales (``s`` = column norms of the linear part,
    ``R`` = the columns divided by them); a shear is not representable and is projected away.
    """
    if m.shape[-2:] != (4, 4):
        raise InputError(f"matrix_to_trs: expected shape (..., 4, 4), got {tuple(m.shape)}")
    a = m[..., :3, :3]
    s = torch.linalg.norm(a, dim=-2)
    return m[..., :3, 3], matrix_to_quat(a / s[..., None, :].clamp(min=1e-12)), s


def transform_points(m: Tensor, p: Tensor) -> Tensor:
    """Apply ``(..., 4, 4)`` transforms to points ``(..., 3)`` (broadcasting): ``(..., 3)``."""
    _check_last(p, 3, "transform_points")
    return (m[..., :3, :3] @ p[..., None])[..., 0] + m[..., :3, 3]


def matrix_to_dual_quat(m: Tensor) -> tuple[Tensor, Tensor]:
    """Unit dual quaternions ``(real (..., 4), dual (..., 4))`` of rigid ``(..., 4, 4)`` transforms.

    ``dual = 0.5 * (t, 0) * real``; a scale in ``m`` is discarded (columns are normalised).
    """
    _, r, _ = matrix_to_trs(m)
    t = torch.cat([m[..., :3, 3], torch.zeros_like(m[..., :1, 3])], dim=-1)
    return r, 0.5 * quat_multiply(t, r)


def dual_quat_to_matrix(real: Tensor, dual: Tensor) -> Tensor:
    """Rigid ``(..., 4, 4)`` transforms of (not necessarily unit) dual quaternions ``(..., 4)``.

    The dual quaternion is normalised first (Kavan et al. 2008): ``t = 2 dual * conj(real)``
    after dividing both parts by ``|real|`` and removing the part of ``dual`` along ``real``.
    """
    n = torch.linalg.norm(real, dim=-1, keepdim=True).clamp(min=1e-12)
    real, dual = real / n, dual / n
    dual = dual - (real * dual).sum(-1, keepdim=True) * real
    t = 2.0 * quat_multiply(dual, quat_conjugate(real))[..., :3]
    return trs_to_matrix(t, real)


def umeyama(source: Tensor, target: Tensor, weights: Tensor | None = None, with_scale: bool = True) -> Tensor:
    """Least-squares similarity ``T @ R @ (c I)`` mapping ``source`` points onto ``target`` (Umeyama 1991).

    Minimises ``sum_n w_n |c R s_n + t - d_n|^2`` in closed form; ``with_scale=False`` gives the rigid
    Kabsch / Horn estimate (``c = 1``). ``R`` is a proper rotation (reflections are corrected).

    Args:
        source, target: ``(..., N, 3)`` corresponding points (broadcast), ``N >= 3`` not collinear.
        weights: optional ``(..., N)`` non-negative weights (default uniform).
        with_scale: estimate the uniform scale ``c`` too.

    Returns:
        ``(..., 4, 4)`` transforms.
    """
    _check_last(source, 3, "umeyama(source)")
    _check_last(target, 3, "umeyama(target)")
    shape = torch.broadcast_shapes(source.shape, target.shape)
    source, target = source.expand(shape), target.expand(shape)
    if weights is None:
        weights = torch.ones(shape[:-1], dtype=source.dtype, device=source.device)
    w = (weights / weights.sum(-1, keepdim=True).clamp(min=1e-30))[..., None]  # (..., N, 1)
    mu_s, mu_t = (w * source).sum(-2), (w * target).sum(-2)
    ds, dt = source - mu_s[..., None, :], target - mu_t[..., None, :]
    cov = (w * dt).transpose(-1, -2) @ ds  # (..., 3, 3) = sum_n w_n dt_n ds_n^T
    u, sv, vh = torch.linalg.svd(cov)
    d = torch.ones_like(sv)
    d[..., 2] = torch.sign(torch.linalg.det(u) * torch.linalg.det(vh))
    d = torch.where(d == 0, torch.ones_like(d), d)
    r = u @ (d[..., :, None] * vh)  # U diag(1, 1, det) V^T
    if with_scale:
        var_s = (w[..., 0] * (ds * ds).sum(-1)).sum(-1)
        c = (sv * d).sum(-1) / var_s.clamp(min=1e-30)
        r = r * c[..., None, None]
    t = mu_t - (r @ mu_s[..., None])[..., 0]
    top = torch.cat([r, t[..., None]], dim=-1)
    bottom = torch.zeros(top.shape[:-2] + (1, 4), dtype=top.dtype, device=top.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)
