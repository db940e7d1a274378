"""Skeleton (names, parents, rest TRS, joint limits) and batched forward kinematics.

A pose is the **local** rotation of every joint, ``(..., J, 4)`` xyzw, exactly what an
animation writes to a glTF node's ``rotation``; translations and scales stay at rest.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields, replace

import torch
from torch import Tensor

from torchrig.errors import InputError
from torchrig.rotations import (
    quat_conjugate,
    quat_multiply,
    quat_normalize,
    quat_rotate,
    swing_twist,
    trs_to_matrix,
)

__all__ = ["JointLimits", "Skeleton", "forward_kinematics"]


@dataclass
class JointLimits:
    """Per-joint range of motion relative to the rest rotation, as swing cone + twist.

    A pose rotation ``q`` is within limits when its rotation relative to rest,
    ``r = conj(rest) * q``, decomposes as ``r = swing * twist`` about ``twist_axis`` with
    ``swing_angle <= swing`` and ``twist_min <= twist_angle <= twist_max``.

    Attributes:
        twist_axis: ``(J, 3)`` unit axis in the joint's local rest frame (default: towards the
            first child, else the parent's direction, else +x).
        swing: ``(J,)`` cone half-angle in radians (default ``pi/2``).
        twist_min, twist_max: ``(J,)`` radians (default ``-pi/2``, ``pi/2``).
    """

    twist_axis: Tensor
    swing: Tensor
    twist_min: Tensor
    twist_max: Tensor

    def map(self, fn: Callable[[Tensor], Tensor]) -> JointLimits:
        return JointLimits(*(fn(getattr(self, f.name)) for f in fields(self)))

    def contains(self, relative: Tensor, tol: float = 1e-5) -> Tensor:
        """Whether rotations relative to rest ``(..., J, 4)`` are inside the limits: ``(..., J)`` bool."""
        swing, twist = swing_twist(relative, self.twist_axis.to(relative))
        return (
            (swing <= self.swing.to(swing) + tol)
            & (twist >= self.twist_min.to(twist) - tol)
            & (twist <= self.twist_max.to(twist) + tol)
        )


def _default_twist_axes(
    parents: Sequence[int], rest_translations: Tensor, rest_rotations: Tensor, rest_scales: Tensor
) -> Tensor:
    """Axis towards the first child (else the joint's own offset from its parent, else +x): ``(J, 3)``.

    Axes are in each joint's local rest frame, where its rotation relative to rest acts (after the
    rest rotation, before the joint's scale): a child offset ``t_c`` points along ``S_p t_c`` there,
    and a leaf's incoming offset ``t_j`` (in the parent's frame) along ``conj(rest_j) t_j``.
    """
    J = len(parents)
    axes = torch.zeros(J, 3, dtype=rest_translations.dtype)
    axes[:, 0] = 1.0
    have = [False] * J
    for j in range(J):
        p = parents[j]
        if p >= 0 and not have[p]:
            d = rest_scales[p] * rest_translations[j]
            if torch.linalg.norm(d) > 1e-9:
                axes[p] = d / torch.linalg.norm(d)
                have[p] = True
    for j in range(J):  # leaves: continue the incoming bone's direction
        if not have[j]:
            d = rest_translations[j]
            if parents[j] >= 0 and torch.linalg.norm(d) > 1e-9:
                d = quat_rotate(quat_conjugate(rest_rotations[j]), d)
                axes[j] = d / torch.linalg.norm(d)
    return axes


@dataclass
class Skeleton:
    """A joint hierarchy in topological order (every parent before its children).

    Attributes:
        names: ``J`` unique joint names.
        parents: ``(J,)`` long, parent index or ``-1`` for a root; ``parents[j] < j``.
        rest_translations: ``(J, 3)`` local rest translation.
        rest_rotations: ``(J, 4)`` local rest rotation, xyzw, unit.
        rest_scales: ``(J, 3)`` local rest scale (default ones).
        limits: range of motion (default: see :class:`JointLimits`).
        root_transform: ``(4, 4)`` global transform of the roots' parent (the scene nodes
            above the skeleton), identity by default.
    """

    names: list[str]
    parents: Tensor
    rest_translations: Tensor
    rest_rotations: Tensor
    rest_scales: Tensor | None = None
    limits: JointLimits | None = None
    root_transform: Tensor | None = None
    _levels: list[Tensor] = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.parents = torch.as_tensor(self.parents, dtype=torch.long)
        J = len(self.names)
        t = torch.as_tensor(self.rest_translations)
        dtype = t.dtype if t.is_floating_point() else torch.get_default_dtype()
        self.rest_translations = t.to(dtype)
        self.rest_rotations = torch.as_tensor(self.rest_rotations, dtype=dtype)
        if self.rest_scales is None:
            self.rest_scales = torch.ones(J, 3, dtype=dtype)
        self.rest_scales = torch.as_tensor(self.rest_scales, dtype=dtype)
        if self.root_transform is None:
            self.root_transform = torch.eye(4, dtype=dtype)
        self.root_transform = torch.as_tensor(self.root_transform, dtype=dtype)
        for name, value, shape in [
            ("parents", self.parents, (J,)),
            ("rest_translations", self.rest_translations, (J, 3)),
            ("rest_rotations", self.rest_rotations, (J, 4)),
            ("rest_scales", self.rest_scales, (J, 3)),
            ("root_transform", self.root_transform, (4, 4)),
        ]:
            if tuple(value.shape) != shape:
                raise InputError(f"Skeleton.{name}: expected shape {shape}, got {tuple(value.shape)}")
        if len(set(self.names)) != J:
            raise InputError(f"Skeleton.names: joint names must be unique, got {self.names}")
        for j, p in enumerate(self.parents.tolist()):
            if not (-1 <= p < j):
                raise InputError(
                    f"Skeleton.parents[{j}] ({self.names[j]!r}): expected -1 or a parent index < {j} "
                    f"(topological order, no cycles), got {p}"
                )
        self.rest_rotations = quat_normalize(self.rest_rotations)
        if self.limits is None:
            pl = self.parents.tolist()
            self.limits = JointLimits(
                twist_axis=_default_twist_axes(pl, self.rest_translations, self.rest_rotations, self.rest_scales),
                swing=torch.full((J,), math.pi / 2, dtype=dtype),
                twist_min=torch.full((J,), -math.pi / 2, dtype=dtype),
                twist_max=torch.full((J,), math.pi / 2, dtype=dtype),
            )
        # joints grouped by depth, for level-parallel forward kinematics
        depth = []
        for p in self.parents.tolist():
            depth.append(0 if p < 0 else depth[p] + 1)
        depth_t = torch.tensor(depth)
        self._levels = [torch.nonzero(depth_t == d)[:, 0] for d in range(max(depth) + 1)]

    @property
    def num_joints(self) -> int:
        return len(self.names)

    @property
    def dtype(self) -> torch.dtype:
        return self.rest_translations.dtype

    def index(self, name: str) -> int:
        """Index of the joint called ``name`` (a clear KeyError otherwise)."""
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no joint named {name!r}; joints are {self.names}") from None

    def children(self, j: int) -> list[int]:
        return [c for c, p in enumerate(self.parents.tolist()) if p == j]

    def map(self, fn: Callable[[Tensor], Tensor]) -> Skeleton:
        """A copy with ``fn`` applied to every floating tensor (e.g. ``lambda t: t.double()``)."""
        return replace(
            self,
            rest_translations=fn(self.rest_translations),
            rest_rotations=fn(self.rest_rotations),
            rest_scales=fn(self.rest_scales),
            root_transform=fn(self.root_transform),
            limits=self.limits.map(fn),
        )

    def to(self, *args, **kwargs) -> Skeleton:
        return self.map(lambda t: t.to(*args, **kwargs))

    def rest_pose(self, *batch: int) -> Tensor:
        """Rest rotations ``(*batch, J, 4)``."""
        return self.rest_rotations.expand(*batch, -1, -1).clone()

    def relative_rotations(self, rotations: Tensor) -> Tensor:
        """Rotations relative to rest, ``conj(rest) * q``: ``(..., J, 4)`` from ``(..., J, 4)``."""
        self.check_pose(rotations)
        return quat_multiply(quat_conjugate(self.rest_rotations.to(rotations)), rotations)

    def from_relative(self, relative: Tensor) -> Tensor:
        """Local rotations ``rest * r`` from rotations relative to rest ``(..., J, 4)``."""
        return quat_multiply(self.rest_rotations.to(relative), relative)

    def check_pose(self, rotations: Tensor, what: str = "rotations") -> None:
        J = self.num_joints
        if rotations.dim() < 2 or tuple(rotations.shape[-2:]) != (J, 4):
            raise InputError(f"{what}: expected shape (..., {J}, 4) (J={J}), got {tuple(rotations.shape)}")

    def local_transforms(self, rotations: Tensor) -> Tensor:
        """Local TRS matrices ``(..., J, 4, 4)`` for local rotations ``(..., J, 4)``."""
        self.check_pose(rotations)
        return trs_to_matrix(self.rest_translations.to(rotations), rotations, self.rest_scales.to(rotations))

    def forward_kinematics(self, rotations: Tensor) -> Tensor:
        """Global joint transforms ``(..., J, 4, 4)`` for local rotations ``(..., J, 4)``."""
        return forward_kinematics(
            self.local_transforms(rotations), self.parents, self.root_transform.to(rotations), self._levels
        )

    def rest_globals(self) -> Tensor:
        """Global joint transforms at the rest pose: ``(J, 4, 4)``."""
        return self.forward_kinematics(self.rest_rotations)


def forward_kinematics(
    local: Tensor,
    parents: Tensor,
    root: Tensor | None = None,
    levels: list[Tensor] | None = None,
) -> Tensor:
    """Compose local transforms down the hierarchy: ``G_j = G_parent(j) @ L_j``.

    Args:
        local: ``(..., J, 4, 4)`` local transforms.
        parents: ``(J,)`` parent indices, ``-1`` for roots, topologically ordered.
        root: ``(4, 4)`` transform applied above the roots (identity if None).
        levels: joint indices grouped by depth (computed if None); each level is one batched matmul.

    Returns:
        ``(..., J, 4, 4)`` global transforms.
    """
    J = local.shape[-3]
    if parents.shape != (J,):
        raise InputError(f"forward_kinematics: parents must have shape ({J},), got {tuple(parents.shape)}")
    if levels is None:
        depth: list[int] = []
        for p in parents.tolist():
            depth.append(0 if p < 0 else depth[p] + 1)
        d = torch.tensor(depth)
        levels = [torch.nonzero(d == k)[:, 0] for k in range(max(depth) + 1)]
    parents = parents.to(local.device)
    glob = torch.empty_like(local)
    for k, idx in enumerate(levels):
        idx = idx.to(local.device)
        loc = local[..., idx, :, :]
        if k == 0:
            g = loc if root is None else root @ loc
        else:
            g = glob[..., parents[idx], :, :] @ loc
        # index_copy keeps autograd happy without in-place writes on a view that is needed later
        glob = glob.index_copy(-3, idx, g)
    return glob
