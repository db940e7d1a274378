"""The skinned mesh: one value type for the seven fields every source rig shares.

A :class:`SkinnedMesh` is a skeleton, a bind-pose mesh and how the mesh is bound to the skeleton
(glTF skinning, docs/design.md section 2): skin matrix ``M_j = inv(mesh_transform) @ G_j @ IBM_j``
applied to ``bind_vertices``. Deformers take one whole (``LBSDeformer(mesh)``), instead of the fields
spread as positional arguments; it is frozen, so a deformer can keep the one it was given.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace
from typing import Any

import torch
from torch import Tensor

from torchrig.errors import TorchrigError
from torchrig.skeleton import Skeleton
from torchrig.skinning import check_sparse_weights

__all__ = ["SkinnedMesh", "SkinnedMeshError", "MESH_FIELDS", "MeshFields"]

#: the fields a :class:`SkinnedMesh` is built from (``SkinnedMesh.from_attributes`` reads these)
MESH_FIELDS = (
    "skeleton",
    "bind_vertices",
    "faces",
    "inverse_bind",
    "mesh_transform",
    "weight_indices",
    "weight_values",
)


class SkinnedMeshError(TorchrigError, ValueError):
    """A skinned mesh (or samples of it) with a wrong shape or value: names the field, expected and actual."""


def _check_shape(name: str, value: Tensor, expected: tuple[int | str, ...]) -> None:
    """Raise unless ``value.shape`` matches ``expected`` (a letter matches any size)."""
    ok = value.dim() == len(expected) and all(isinstance(e, str) or value.shape[i] == e for i, e in enumerate(expected))
    if not ok:
        shown = "(" + ", ".join(str(e) for e in expected) + ("," if len(expected) == 1 else "") + ")"
        raise SkinnedMeshError(f"SkinnedMesh.{name}: expected shape {shown}, got {tuple(value.shape)}")


@dataclass(frozen=True, eq=False)
class SkinnedMesh:
    """A skeleton-driven mesh: skeleton, bind-pose mesh, bind matrices and (optional) skin weights.

    Fields may be tensors or array-likes (numpy arrays, nested lists); floating ones take the skeleton's
    dtype, indices are long; validated on construction.

    Attributes:
        skeleton: the joint hierarchy (``J`` joints).
        bind_vertices: ``(V, 3)`` vertices as stored, in the bind pose (the mesh node's space).
        faces: ``(F, 3)`` triangle indices into ``bind_vertices``.
        inverse_bind: ``(J, 4, 4)`` inverse bind matrices; default (None): the inverse of the rest
            globals (bind pose = rest pose).
        mesh_transform: ``(4, 4)`` global transform of the skinned mesh node; default identity.
        weight_indices, weight_values: ``(V, K)`` skin weights over the ``J`` joints, or both None.
        mesh_inverse: ``(4, 4)`` ``inv(mesh_transform)``, computed once (not an argument).

    Raises:
        SkinnedMeshError: a wrong shape (the message names the field, the expected and actual shape),
            face indices out of range, non-finite vertices, or only one of the two weight tensors.
    """

    skeleton: Skeleton
    bind_vertices: Tensor
    faces: Tensor
    inverse_bind: Tensor | None = None
    mesh_transform: Tensor | None = None
    weight_indices: Tensor | None = None
    weight_values: Tensor | None = None
    mesh_inverse: Tensor = field(init=False, repr=False)

    def __post_init__(self) -> None:
        def put(name: str, value: Any) -> None:
            object.__setattr__(self, name, value)  # frozen: fields are set once, here

        if not isinstance(self.skeleton, Skeleton):
            raise SkinnedMeshError(f"SkinnedMesh.skeleton: expected a Skeleton, got {type(self.skeleton).__name__}")
        sk, dtype = self.skeleton, self.skeleton.dtype
        J = sk.num_joints
        put("bind_vertices", torch.as_tensor(self.bind_vertices, dtype=dtype))
        put("faces", torch.as_tensor(self.faces, dtype=torch.long))
        _check_shape("bind_vertices", self.bind_vertices, ("V", 3))
        _check_shape("faces", self.faces, ("F", 3))
        V = self.bind_vertices.shape[0]
        if self.faces.numel() and (int(self.faces.min()) < 0 or int(self.faces.max()) >= V):
            raise SkinnedMeshError(
                f"SkinnedMesh.faces: vertex indices must lie in [0, {V}), "
                f"got range [{int(self.faces.min())}, {int(self.faces.max())}]"
            )
        if not bool(torch.isfinite(self.bind_vertices).all()):
            raise SkinnedMeshError("SkinnedMesh.bind_vertices: contains non-finite values")
        ibm = torch.linalg.inv(sk.rest_globals()) if self.inverse_bind is None else self.inverse_bind
        put("inverse_bind", torch.as_tensor(ibm, dtype=dtype))
        _check_shape("inverse_bind", self.inverse_bind, (J, 4, 4))
        mesh = torch.eye(4, dtype=dtype) if self.mesh_transform is None else self.mesh_transform
        put("mesh_transform", torch.as_tensor(mesh, dtype=dtype))
        _check_shape("mesh_transform", self.mesh_transform, (4, 4))
        put("mesh_inverse", torch.linalg.inv(self.mesh_transform))
        if (self.weight_indices is None) != (self.weight_values is None):
            raise SkinnedMeshError("SkinnedMesh: weight_indices and weight_values must be given together")
        if self.weight_indices is not None:
            put("weight_indices", torch.as_tensor(self.weight_indices, dtype=torch.long))
            put("weight_values", torch.as_tensor(self.weight_values, dtype=dtype))
            try:
                check_sparse_weights(self.bind_vertices, self.weight_indices, self.weight_values, J)
            except ValueError as e:
                raise SkinnedMeshError(f"SkinnedMesh.weight_indices/weight_values: {e}") from None

    @classmethod
    def from_attributes(cls, source: Any) -> SkinnedMesh:
        """The skinned mesh of any object with the :data:`MESH_FIELDS` attributes (e.g. a ``GltfSource``)."""
        return cls(**{name: getattr(source, name) for name in MESH_FIELDS})

    # --- sizes
    @property
    def num_vertices(self) -> int:
        return self.bind_vertices.shape[0]

    @property
    def num_joints(self) -> int:
        return self.skeleton.num_joints

    @property
    def num_faces(self) -> int:
        return self.faces.shape[0]

    @property
    def has_weights(self) -> bool:
        return self.weight_indices is not None

    @property
    def dtype(self) -> torch.dtype:
        return self.bind_vertices.dtype

    @property
    def device(self) -> torch.device:
        return self.bind_vertices.device

    # --- copies
    def with_weights(self, weight_indices: Tensor | None, weight_values: Tensor | None) -> SkinnedMesh:
        """The same mesh with other ``(V, K)`` skin weights (validated), or none."""
        return replace(self, weight_indices=weight_indices, weight_values=weight_values)

    def map(self, fn: Callable[[Tensor], Tensor]) -> SkinnedMesh:
        """A copy with ``fn`` applied to every tensor (the skeleton's floating ones included).

        What ``nn.Module.to`` / ``.double()`` / ``.cuda()`` hand a module; not validated again (a dtype
        or device move keeps a valid mesh valid), and ``mesh_inverse`` is mapped, not recomputed.
        """
        out = object.__new__(SkinnedMesh)
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, Tensor):
                value = fn(value)
            elif isinstance(value, Skeleton):
                value = value.map(fn)
            object.__setattr__(out, f.name, value)
        return out

    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> SkinnedMesh:
        """A copy with floating tensors in ``dtype`` and every tensor on ``device`` (None: unchanged)."""
        if dtype is not None and not dtype.is_floating_point:
            raise SkinnedMeshError(f"SkinnedMesh.to: dtype must be a floating dtype, got {dtype}")

        def move(t: Tensor) -> Tensor:
            return t.to(device=device, dtype=dtype if t.is_floating_point() else None)

        return self.map(move)

    # --- samples of this mesh
    def check_samples(self, poses: Tensor, vertices: Tensor | None = None, where: str = "") -> None:
        """Raise unless ``poses`` is ``(Q, J, 4)`` and ``vertices`` ``(Q, V, 3)``, both finite.

        ``where`` prefixes the message (e.g. ``"BakedDeformer: "``).
        """
        J, V = self.num_joints, self.num_vertices
        if poses.dim() != 3 or tuple(poses.shape[1:]) != (J, 4):
            raise SkinnedMeshError(f"{where}poses: expected shape (Q, {J}, 4), got {tuple(poses.shape)}")
        if not bool(torch.isfinite(poses).all()):
            raise SkinnedMeshError(f"{where}poses: contain non-finite values")
        if vertices is None:
            return
        Q = poses.shape[0]
        if tuple(vertices.shape) != (Q, V, 3):
            raise SkinnedMeshError(f"{where}vertices: expected shape ({Q}, {V}, 3), got {tuple(vertices.shape)}")
        if not bool(torch.isfinite(vertices).all()):
            raise SkinnedMeshError(f"{where}vertices: contain non-finite values")


class MeshFields:
    """Read-only shortcuts to the fields of ``self.mesh`` (a :class:`SkinnedMesh`) for a class that holds one:
    ``skeleton``, ``bind_vertices (V, 3)``, ``faces (F, 3)``, ``inverse_bind (J, 4, 4)``, ``mesh_transform (4, 4)``
    (e.g. :class:`~torchrig.io.gltf.GltfSource`, :class:`~torchrig.rig.ConvertedRig`)."""

    mesh: SkinnedMesh

    @property
    def skeleton(self) -> Skeleton:
        return self.mesh.skeleton

    @property
    def bind_vertices(self) -> Tensor:
        return self.mesh.bind_vertices

    @property
    def faces(self) -> Tensor:
        return self.mesh.faces

    @property
    def inverse_bind(self) -> Tensor:
        return self.mesh.inverse_bind

    @property
    def mesh_transform(self) -> Tensor:
        return self.mesh.mesh_transform
