"""The source-rig interface: a ``Deformer`` maps local joint rotations to deformed vertices."""

from __future__ import annotations

from collections.abc import Callable
from typing import Generic, TypeVar

import torch
from torch import Tensor, nn

from torchrig.errors import InputError, TorchrigError
from torchrig.skeleton import Skeleton
from torchrig.skinned_mesh import SkinnedMesh
from torchrig.skinning import lbs, skinning_transforms

__all__ = ["Deformer", "NotEvaluableError", "pose_chunks"]

T = TypeVar("T")


class NotEvaluableError(TorchrigError, RuntimeError):
    """Raised by a source rig that can only replay stored poses (baked samples)."""


def pose_chunks(num_poses: int, num_vertices: int, budget: int = 2_000_000) -> list[slice]:
    """Slices of the pose axis so that each chunk touches about ``budget`` (pose, vertex) pairs."""
    step = max(1, budget // max(1, num_vertices))
    return [slice(i, min(i + step, num_poses)) for i in range(0, num_poses, step)]


class _MeshField(Generic[T]):
    """A read-only attribute of a deformer that is the field of the same name of its ``mesh``."""

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    def __get__(self, obj: Deformer | None, objtype: type | None = None) -> T:
        if obj is None:
            return self  # type: ignore[return-value]
        return getattr(obj.mesh, self.name)

    def __set__(self, obj: Deformer, value: object) -> None:
        raise AttributeError(f"{type(obj).__name__}.{self.name} is the mesh's: build another SkinnedMesh instead")


class Deformer(nn.Module):
    """A source rig: ``deform(rotations (Q, J, 4)) -> vertices (Q, V, 3)``.

    The module holds its :class:`~torchrig.skinned_mesh.SkinnedMesh` (``.mesh``; moved by ``.to()``)
    and exposes its fields as read-only attributes (``skeleton``, ``bind_vertices``, ``faces``,
    ``inverse_bind``, ``mesh_transform``, ``mesh_inverse``, ``weight_indices``, ``weight_values``);
    subclasses implement :meth:`_deform` on a chunk of poses. Skinning follows glTF: skin matrix =
    ``inv(mesh global) @ G_j @ IBM_j`` applied to ``bind_vertices``. The *rest mesh* is what the rest
    pose gives (it differs from ``bind_vertices`` when the bind pose is not the nodes' rest pose).

    Args:
        mesh: the skinned mesh (J joints, V vertices, optional ``(V, K)`` skin weights).
        name: what this rig is, for logs and ``rig.json`` (keyword-only, like every subclass option).
    """

    evaluable: bool = True
    #: whether the subclass needs the mesh's skin weights
    requires_weights: bool = False

    def __init__(self, mesh: SkinnedMesh, *, name: str = "") -> None:
        super().__init__()
        if not isinstance(mesh, SkinnedMesh):
            raise TypeError(
                f"{type(self).__name__}: expected a SkinnedMesh as the first argument, got {type(mesh).__name__}; "
                "build one with torchrig.skinned_mesh.SkinnedMesh(skeleton=..., bind_vertices=..., faces=..., "
                "inverse_bind=..., mesh_transform=..., weight_indices=..., weight_values=...) and pass the "
                "deformer's own options by keyword"
            )
        if self.requires_weights and not mesh.has_weights:
            raise InputError(f"{type(self).__name__}: skin weights are required (SkinnedMesh.weight_indices/values)")
        self.mesh = mesh
        self.name = name
        #: animation clips sampled to poses: name -> ``(T, J, 4)`` local rotations
        self.animations: dict[str, Tensor] = {}

    # --- nn.Module plumbing: keep the mesh's (and skeleton's) tensors on the same device / dtype
    def _apply(self, fn: Callable[[Tensor], Tensor], recurse: bool = True):  # type: ignore[override]
        super()._apply(fn, recurse)
        self.mesh = self.mesh.map(fn)
        self.animations = {k: fn(v) for k, v in self.animations.items()}
        return self

    # --- the mesh's fields, read-only (``d.mesh`` is the value to pass on)
    skeleton: _MeshField[Skeleton] = _MeshField()
    bind_vertices: _MeshField[Tensor] = _MeshField()  # (V, 3)
    faces: _MeshField[Tensor] = _MeshField()  # (F, 3)
    inverse_bind: _MeshField[Tensor] = _MeshField()  # (J, 4, 4)
    mesh_transform: _MeshField[Tensor] = _MeshField()  # (4, 4)
    mesh_inverse: _MeshField[Tensor] = _MeshField()  # (4, 4)
    weight_indices: _MeshField[Tensor | None] = _MeshField()  # (V, K) or None
    weight_values: _MeshField[Tensor | None] = _MeshField()  # (V, K) or None

    @property
    def num_vertices(self) -> int:
        return self.mesh.num_vertices

    @property
    def num_joints(self) -> int:
        return self.mesh.num_joints

    def skin_transforms(self, rotations: Tensor) -> Tensor:
        """Skeleton skinning matrices ``M_qj``: ``(Q, J, 4, 4)`` from rotations ``(Q, J, 4)``."""
        g = self.skeleton.forward_kinematics(rotations)
        return skinning_transforms(g, self.mesh.inverse_bind, self.mesh.mesh_inverse)

    def blend(self, transforms: Tensor, vertices: Tensor | None = None) -> Tensor:
        """LBS with the mesh's weights: ``(Q, V, 3)`` from skinning matrices ``(Q, J, 4, 4)``.

        ``vertices``: bind-space ``(V, 3)`` or per-pose ``(Q, V, 3)`` vertices (default ``bind_vertices``).
        """
        v = self.mesh.bind_vertices if vertices is None else vertices
        return lbs(v, transforms, self.mesh.weight_indices, self.mesh.weight_values)

    def forward(self, rotations: Tensor) -> Tensor:
        """Deformed vertices ``(Q, V, 3)`` for local joint rotations ``(Q, J, 4)`` (chunked over Q)."""
        self.skeleton.check_pose(rotations)
        if rotations.dim() != 3:
            raise InputError(f"rotations: expected shape (Q, J, 4), got {tuple(rotations.shape)}")
        rotations = rotations.to(self.bind_vertices)
        chunks = pose_chunks(rotations.shape[0], self.num_vertices)
        if not chunks:  # no poses
            return self.bind_vertices.new_zeros(0, self.num_vertices, 3)
        if len(chunks) == 1:
            return self._deform(rotations)
        return torch.cat([self._deform(rotations[c]) for c in chunks], dim=0)

    deform = forward

    def _deform(self, rotations: Tensor) -> Tensor:
        raise NotImplementedError

    def rest_vertices(self) -> Tensor:
        """The rest mesh ``(V, 3)``: the deformation of the nodes' rest pose."""
        return self.forward(self.skeleton.rest_pose(1))[0]

    def bbox_diagonal(self) -> float:
        """Length of the rest mesh's bounding-box diagonal (error unit of the reports)."""
        v = self.rest_vertices()
        return float(torch.linalg.norm(v.max(0).values - v.min(0).values))
