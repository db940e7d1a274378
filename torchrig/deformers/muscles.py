"""Virtual muscles: LBS plus volume-preserving bulges between an origin bone and an insertion bone.

A muscle runs from an origin point ``o`` fixed to joint ``a`` to an insertion point ``i`` fixed to
joint ``b`` (both in the joints' local frames). In pose ``q`` its ends are ``O = G_a(q) o`` and
``I = G_b(q) i`` (in mesh space), its length ``l = |I - O|`` and, keeping the volume of a cylinder
(``r^2 l = r0^2 l0``, ``l0`` the rest length),

    r = r0 sqrt(l0 / l).

After skinning, every vertex ``p`` is pushed away from the muscle's axis segment by

    gain * (r - r0) * A(t) * W(d / R) * (p - c) / |p - c|

where ``c = O + t (I - O)`` is the closest point of the segment (``t`` in ``[0, 1]``), ``d = |p - c|``,
``A(t) = (4 t (1 - t))^2`` an axial profile (1 mid-belly, 0 with zero slope at the ends: C1) and
``W(x) = (1 - x)^4 (4 x + 1)`` for ``x < 1`` else 0 the compactly supported Wendland C2 kernel
with radius ``R``. A shortening muscle (``l < l0``) bulges, a stretched one thins. At the rest pose
``l`` is bitwise ``l0`` (same computation), so the displacement is exactly zero.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from torchrig.deformers.base import Deformer
from torchrig.errors import InputError
from torchrig.rotations import transform_points
from torchrig.skinned_mesh import SkinnedMesh
from torchrig.skinning import skinning_transforms

__all__ = ["Muscle", "MuscleDeformer", "wendland_c2", "axial_profile"]


@dataclass(frozen=True)
class Muscle:
    """A virtual muscle between two bones.

    Attributes:
        origin_joint, insertion_joint: joint names (different joints).
        origin, insertion: ``(3,)`` points in those joints' local frames.
        radius: rest radius ``r0`` (> 0).
        falloff: radius ``R`` of the radial kernel around the axis (default ``3 * radius``).
        gain: scale of the push (default 1: exactly ``r - r0``; > 1 exaggerates).
        name: a label.
    """

    origin_joint: str
    origin: Sequence[float]
    insertion_joint: str
    insertion: Sequence[float]
    radius: float
    falloff: float | None = None
    gain: float = 1.0
    name: str = ""


def wendland_c2(x: Tensor) -> Tensor:
    """Wendland's C2 kernel ``(1 - x)^4 (4 x + 1)`` on ``[0, 1)``, zero beyond; ``x >= 0`` (any shape)."""
    y = (1.0 - x).clamp(min=0.0)
    return y**4 * (4.0 * x + 1.0)


def axial_profile(t: Tensor) -> Tensor:
    """``(4 t (1 - t))^2`` for ``t`` in ``[0, 1]``: 1 at mid-belly, zero value and slope at both ends."""
    return (4.0 * t * (1.0 - t)) ** 2


