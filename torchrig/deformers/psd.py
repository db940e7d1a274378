"""Pose-space deformation (Lewis, Cordner, Fong 2000): LBS + RBF-driven corrective blendshapes.

Each corrective ``k`` is a displacement ``delta_k (V, 3)`` sculpted at a key pose of its driving
joints. Correctives are added before skinning, in bind space, and the sum is skinned:

    v(q) = LBS_q( v_bind + sum_k r_k(q) delta_k )

The weights ``r_k`` interpolate, with Gaussian radial basis functions of the angular distance
between poses, the values ``r_k(key_j) = delta_jk`` at the key poses of the correctives that share
``k``'s driving joints, and ``r_k(rest) = 0`` at the rest pose (an implicit key with a zero delta).
The distance between two poses of the drivers ``D`` is ``d(q, q')^2 = sum_{j in D} angle(q_j, q'_j)^2``
and ``phi(d) = exp(-d^2 / (2 sigma^2))``. With the rest key folded in, the basis is

    b_i(q) = phi(d(q, key_i)) - phi(d(rest, key_i)) phi(d(q, rest))

(the standard RBF interpolant with the rest key included, eliminating its coefficient), and
``r(q) = b(q) C`` with ``C = inv([b_i(key_j)])``. ``b_i(rest)`` is exactly zero in floating point,
so the rest pose gives exactly the LBS mesh.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from torchrig.deformers.base import Deformer
from torchrig.errors import InputError
from torchrig.rotations import matrix_to_trs, quat_conjugate, quat_multiply, quat_rotate, quat_to_rotvec
from torchrig.skinned_mesh import SkinnedMesh

__all__ = ["Corrective", "PSDDeformer", "pose_distance_sq"]


@dataclass(frozen=True)
class Corrective:
    """A pose-space corrective blendshape.

    Attributes:
        drivers: names of the driving joints (``D`` of them).
        key: ``(D, 4)`` local rotations of the drivers at the key pose (xyzw, like a pose).
        delta: ``(V, 3)`` displacement at the key pose, in the local bind frame of ``frame``.
        frame: the joint whose bind frame ``delta`` is expressed in (default: ``drivers[0]``).
        name: a label.
    """

    drivers: Sequence[str]
    key: Tensor
    delta: Tensor
    frame: str | None = None
    name: str = ""


def pose_distance_sq(rotations: Tensor, keys: Tensor) -> Tensor:
    """Squared angular distance between driver poses: ``(..., N)`` from ``(..., D, 4)`` and keys ``(N, D, 4)``.

    ``sum_j |log(conj(key_j) q_j)|^2``: the sum over drivers of the squared geodesic angle (smooth at
    zero distance, sign-invariant in the quaternions).
    """
    rel = quat_multiply(quat_conjugate(keys), rotations[..., None, :, :])  # (..., N, D, 4)
    v = quat_to_rotvec(rel)
    sq = v[..., 0] ** 2 + v[..., 1] ** 2 + v[..., 2] ** 2  # (..., N, D)
    # explicit, shape-independent summation order: the same pose gives bitwise the same distance in any
    # batch (this keeps the basis exactly zero at the rest pose)
    out = sq[..., 0]
    for j in range(1, sq.shape[-1]):
        out = out + sq[..., j]
    return out


class _Group:
    """Correctives sharing the same driving joints (one RBF interpolation)."""

    def __init__(self, drivers: tuple[int, ...]) -> None:
        self.drivers = drivers
        self.members: list[int] = []
        self.keys: list[Tensor] = []


class PSDDeformer(Deformer):
    """LBS plus pose-space corrective blendshapes with RBF interpolation (Lewis et al. 2000).

    Args:
        mesh: the skinned mesh (skin weights required).
        correctives: the :class:`Corrective` s (``N``; correctives with the same drivers form one
            RBF group, whose key poses must differ from each other and from the rest pose).
        sigma: Gaussian width in radians; default, per group, the smallest distance between two of
            its keys (the rest pose included).
        name: as :class:`Deformer`.
    """

    requires_weights = True

    def __init__(
        self,
        mesh: SkinnedMesh,
        *,
        correctives: Sequence[Corrective] = (),
        sigma: float | None = None,
        name: str = "",
    ) -> None:
        super().__init__(mesh, name=name)
        skeleton = mesh.skeleton
        V, dtype = self.num_vertices, skeleton.dtype
        groups: dict[tuple[int, ...], _Group] = {}
        deltas = []
        bind_frames = matrix_to_trs(torch.linalg.inv(self.inverse_bind))[1]  # (J, 4) joint bind rotations
        for k, c in enumerate(correctives):
            label = f"corrective {k} ({c.name!r})"
            drivers = [skeleton.index(n) for n in c.drivers]
            key = torch.as_tensor(c.key, dtype=dtype)
            delta = torch.as_tensor(c.delta, dtype=dtype)
            if not drivers or len(set(drivers)) != len(drivers):
                raise InputError(f"{label}: drivers must be distinct joint names, got {list(c.drivers)}")
            if key.shape != (len(drivers), 4):
                raise InputError(f"{label}: key must have shape ({len(drivers)}, 4), got {tuple(key.shape)}")
            if delta.shape != (V, 3):
                raise InputError(f"{label}: delta must have shape ({V}, 3), got {tuple(delta.shape)}")
            order = sorted(range(len(drivers)), key=lambda i: drivers[i])
            group = groups.setdefault(tuple(drivers[i] for i in order), _Group(tuple(drivers[i] for i in order)))
            group.members.append(k)
            group.keys.append(key[order])
            frame = skeleton.index(c.frame) if c.frame is not None else drivers[0]
            deltas.append(quat_rotate(bind_frames[frame], delta))  # joint bind frame -> bind space
        self.correctives = list(correctives)
        self.register_buffer("deltas", torch.stack(deltas) if deltas else torch.zeros(0, V, 3, dtype=dtype))
        self.num_groups = len(groups)
        for g, group in enumerate(groups.values()):
            keys = torch.stack(group.keys)  # (N_g, D, 4)
            drv = torch.tensor(group.drivers, dtype=torch.long)
            rest = skeleton.rest_rotations[drv]
            everything = torch.cat([rest[None], keys]).double()
            dist = torch.sqrt(pose_distance_sq(everything, everything))  # (N_g + 1, N_g + 1)
            pairs = [float(dist[i, j]) for i, j in itertools.combinations(range(len(everything)), 2)]
            if min(pairs) < 1e-6:
                raise InputError(
                    f"correctives {group.members}: two key poses of drivers "
                    f"{[skeleton.names[j] for j in group.drivers]} coincide (or equal the rest pose)"
                )
            s = float(sigma) if sigma is not None else min(pairs)
            basis = self._basis(keys.double(), rest.double(), keys.double(), s)  # (N_g, N_g): b_i(key_j)
            coef = torch.linalg.solve(basis, torch.eye(len(keys), dtype=torch.float64))
            self.register_buffer(f"_drivers_{g}", drv)
            self.register_buffer(f"_keys_{g}", keys)
            self.register_buffer(f"_coef_{g}", coef.to(dtype))
            self.register_buffer(f"_members_{g}", torch.tensor(group.members, dtype=torch.long))
            setattr(self, f"_sigma_{g}", s)

    @staticmethod
    def _basis(rotations: Tensor, rest: Tensor, keys: Tensor, sigma: float) -> Tensor:
        """``b_i(q)`` for driver rotations ``(..., D, 4)``, rest ``(D, 4)``, keys ``(N, D, 4)``: ``(..., N)``."""
        phi = torch.exp(-pose_distance_sq(rotations, keys) / (2 * sigma**2))  # (..., N)
        phi_rest = torch.exp(-pose_distance_sq(rest, keys) / (2 * sigma**2))  # (N,)
        phi0 = torch.exp(-pose_distance_sq(rotations, rest[None]) / (2 * sigma**2))  # (..., 1)
        return phi - phi_rest * phi0

    def corrective_weights(self, rotations: Tensor) -> Tensor:
        """RBF weights ``r_k(q)``: ``(Q, N)`` for local rotations ``(Q, J, 4)``."""
        self.skeleton.check_pose(rotations)
        out = rotations.new_zeros(rotations.shape[:-2] + (len(self.correctives),))
        for g in range(self.num_groups):
            drv = getattr(self, f"_drivers_{g}")
            b = self._basis(
                rotations[..., drv, :],
                self.skeleton.rest_rotations[drv],
                getattr(self, f"_keys_{g}"),
                getattr(self, f"_sigma_{g}"),
            )
            out = out.index_copy(-1, getattr(self, f"_members_{g}"), b @ getattr(self, f"_coef_{g}"))
        return out

    def _deform(self, rotations: Tensor) -> Tensor:
        m = self.skin_transforms(rotations)
        if not self.correctives:
            return self.blend(m)
        r = self.corrective_weights(rotations)  # (Q, N)
        return self.blend(m, self.bind_vertices + torch.einsum("qn,nvc->qvc", r, self.deltas))  # (Q, V, 3)
