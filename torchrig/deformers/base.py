"""The source-rig interface: a ``Deformer`` maps local joint rotations to deformed vertices."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor, nn

from torchrig.errors import TorchrigError
from torchrig.skeleton import Skeleton
from torchrig.skinning import check_sparse_weights, skinning_transforms

__all__ = ["Deformer", "NotEvaluableError", "pose_chunks"]


class NotEvaluableError(TorchrigError, RuntimeError):
    """Raised by a source rig that can only replay stored poses (baked samples)."""


def pose_chunks(num_poses: int, num_vertices: int, budget: int = 2_000_000) -> list[slice]:
    """Slices of the pose axis so that each chunk touches about ``budget`` (pose, vertex) pairs."""
    step = max(1, budget // max(1, num_vertices))
    return [slice(i, min(i + step, num_poses)) for i in range(0, num_poses, step)]


class Deformer(nn.Module):
    """A source rig: ``deform(rotations (Q, J, 4)) -> vertices (Q, V, 3)``.

    The module only owns rest data (buffers); subclasses implement :meth:`_deform` on a chunk
    of poses. Skinning follows glTF: skin matrix = ``inv(mesh global) @ G_j @ IBM_j`` applied
    to ``bind_vertices``. The *rest mesh* is what the rest pose gives (it differs from
    ``bind_vertices`` when the bind pose is not the nodes' rest pose).

    Args:
        skeleton: the joint hierarchy (J joints).
        bind_vertices: ``(V, 3)`` vertices as stored, in the bind pose.
        faces: ``(F, 3)`` triangle indices.
        inverse_bind: ``(J, 4, 4)``; default: inverse of the rest globals (bind = rest).
        mesh_transform: ``(4, 4)`` global transform of the skinned mesh node (default identity).
        weight_indices, weight_values: optional ``(V, K)`` source skin weights.
        name: what this rig is, for logs and ``rig.json``.
    """

    evaluable: bool = True

    def __init__(
        self,
        skeleton: Skeleton,
        bind_vertices: Tensor,
        faces: Tensor,
        inverse_bind: Tensor | None = None,
        mesh_transform: Tensor | None = None,
        weight_indices: Tensor | None = None,
        weight_values: Tensor | None = None,
        name: str = "",
    ) -> None:
        super().__init__()
        dtype = skeleton.dtype
        self.skeleton = skeleton
        self.name = name
        bind_vertices = torch.as_tensor(bind_vertices, dtype=dtype)
        faces = torch.as_tensor(faces, dtype=torch.long)
        V = bind_vertices.shape[0]
        if bind_vertices.dim() != 2 or bind_vertices.shape[1] != 3:
            raise ValueError(f"bind_vertices: expected shape (V, 3), got {tuple(bind_vertices.shape)}")
        if faces.dim() != 2 or faces.shape[1] != 3:
            raise ValueError(f"faces: expected shape (F, 3), got {tuple(faces.shape)}")
        if faces.numel() and (int(faces.min()) < 0 or int(faces.max()) >= V):
            raise ValueError(f"faces: vertex indices must lie in [0, {V}), got max {int(faces.max())}")
        if not torch.isfinite(bind_vertices).all():
            raise ValueError("bind_vertices: contains non-finite values")
        if inverse_bind is None:
            inverse_bind = torch.linalg.inv(skeleton.rest_globals())
        inverse_bind = torch.as_tensor(inverse_bind, dtype=dtype)
        J = skeleton.num_joints
        if inverse_bind.shape != (J, 4, 4):
            raise ValueError(f"inverse_bind: expected shape ({J}, 4, 4), got {tuple(inverse_bind.shape)}")
        mesh_transform = torch.eye(4, dtype=dtype) if mesh_transform is None else mesh_transform
        mesh_transform = torch.as_tensor(mesh_transform, dtype=dtype)
        self.register_buffer("bind_vertices", bind_vertices)
        self.register_buffer("faces", faces)
        self.register_buffer("inverse_bind", inverse_bind)
        self.register_buffer("mesh_transform", mesh_transform)
        self.register_buffer("mesh_inverse", torch.linalg.inv(mesh_transform))
        if (weight_indices is None) != (weight_values is None):
            raise ValueError("weight_indices and weight_values must be given together")
        if weight_indices is not None:
            weight_indices = torch.as_tensor(weight_indices, dtype=torch.long)
            weight_values = torch.as_tensor(weight_values, dtype=dtype)
            check_sparse_weights(bind_vertices, weight_indices, weight_values, J)
        self.register_buffer("weight_indices", weight_indices)
        self.register_buffer("weight_values", weight_values)
        #: animation clips sampled to poses: name -> ``(T, J, 4)`` local rotations
        self.animations: dict[str, Tensor] = {}

    # --- nn.Module plumbing: keep the skeleton's tensors on the same device / dtype
    def _apply(self, fn: Callable[[Tensor], Tensor], recurse: bool = True):  # type: ignore[override]
        super()._apply(fn, recurse)
        self.skeleton = self.skeleton.map(fn)
        self.animations = {k: fn(v) for k, v in self.animations.items()}
        return self

    @property
    def num_vertices(self) -> int:
        return self.bind_vertices.shape[0]

    @property
    def num_joints(self) -> int:
        return self.skeleton.num_joints

    def skin_transforms(self, rotations: Tensor) -> Tensor:
        """Skeleton skinning matrices ``M_qj``: ``(Q, J, 4, 4)`` from rotations ``(Q, J, 4)``."""
        g = self.skeleton.forward_kinematics(rotations)
        return skinning_transforms(g, self.inverse_bind, self.mesh_inverse)

    def forward(self, rotations: Tensor) -> Tensor:
        """Deformed vertices ``(Q, V, 3)`` for local joint rotations ``(Q, J, 4)`` (chunked over Q)."""
        self.skeleton.check_pose(rotations)
        if rotations.dim() != 3:
            raise ValueError(f"rotations: expected shape (Q, J, 4), got {tuple(rotations.shape)}")
        rotations = rotations.to(self.bind_vertices)
        chunks = pose_chunks(rotations.shape[0], self.num_vertices)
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
