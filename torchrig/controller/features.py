"""Pose features and helper-bone targets of the sparse linear controller (pure functions).

Pose features
-------------
For every joint ``j`` the rotation relative to rest ``r_j = conj(rest_j) * q_j`` is made canonical
(``w >= 0``) and its vector part ``u_j = (x, y, z) = sin(theta_j / 2) * axis_j`` is taken. These
``3J`` **base features** are exactly 0 at rest, linear in the rotation vector near rest
(``u = v / 2 + O(|v|^3)``), smooth, bounded in ``[-1, 1]``, and cost a quaternion product and a
sign flip in ONNX (no ``atan2``/``sqrt``/small-angle branch as the rotation vector needs; what it
adds far from rest, degree-2 terms recover: ``|u|^2 = (1 - cos theta) / 2`` is one of them).
Joint ``j``'s base features have indices ``3j + c``, ``c`` in ``x, y, z``.

The features are all monomials of degree ``1..degree`` in the base features, restricted by
``interactions`` (``C(n, k)`` is the binomial coefficient, ``d`` the degree, ``E`` the number of
non-root joints); the number of features ``P``, and its value for ``d = 2``:

- ``"none"``: no products; ``P = 3J``.
- ``"joint"``: monomials among the 3 components of one joint; ``P = J (C(3+d, 3) - 1)``
  (``9J``: 180 for J=20).
- ``"parent"``: ``"joint"`` plus the mixed monomials of a joint and its parent (each involving
  both); ``P = J (C(3+d, 3) - 1) + E (C(6+d, 6) - 2 C(3+d, 3) + 1)`` (``9J + 9E``).
- ``"all"``: all monomials of the ``3J`` base features; ``P = C(3J+d, d) - 1``
  (``3J + 3J(3J+1)/2``: 1890 for J=20).

``"joint"`` is the default; degree 2 reproduces the paper. Features are ordered by degree, then
lexicographically by their sorted base-feature indices. A monomial is stored as a row of ``degree``
indices into ``[u_0.x, ..., u_{J-1}.z, 1]`` (the constant column pads lower degrees), so evaluating
every feature is one gather and one product (:func:`evaluate_monomials`; ``GatherND`` and
``ReduceProd`` in ONNX).

Targets
-------
Per helper ``h`` with rest local TRS ``(t0, q0, s0)`` and per-pose local TRS ``(t, q, s)``, 9 targets in
this order: translation ``t - t0`` (3), rotation relative to rest as a rotation vector
``quat_to_rotvec(conj(q0) * q)`` (3), log-scale ``log(s / s0)`` (3); all 0 at the rest TRS. Target
``9h + k`` belongs to helper ``h``; :func:`decode_targets` maps predictions back to a TRS (the
rotation via ``rotvec_to_quat``, a unit quaternion, and the scale via ``exp``, positive).
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Sequence

import torch
from torch import Tensor

from torchrig.errors import InputError
from torchrig.rotations import (
    quat_conjugate,
    quat_multiply,
    quat_normalize,
    quat_standardize,
    quat_to_rotvec,
    rotvec_to_quat,
)

__all__ = [
    "INTERACTIONS",
    "TARGETS_PER_HELPER",
    "TARGET_COMPONENTS",
    "relative_vector",
    "monomials",
    "num_features",
    "evaluate_monomials",
    "pose_features",
    "feature_names",
    "feature_joints",
    "encode_targets",
    "decode_targets",
    "target_names",
]

INTERACTIONS = ("none", "joint", "parent", "all")
TARGETS_PER_HELPER = 9
TARGET_COMPONENTS = ("tx", "ty", "tz", "rx", "ry", "rz", "sx", "sy", "sz")
_AXES = "xyz"


def _check_parents(parents: Sequence[int] | Tensor, J: int) -> tuple[int, ...]:
    p = tuple(int(x) for x in (parents.tolist() if isinstance(parents, Tensor) else parents))
    if len(p) != J:
        raise InputError(f"parents: expected {J} entries (one per joint), got {len(p)}")
    for j, pj in enumerate(p):
        if not -1 <= pj < j:
            raise InputError(f"parents[{j}]: expected -1 or a parent index < {j}, got {pj}")
    return p


def _check_options(degree: int, interactions: str) -> None:
    if not isinstance(degree, int) or degree < 1:
        raise InputError(f"degree: expected an integer >= 1, got {degree!r}")
    if interactions not in INTERACTIONS:
        raise InputError(f"interactions: expected one of {INTERACTIONS}, got {interactions!r}")


def relative_vector(rotations: Tensor, rest_rotations: Tensor) -> Tensor:
    """Base features: vector part of canonical ``conj(rest) * q``, ``(..., J, 3)``.

    Args:
        rotations: ``(..., J, 4)`` local joint rotations (normalised here).
        rest_rotations: ``(J, 4)`` unit rest rotations.
    """
    J = rest_rotations.shape[0]
    if rotations.dim() < 2 or tuple(rotations.shape[-2:]) != (J, 4):
        raise InputError(f"rotations: expected shape (..., {J}, 4) (J={J}), got {tuple(rotations.shape)}")
    rel = quat_multiply(quat_conjugate(rest_rotations.to(rotations)), quat_normalize(rotations))
    return quat_standardize(rel)[..., :3]


@functools.lru_cache(maxsize=64)
def _monomial_tuples(J: int, degree: int, interactions: str, parents: tuple[int, ...]) -> tuple[tuple[int, ...], ...]:
    n = 3 * J
    if interactions == "all":
        groups = [list(range(n))]
    else:
        groups = [[3 * j, 3 * j + 1, 3 * j + 2] for j in range(J)]
    found: set[tuple[int, ...]] = set((i,) for i in range(n))
    if interactions != "none":
        for k in range(2, degree + 1):
            for g in groups:
                found.update(itertools.combinations_with_replacement(g, k))
            if interactions == "parent":
                for j, p in enumerate(parents):
                    if p < 0:
                        continue
                    pair = [3 * p, 3 * p + 1, 3 * p + 2, 3 * j, 3 * j + 1, 3 * j + 2]
                    for m in itertools.combinations_with_replacement(pair, k):
                        if {i // 3 for i in m} == {p, j}:  # mixed terms only; pure ones are in the joint groups
                            found.add(m)
    return tuple(sorted(found, key=lambda m: (len(m), m)))


def monomials(
    num_joints: int, degree: int = 2, interactions: str = "joint", parents: Sequence[int] | Tensor | None = None
) -> Tensor:
    """Feature monomials as base-feature indices ``(P, degree)`` long, padded with ``3J`` (the constant 1).

    Args:
        num_joints: ``J``.
        degree: highest polynomial degree (>= 1).
        interactions: ``"none"``, ``"joint"``, ``"parent"`` or ``"all"`` (module docstring).
        parents: ``(J,)`` parent indices (-1 for roots); required for ``"parent"`` only.
    """
    _check_options(degree, interactions)
    if parents is None:
        if interactions == "parent":
            raise InputError('monomials: interactions="parent" needs the joint parents')
        parents = (-1,) * num_joints
    p = _check_parents(parents, num_joints)
    rows = [
        list(m) + [3 * num_joints] * (degree - len(m)) for m in _monomial_tuples(num_joints, degree, interactions, p)
    ]
    return torch.tensor(rows, dtype=torch.long).reshape(len(rows), degree)


def num_features(
    num_joints: int, degree: int = 2, interactions: str = "joint", parents: Sequence[int] | Tensor | None = None
) -> int:
    """``P`` for these options (the closed forms are in the module docstring)."""
    return int(monomials(num_joints, degree, interactions, parents).shape[0])


def evaluate_monomials(base: Tensor, monomial_index: Tensor) -> Tensor:
    """Evaluate monomials ``(P, d)`` (from :func:`monomials`) on base features ``(N, 3J)``: ``(N, P)``."""
    if base.dim() != 2:
        raise InputError(f"evaluate_monomials: base features must have shape (N, 3J), got {tuple(base.shape)}")
    padded = torch.cat([base, torch.ones_like(base[:, :1])], dim=1)  # (N, 3J + 1), last column = 1
    return padded[:, monomial_index].prod(dim=-1)


def pose_features(
    relative: Tensor,
    degree: int = 2,
    interactions: str = "joint",
    parents: Sequence[int] | Tensor | None = None,
) -> Tensor:
    """Pose features ``(N, P)`` of rotations relative to rest ``(N, J, 4)`` (need not be canonical).

    Args:
        relative: ``(N, J, 4)`` ``conj(rest_j) * q_j``.
        degree, interactions, parents: as in :func:`monomials`.
    """
    if relative.dim() != 3 or relative.shape[-1] != 4:
        raise InputError(f"pose_features: relative must have shape (N, J, 4), got {tuple(relative.shape)}")
    J = relative.shape[1]
    base = quat_standardize(quat_normalize(relative))[..., :3].reshape(relative.shape[0], 3 * J)
    return evaluate_monomials(base, monomials(J, degree, interactions, parents).to(relative.device))


def feature_names(monomial_index: Tensor, joint_names: Sequence[str]) -> list[str]:
    """Names like ``"elbow.x"``, ``"elbow.x*elbow.y"``, ``"elbow.x^2"`` for monomials ``(P, d)``."""
    n = 3 * len(joint_names)
    names = []
    for row in monomial_index.tolist():
        counts: dict[int, int] = {}
        for i in row:
            if i < n:
                counts[i] = counts.get(i, 0) + 1
        parts = [
            f"{joint_names[i // 3]}.{_AXES[i % 3]}" + (f"^{c}" if c > 1 else "") for i, c in sorted(counts.items())
        ]
        names.append("*".join(parts) if parts else "1")
    return names


def feature_joints(monomial_index: Tensor, num_joints: int) -> list[frozenset[int]]:
    """The joints each feature depends on, one set per row of monomials ``(P, d)``."""
    n = 3 * num_joints
    return [frozenset(i // 3 for i in row if i < n) for row in monomial_index.tolist()]


def _check_helper(name: str, x: Tensor, shape: tuple) -> None:
    if tuple(x.shape) != shape:
        raise InputError(f"{name}: expected shape {shape}, got {tuple(x.shape)}")


def encode_targets(
    translation: Tensor,
    rotation: Tensor,
    scale: Tensor,
    rest_translation: Tensor,
    rest_rotation: Tensor,
    rest_scale: Tensor,
) -> Tensor:
    """Targets ``(Q, H, 9)`` = ``[t - t0, rotvec(conj(q0) q), log(s / s0)]`` per helper.

    Args:
        translation, rotation, scale: ``(Q, H, 3)``, ``(Q, H, 4)``, ``(Q, H, 3)`` per-pose local TRS.
        rest_translation, rest_rotation, rest_scale: ``(H, 3)``, ``(H, 4)``, ``(H, 3)`` rest local TRS.
    """
    if translation.dim() != 3:
        raise InputError(f"helper_translation: expected shape (Q, H, 3), got {tuple(translation.shape)}")
    Q, H = translation.shape[:2]
    for name, x, shape in [
        ("helper_translation", translation, (Q, H, 3)),
        ("helper_rotation", rotation, (Q, H, 4)),
        ("helper_scale", scale, (Q, H, 3)),
        ("rest_translation", rest_translation, (H, 3)),
        ("rest_rotation", rest_rotation, (H, 4)),
        ("rest_scale", rest_scale, (H, 3)),
    ]:
        _check_helper(name, x, shape)
    if bool((scale <= 0).any()) or bool((rest_scale <= 0).any()):
        raise InputError("helper scales must be positive (the scale target is log(s / s0))")
    rel = quat_multiply(quat_conjugate(quat_normalize(rest_rotation)), quat_normalize(rotation))
    return torch.cat([translation - rest_translation, quat_to_rotvec(rel), torch.log(scale / rest_scale)], dim=-1)


def decode_targets(
    targets: Tensor, rest_translation: Tensor, rest_rotation: Tensor, rest_scale: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """Inverse of :func:`encode_targets`: ``(N, H, 9)`` -> ``t (N, H, 3)``, ``q (N, H, 4)`` unit, ``s (N, H, 3)``."""
    t = rest_translation + targets[..., 0:3]
    q = quat_normalize(quat_multiply(rest_rotation, rotvec_to_quat(targets[..., 3:6])))
    s = rest_scale * torch.exp(targets[..., 6:9])
    return t, q, s


def target_names(helper_names: Sequence[str]) -> list[str]:
    """``9H`` names like ``"helper_0.tx"``, in target order."""
    return [f"{h}.{c}" for h in helper_names for c in TARGET_COMPONENTS]