class MuscleDeformer(Deformer):
    """LBS plus virtual muscles (volume-preserving bulges).

    The muscles are evaluated vectorised in groups of at most ``_BUDGET`` (pose, muscle, vertex)
    triples, so many small muscles cost few operations and one big mesh stays within memory.

    Args:
        mesh: the skinned mesh (skin weights required).
        muscles: the :class:`Muscle` s (``M``).
        name: as :class:`Deformer`.
    """

    requires_weights = True

    _BUDGET = 4_000_000

    def __init__(
        self,
        mesh: SkinnedMesh,
        *,
        muscles: Sequence[Muscle] = (),
        name: str = "",
    ) -> None:
        super().__init__(mesh, name=name)
        skeleton, dtype = mesh.skeleton, mesh.dtype
        joints, points, radii, falloffs, gains = [], [], [], [], []
        for k, m in enumerate(muscles):
            label = f"muscle {k} ({m.name!r})"
            a, b = skeleton.index(m.origin_joint), skeleton.index(m.insertion_joint)
            if a == b:
                raise InputError(f"{label}: origin and insertion joints must differ, both are {m.origin_joint!r}")
            o, i = torch.as_tensor(m.origin, dtype=dtype), torch.as_tensor(m.insertion, dtype=dtype)
            if o.shape != (3,) or i.shape != (3,):
                raise InputError(
                    f"{label}: origin/insertion must have shape (3,), got {tuple(o.shape)}, {tuple(i.shape)}"
                )
            falloff = 3.0 * m.radius if m.falloff is None else m.falloff
            if not (m.radius > 0 and falloff > 0):
                raise InputError(f"{label}: radius and falloff must be > 0, got {m.radius}, {falloff}")
            joints.append([a, b])
            points.append(torch.stack([o, i]))
            radii.append(m.radius)
            falloffs.append(falloff)
            gains.append(m.gain)
        self.muscles = list(muscles)
        self.register_buffer("muscle_joints", torch.tensor(joints, dtype=torch.long).reshape(-1, 2))
        self.register_buffer("muscle_points", torch.stack(points) if points else torch.zeros(0, 2, 3, dtype=dtype))
        self.register_buffer("muscle_radii", torch.tensor(radii, dtype=dtype))
        self.register_buffer("muscle_falloffs", torch.tensor(falloffs, dtype=dtype))
        self.register_buffer("muscle_gains", torch.tensor(gains, dtype=dtype))

    def _endpoints(self, globals_: Tensor) -> tuple[Tensor, Tensor]:
        """Origins and insertions ``(Q, M, 3)`` in mesh space from joint globals ``(Q, J, 4, 4)``."""
        g = self.mesh_inverse @ globals_[..., self.muscle_joints, :, :]  # (Q, M, 2, 4, 4)
        p = transform_points(g, self.muscle_points)  # (Q, M, 2, 3)
        return p[..., 0, :], p[..., 1, :]

    def muscle_state(self, rotations: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Muscle lengths ``l (Q, M)``, radii ``r (Q, M)`` and rest lengths ``l0 (M,)`` for poses ``(Q, J, 4)``."""
        self.skeleton.check_pose(rotations)
        return self._state(self.skeleton.forward_kinematics(rotations))

    def _state(self, globals_: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        o, i = self._endpoints(globals_)
        length = torch.linalg.norm(i - o, dim=-1)
        # the rest length by the very same computation, so that l == l0 bitwise at the rest pose
        o0, i0 = self._endpoints(self.skeleton.forward_kinematics(self.skeleton.rest_pose(1)))
        rest = torch.linalg.norm(i0 - o0, dim=-1)[0]
        return length, self.muscle_radii * torch.sqrt(rest / length), rest

    def _deform(self, rotations: Tensor) -> Tensor:
        g = self.skeleton.forward_kinematics(rotations)
        p = self.blend(skinning_transforms(g, self.inverse_bind, self.mesh_inverse))  # (Q, V, 3)
        if not self.muscles:
            return p
        o, ins = self._endpoints(g)
        _, radius, _ = self._state(g)
        push = self.muscle_gains * (radius - self.muscle_radii)  # (Q, M)
        out, M = p, len(self.muscles)
        step = max(1, self._BUDGET // max(1, p.shape[0] * p.shape[1]))  # muscles per vectorised group
        pv = p[:, None]  # (Q, 1, V, 3)
        for k in range(0, M, step):
            sl = slice(k, min(k + step, M))
            ok, axis = o[:, sl, None, :], (ins[:, sl] - o[:, sl])[:, :, None, :]  # (Q, m, 1, 3)
            t = (((pv - ok) * axis).sum(-1) / (axis * axis).sum(-1)).clamp(0.0, 1.0)  # (Q, m, V)
            diff = pv - (ok + t[..., None] * axis)  # (Q, m, V, 3)
            dist = torch.sqrt((diff * diff).sum(-1) + 1e-20)
            amount = push[:, sl, None] * axial_profile(t) * wendland_c2(dist / self.muscle_falloffs[sl, None])
            out = out + ((amount / dist)[..., None] * diff).sum(1)
        return out
