"""Uniform rotations: the incremental SO(3) grid and in-limit joint sampling (step 1 of the sampling stage).

Uniform grid on SO(3) (:func:`so3_grid`)
-----------------------------------------
The incremental Hopf-fibration grid of Yershova et al. 2010. Hopf coordinates ``(theta, phi, psi)``
(a point of S^2 and a position on the fibre circle) give ``q = (cos(theta/2) cos(psi/2),
cos(theta/2) sin(psi/2), sin(theta/2) cos(phi + psi/2), sin(theta/2) sin(phi + psi/2))`` (w, x, y, z),
and the Haar measure of SO(3) is the product of the uniform measures on S^2 and on the circle. Level
``l`` of the grid is the product of the HEALPix pixelisation of S^2 with ``N_side = 2^l`` (12 4^l
equal-area cells) and ``6 2^l`` intervals of ``psi``: ``72 8^l`` cells, each of which has 8 children at
level ``l + 1`` (4 nested HEALPix sub-pixels x 2 half intervals). The sequence lists the cell centres of
level 0, then level 1, and so on; within a level, cell ``k`` lies in base cell ``k mod 72`` (base cells
in farthest-point order) and the base-8 digits of ``k // 72``, least significant first, pick the child
at each depth (children in the order of a 3-D van der Corput sequence, XOR-shifted per base cell and
depth so that a partial level takes different octants in different cells). So every prefix visits the
coarse cells before refining any of them: ``so3_grid(m)`` is the first ``m`` rows of ``so3_grid(n)``
and is well spread for every ``m``: in our checks up to ``m = 5000`` the minimum pairwise distance
stays above ``1.4 m^(-1/3)`` rad (random rotations: ``0.2 .. 1 m^(-1/3)``), the covering radius is
25-30 % smaller than that of random rotations, and complete levels (72, 648, ... rotations) have
second moments ``mean(q q^T) = I/4`` exactly, as the Haar measure.

The joint sampler below does not filter this grid: a joint's range of motion can be a tiny part of
SO(3), and the map below reaches any range at no cost with the same uniformity.

In-limit rotations (:func:`sample_joint_rotations`)
---------------------------------------------------
A joint's range of motion is a swing cone of half-angle ``c`` about its twist axis ``a`` and a twist
interval ``[t_min, t_max]`` (:class:`~torchrig.skeleton.JointLimits`), relative to rest. Swing-twist
coordinates about ``a`` *are* Hopf coordinates (the map ``r -> r a`` is the fibration SO(3) -> S^2 whose
fibres are the twists about ``a``), so the Haar measure restricted to the limits is exactly the uniform
measure on the spherical cap of the swing direction ``d = r a`` times the uniform measure on the twist
interval. Instead of rejecting grid points outside the limits (hopeless for a small cone) the sampler
therefore *maps* a low-discrepancy sequence of the unit cube onto the limits, measure-preservingly:

- ``(u0, u1)`` -> the unit disk by the concentric map of Shirley and Chiu 1997 (area-preserving, low
  distortion, no singularity at the centre) -> the cap by the Lambert azimuthal map
  ``sin(alpha/2) = rho sin(c/2)`` (area-preserving; ``alpha`` the swing angle, ``rho`` the disk radius);
- ``u2`` -> twist ``tau = t_min + u2 (t_max - t_min)``;
- ``r = swing(alpha about (cos beta) e2 - (sin beta) e1) * twist(tau about a)``, the local rotation
  ``rest * r`` (``skeleton.from_relative``).

The sequence of a joint's samples is the Halton sequence in bases 2, 3, 5 (:func:`halton`): incremental,
each coordinate exactly stratified at every power of its base (the twist angles of any prefix are evenly
spread, the swing directions balanced). At the sizes of step 1 (tens of samples) it matches the
minimum distance of the best Kronecker sequence through this map and has a smaller covering radius;
Roberts' R_3 (golden-ratio Kronecker) wins on minimum distance only past ~60 samples but its second
coordinate (0.671 ~ 2/3) clusters badly in short prefixes. Multi-joint candidates need 3m coordinates,
where Halton's large bases correlate: they use the ``3m``-dimensional Kronecker sequence R_3m
(:func:`kronecker`), joint ``g_k`` taking coordinates ``3k .. 3k+2``. :func:`random_poses` maps i.i.d.
uniform cube points the same way: exactly uniform in the limits.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from torchrig.errors import InputError
from torchrig.rotations import quat_identity, quat_multiply, quat_standardize
from torchrig.skeleton import Skeleton

__all__ = [
    "so3_grid",
    "halton",
    "kronecker",
    "sample_joint_rotations",
    "per_joint_samples",
    "random_poses",
    "stratified_poses",
]


# ------------------------------------------------------------------------------------------------
# Uniform incremental grid on SO(3) (Yershova et al. 2010)
# ------------------------------------------------------------------------------------------------
_JRLL = torch.tensor([2, 2, 2, 2, 3, 3, 3, 3, 4, 4, 4, 4])  # HEALPix base-pixel ring / longitude
_JPLL = torch.tensor([1, 3, 5, 7, 0, 2, 4, 6, 1, 3, 5, 7])
# child order of a cell (x bit, y bit, psi bit): the first 8 points of a 3-D van der Corput sequence
_CHILDREN = torch.tensor([[0, 0, 0], [1, 1, 1], [1, 0, 0], [0, 1, 1], [0, 0, 1], [1, 1, 0], [1, 0, 1], [0, 1, 0]])


def _healpix_nest_z_phi(face: Tensor, ix: Tensor, iy: Tensor, nside: int) -> tuple[Tensor, Tensor]:
    """Centre ``(z = cos(theta), phi)`` of nested HEALPix pixels ``(face, ix, iy)`` (Gorski et al. 2005)."""
    jr = _JRLL[face] * nside - ix - iy - 1  # ring index, 1 .. 4 nside - 1
    north, south = jr < nside, jr > 3 * nside
    nr = torch.where(north, jr, torch.where(south, 4 * nside - jr, torch.full_like(jr, nside)))
    nr_f = nr.double()
    z = torch.where(
        north,
        1 - nr_f**2 / (3 * nside**2),
        torch.where(south, nr_f**2 / (3 * nside**2) - 1, (2 * nside - jr).double() * 2 / (3 * nside)),
    )
    kshift = torch.where(north | south, torch.zeros_like(jr), (jr - nside) & 1)
    jp = (_JPLL[face] * nr + ix - iy + 1 + kshift) // 2
    jp = torch.where(jp > 4 * nside, jp - 4 * nside, jp)
    jp = torch.where(jp < 1, jp + 4 * nside, jp)
    phi = (jp.double() - (kshift.double() + 1) * 0.5) * (math.pi / 2) / nr_f
    return z, phi


def _hopf_quat(z: Tensor, phi: Tensor, psi: Tensor) -> Tensor:
    """Canonical xyzw quaternions of Hopf coordinates (``z = cos(theta)``, ``phi``, ``psi``)."""
    c, s = torch.sqrt(((1 + z) / 2).clamp(min=0)), torch.sqrt(((1 - z) / 2).clamp(min=0))
    q = torch.stack(
        [c * torch.sin(psi / 2), s * torch.cos(phi + psi / 2), s * torch.sin(phi + psi / 2), c * torch.cos(psi / 2)],
        dim=-1,
    )
    return quat_standardize(q)


def _base_cell_order() -> Tensor:
    """The 72 level-0 cells (HEALPix face x 6 psi intervals) in greedy farthest-point order."""
    cells = torch.arange(72)
    z, phi = _healpix_nest_z_phi(cells // 6, torch.zeros(72, dtype=torch.long), torch.zeros(72, dtype=torch.long), 1)
    q = _hopf_quat(z, phi, (cells % 6 + 0.5) * (2 * math.pi / 6))
    dist = 2 * torch.acos((q @ q.T).abs().clamp(max=1))
    order, mind = [0], dist[0].clone()
    for _ in range(71):
        i = int(mind.argmax())
        order.append(i)
        mind = torch.minimum(mind, dist[i])
    return torch.tensor(order)


_BASE_ORDER: Tensor | None = None


def so3_grid(n: int, dtype: torch.dtype = torch.float64) -> Tensor:
    """The first ``n`` rotations of the incremental Hopf-fibration grid on SO(3): ``(n, 4)``.

    Deterministic, uniform (Haar) and incremental: ``so3_grid(m) == so3_grid(n)[:m]`` for ``m < n``,
    well spread for every ``m`` (see the module docstring). Canonical (``w >= 0``) xyzw quaternions.
    """
    global _BASE_ORDER
    if n < 0:
        raise InputError(f"so3_grid: n must be >= 0, got {n}")
    if _BASE_ORDER is None:
        _BASE_ORDER = _base_cell_order()
    out, level = [], 0
    while sum(x.shape[0] for x in out) < n:
        take = min(72 * 8**level, n - sum(x.shape[0] for x in out))
        k = torch.arange(take)
        base, m = _BASE_ORDER[k % 72], k // 72
        face, ip = base // 6, base % 6
        ix, iy = torch.zeros_like(k), torch.zeros_like(k)
        for depth in range(level):  # least significant digit = coarsest child
            # digital shift per base cell and depth (XOR keeps the order's balance): partial levels
            # then take different octants in different cells instead of the same corner everywhere
            child = _CHILDREN[m % 8] ^ _CHILDREN[(k % 72 + 3 * depth) % 8]
            m = m // 8
            ix, iy, ip = 2 * ix + child[:, 0], 2 * iy + child[:, 1], 2 * ip + child[:, 2]
        z, phi = _healpix_nest_z_phi(face, ix, iy, 2**level)
        out.append(_hopf_quat(z, phi, (ip.double() + 0.5) * (2 * math.pi / (6 * 2**level))))
        level += 1
    return torch.cat(out).to(dtype) if out else torch.zeros(0, 4, dtype=dtype)


# ------------------------------------------------------------------------------------------------
# Low-discrepancy sequence and the measure-preserving map onto joint limits
# ------------------------------------------------------------------------------------------------
_PRIMES = (2, 3, 5, 7, 11, 13, 17, 19, 23, 29, 31, 37)


def _check_sequence(name: str, n: int, dim: int, start: int, shift: Tensor | None) -> Tensor | None:
    if n < 0 or dim < 1 or start < 0:
        raise InputError(f"{name}: need n >= 0, dim >= 1, start >= 0; got n={n}, dim={dim}, start={start}")
    if shift is not None and tuple(shift.shape) != (dim,):
        raise InputError(f"{name}: shift must have shape ({dim},), got {tuple(shift.shape)}")
    return None if shift is None else shift.to(torch.float64)


def halton(n: int, dim: int = 3, start: int = 0, shift: Tensor | None = None) -> Tensor:
    """Points ``start + 1 .. start + n`` of the Halton sequence in ``[0, 1)^dim``: ``(n, dim)`` float64.

    Coordinate ``i`` is the radical inverse of the index in the ``i``-th prime base (``dim <= 12``), so each
    coordinate is stratified exactly at every power of its base. Point 0 (the origin) is skipped. A
    ``(dim,)`` ``shift`` adds a Cranley-Patterson rotation ``frac(u + shift)``.
    """
    shift = _check_sequence("halton", n, dim, start, shift)
    if dim > len(_PRIMES):
        raise InputError(f"halton: dim must be <= {len(_PRIMES)}, got {dim}")
    k = torch.arange(start + 1, start + n + 1, dtype=torch.long)
    out = torch.zeros(n, dim, dtype=torch.float64)
    for i, base in enumerate(_PRIMES[:dim]):
        rest, scale = k.clone(), 1.0 / base
        while bool((rest > 0).any()):
            out[:, i] += (rest % base).double() * scale
            rest, scale = rest // base, scale / base
    return out if shift is None else torch.remainder(out + shift, 1.0)


def kronecker(n: int, dim: int, start: int = 0, shift: Tensor | None = None) -> Tensor:
    """Points ``start + 1 .. start + n`` of Roberts' R_d sequence in ``[0, 1)^dim``: ``(n, dim)`` float64.

    ``u_k = frac(s + k g)``, ``g_i = phi_d^-(i + 1)``, ``phi_d^(d+1) = phi_d + 1`` (the generalised golden
    ratio): low-discrepancy in any dimension with large minimum distances; ``s = 1/2`` unless a ``(dim,)``
    ``shift`` is given (a Cranley-Patterson rotation: still uniform and low-discrepancy).
    """
    shift = _check_sequence("kronecker", n, dim, start, shift)
    x = 2.0
    for _ in range(80):  # fixed point of x = (1 + x)^(1/(d+1)), converges fast
        x = (1.0 + x) ** (1.0 / (dim + 1))
    g = x ** -torch.arange(1, dim + 1, dtype=torch.float64)
    s = torch.full((dim,), 0.5, dtype=torch.float64) if shift is None else shift
    k = torch.arange(start + 1, start + n + 1, dtype=torch.float64)[:, None]
    return torch.remainder(s + k * g, 1.0)


@dataclass
class _Limits:
    """Per-joint limits in float64, ready for :meth:`relative`: twist axis and a frame ``(e1, e2, a)``."""

    axis: Tensor  # (J, 3)
    e1: Tensor  # (J, 3)
    e2: Tensor  # (J, 3)
    sin_half_cone: Tensor  # (J,) sin(c / 2), c clamped to [0, pi]
    cone: Tensor  # (J,)
    tmin: Tensor  # (J,)
    tmax: Tensor  # (J,)

    @classmethod
    def of(cls, skeleton: Skeleton) -> _Limits:
        lim = skeleton.limits
        a = lim.twist_axis.to(torch.float64)
        J = skeleton.num_joints
        for name, t in [
            ("twist_axis", a),
            ("swing", lim.swing),
            ("twist_min", lim.twist_min),
            ("twist_max", lim.twist_max),
        ]:
            if tuple(t.shape) != ((J, 3) if name == "twist_axis" else (J,)):
                raise InputError(f"skeleton.limits.{name}: expected {J} joints, got shape {tuple(t.shape)}")
        norm = torch.linalg.norm(a, dim=-1, keepdim=True)
        if bool((norm < 1e-9).any()):
            raise InputError(
                f"skeleton.limits.twist_axis: zero axis for joints {torch.nonzero(norm[:, 0] < 1e-9)[:, 0].tolist()}"
            )
        a = a / norm
        cone = lim.swing.to(torch.float64).clamp(0, math.pi)
        tmin = lim.twist_min.to(torch.float64).clamp(-math.pi, math.pi)
        tmax = lim.twist_max.to(torch.float64).clamp(-math.pi, math.pi)
        bad = torch.nonzero(tmin > tmax)[:, 0].tolist()
        if bad:
            raise InputError(
                f"skeleton.limits: twist_min > twist_max for joints {[skeleton.names[j] for j in bad]} "
                f"(got {tmin[bad].tolist()} > {tmax[bad].tolist()})"
            )
        # e1: the coordinate axis least aligned with a, made orthogonal; e2 = a x e1 (frame e1, e2, a)
        helper = torch.eye(3, dtype=torch.float64)[a.abs().argmin(-1)]
        e1 = helper - (helper * a).sum(-1, keepdim=True) * a
        e1 = e1 / torch.linalg.norm(e1, dim=-1, keepdim=True)
        e2 = torch.cross(a, e1, dim=-1)
        return cls(a, e1, e2, torch.sin(cone / 2), cone, tmin, tmax)

    def relative(self, u: Tensor, joints: Tensor) -> Tensor:
        """Rotations relative to rest ``(..., m, 4)`` of unit-cube points ``u (..., m, 3)`` for ``joints (m,)``."""
        a, e1, e2 = self.axis[joints], self.e1[joints], self.e2[joints]
        # concentric map (Shirley & Chiu 1997) of [-1, 1]^2 to the unit disk: (x, y), radius |(x, y)| = rho
        p, r = 2 * u[..., 0] - 1, 2 * u[..., 1] - 1
        big = p.abs() > r.abs()
        rad = torch.where(big, p, r)
        safe = torch.where(rad == 0, torch.ones_like(rad), rad)
        ang = torch.where(big, (math.pi / 4) * r / safe, math.pi / 2 - (math.pi / 4) * p / safe)
        x, y = rad * torch.cos(ang), rad * torch.sin(ang)
        # Lambert azimuthal map to the cap: sin(alpha/2) = rho sin(c/2); swing axis (cos b) e2 - (sin b) e1
        sh = self.sin_half_cone[joints]
        swing_xyz = sh[..., None] * (x[..., None] * e2 - y[..., None] * e1)
        swing_w = torch.sqrt((1 - (sh * sh) * (x * x + y * y)).clamp(min=0))
        swing = torch.cat([swing_xyz, swing_w[..., None]], dim=-1)
        tau = self.tmin[joints] + u[..., 2] * (self.tmax[joints] - self.tmin[joints])
        twist = torch.cat([a * torch.sin(tau / 2)[..., None], torch.cos(tau / 2)[..., None]], dim=-1)
        return quat_multiply(swing, twist)

    def zero_twist_unit(self, j: int) -> float:
        """The twist coordinate ``u2`` of twist 0 for joint ``j`` (clamped into its interval)."""
        span = float(self.tmax[j] - self.tmin[j])
        return 0.5 if span <= 0 else min(max(-float(self.tmin[j]) / span, 0.0), 1.0)

    def extreme_units(self, j: int, corners: bool = True) -> Tensor:
        """Unit-cube points ``(E, 3)`` of joint ``j``'s distinct extreme poses.

        The cone rim at azimuths 0, 90, 180, 270 degrees with twist 0 (and, if ``corners``, with each twist
        limit), then each twist limit without swing. Coincident rotations are left out: a full cone
        (``c = pi``) has a rim of half turns, two azimuths suffice and twisting them gives other half turns
        of the rim; a full twist interval has one limit (``-pi`` and ``pi`` are the same twist).
        """
        span = float(self.tmax[j] - self.tmin[j])
        full_cone, full_twist = float(self.cone[j]) > math.pi - 1e-6, span > 2 * math.pi - 1e-6
        limits = ([0.0] + ([] if full_twist else [1.0])) if span > 1e-9 else []
        out = []
        if float(self.cone[j]) > 1e-9:
            rims = [(1.0, 0.5), (0.5, 1.0), (0.0, 0.5), (0.5, 0.0)]  # concentric-map images: azimuth 0, 90, ...
            twists = [self.zero_twist_unit(j)] + (limits if corners and not full_cone else [])
            out += [(r0, r1, t) for t in dict.fromkeys(twists) for r0, r1 in (rims[:2] if full_cone else rims)]
        out += [(0.5, 0.5, t) for t in limits]
        return torch.tensor(out, dtype=torch.float64).reshape(-1, 3)


def _poses_from_relative(skeleton: Skeleton, joints: Sequence[int], rel: Tensor) -> Tensor:
    """Local poses ``(n, J, 4)``: ``rel (n, m, 4)`` for ``joints``, every other joint at rest."""
    full = quat_identity(rel.shape[0], skeleton.num_joints, dtype=torch.float64)
    full[:, list(joints)] = rel
    poses = skeleton.map(lambda t: t.to(torch.float64)).from_relative(full)
    inside = skeleton.limits.map(lambda t: t.to(torch.float64)).contains(full)[:, list(joints)]
    if not bool(inside.all()):  # the map is exact: this is a bug, never an input error
        raise RuntimeError(f"sampling: {int((~inside).sum())} samples fell outside the joint limits")
    return poses.to(skeleton.dtype)


def sample_joint_rotations(
    skeleton: Skeleton,
    joint: int,
    n: int,
    *,
    include_extremes: bool = False,
    start: int = 0,
    shift: Tensor | None = None,
) -> Tensor:
    """``n`` local rotations ``(n, 4)`` of ``joint``, uniform in its range of motion (``skeleton.limits``).

    The low-discrepancy sequence mapped onto the limits (module docstring): incremental (the first ``m``
    of ``n`` samples are the ``m`` samples), deterministic; ``start`` skips samples and ``shift`` ((3,))
    rotates the sequence (seeded variants). With ``include_extremes`` the first samples are the joint's
    extreme poses (cone rim, twist limits), then the sequence.
    """
    J = skeleton.num_joints
    if not 0 <= joint < J:
        raise InputError(f"sample_joint_rotations: joint must lie in [0, {J}), got {joint}")
    if n < 0:
        raise InputError(f"sample_joint_rotations: n must be >= 0, got {n}")
    lim = _Limits.of(skeleton)
    u = halton(n, 3, start=start, shift=shift)
    if include_extremes:
        u = torch.cat([lim.extreme_units(joint), u])[:n]
    rel = lim.relative(u[:, None], torch.tensor([joint]))
    return _poses_from_relative(skeleton, [joint], rel)[:, joint]


def per_joint_samples(
    skeleton: Skeleton, n_per_joint: int, joints: Sequence[int] | None = None, *, include_extremes: bool = False
) -> tuple[Tensor, Tensor]:
    """Step 1: ``n_per_joint`` in-limit rotations per joint, every other joint at rest.

    Returns:
        ``poses (len(joints) n, J, 4)`` (joint after joint, in ``joints`` order, default all) and
        ``joint_ids (len(joints) n,)`` long, the joint each pose rotates.
    """
    joints = list(range(skeleton.num_joints)) if joints is None else [int(j) for j in joints]
    rest = skeleton.rest_pose(n_per_joint)
    poses, ids = [], []
    for j in joints:
        p = rest.clone()
        p[:, j] = sample_joint_rotations(skeleton, j, n_per_joint, include_extremes=include_extremes)
        poses.append(p)
        ids.append(torch.full((n_per_joint,), j, dtype=torch.long))
    if not poses:
        return rest[:0], torch.zeros(0, dtype=torch.long)
    return torch.cat(poses), torch.cat(ids)


def random_poses(skeleton: Skeleton, n: int, seed: int) -> Tensor:
    """``n`` poses ``(n, J, 4)`` with every joint uniformly random in its limits (i.i.d., seeded)."""
    if n < 0:
        raise InputError(f"random_poses: n must be >= 0, got {n}")
    J = skeleton.num_joints
    gen = torch.Generator().manual_seed(int(seed))
    u = torch.rand(n, J, 3, generator=gen, dtype=torch.float64)
    return _poses_from_relative(skeleton, range(J), _Limits.of(skeleton).relative(u, torch.arange(J)))


def stratified_poses(
    skeleton: Skeleton, n: int, seed: int | torch.Generator, joints: Sequence[int] | None = None
) -> Tensor:
    """``n`` poses ``(n, J, 4)`` uniform in the limits of ``joints`` (default all; the others at rest), stratified.

    Each joint's rotations are ``n`` points of a randomly shifted Halton sequence mapped onto its limits
    (every joint's own range is evenly covered, unlike i.i.d. draws), and the joints are paired by
    independent random permutations (a Latin-hypercube design over joints: every marginal stratified,
    the combinations random). Distributed like :func:`random_poses`, with less variance.
    """
    if n < 0:
        raise InputError(f"stratified_poses: n must be >= 0, got {n}")
    gen = seed if isinstance(seed, torch.Generator) else torch.Generator().manual_seed(int(seed))
    joints = list(range(skeleton.num_joints)) if joints is None else [int(j) for j in joints]
    u = torch.empty(n, len(joints), 3, dtype=torch.float64)
    for i in range(len(joints)):
        shift = torch.rand(3, generator=gen, dtype=torch.float64)
        u[:, i] = halton(n, 3, shift=shift)[torch.randperm(n, generator=gen)]
    return _poses_from_relative(skeleton, joints, _Limits.of(skeleton).relative(u, torch.tensor(joints)))


def _group_candidates(skeleton: Skeleton, lim: _Limits, group: Sequence[int], n: int, shift: Tensor) -> Tensor:
    """``n`` poses ``(n, J, 4)`` varying the joints of ``group`` jointly (3m-dim sequence), others at rest."""
    m = len(group)
    u = kronecker(n, 3 * m, shift=shift).reshape(n, m, 3)
    return _poses_from_relative(skeleton, group, lim.relative(u, torch.tensor(list(group))))
