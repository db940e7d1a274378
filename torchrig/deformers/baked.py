"""Baked samples: a source rig that lives in another tool, given as stored (pose, vertices) pairs.

It can only replay the poses it holds (``evaluable = False``): the sampling stage must draw
from :attr:`BakedDeformer.poses` instead of generating new poses.
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchrig.deformers.base import Deformer, NotEvaluableError
from torchrig.errors import InputError
from torchrig.rotations import quat_normalize
from torchrig.skinned_mesh import SkinnedMesh, SkinnedMeshError
from torchrig.skinning import top_k_weights

__all__ = ["BakedDeformer", "sparse_from_dense"]


def sparse_from_dense(dense: Tensor, max_influences: int = 8) -> tuple[Tensor, Tensor]:
    """Sparse ``(V, K)`` indices and weights from dense ``(V, J)`` weights.

    ``K`` is the largest number of non-zero weights of any vertex, capped at ``max_influences``
    (rows with more keep their largest ones); rows are renormalised to sum 1.
    """
    if dense.dim() != 2:
        raise InputError(f"weights: expected shape (V, J), got {tuple(dense.shape)}")
    k = int((dense > 0).sum(1).max()) if dense.numel() else 1
    return top_k_weights(dense, max(1, min(k, max_influences)))


class BakedDeformer(Deformer):
    """Replays stored deformations: ``deform(rotations)`` looks each pose up among ``poses``.

    The bind pose is the rest pose: the mesh's skinning at the rest pose must be the identity (the
    default ``inverse_bind``, the inverse of the rest globals, and mesh transform do that), so the rest
    mesh is ``mesh.bind_vertices``.

    Args:
        mesh: the skinned mesh: skeleton (J joints), ``(V, 3)`` rest mesh, ``(F, 3)`` triangles and
            optional ``(V, K)`` source skin weights to start from.
        poses: ``(Q, J, 4)`` stored local rotations (normalised here).
        vertices: ``(Q, V, 3)`` the source rig's vertices for each stored pose.
        tolerance: a rotation matches a stored one when, for every joint,
            ``min(|q - p|, |q + p|) <= tolerance`` (unit quaternions; ``q`` and ``-q`` are equal).
        name: what this rig is.
    """

    evaluable = False

    def __init__(
        self, mesh: SkinnedMesh, *, poses: Tensor, vertices: Tensor, tolerance: float = 1e-5, name: str = ""
    ) -> None:
        super().__init__(mesh, name=name)
        rest = self.skin_transforms(mesh.skeleton.rest_pose(1))[0]  # (J, 4, 4), identity when bind = rest
        eye = torch.eye(4, dtype=rest.dtype).expand_as(rest)
        globals_ = torch.cat([mesh.skeleton.rest_globals(), mesh.mesh_transform[None]])
        scale = max(1.0, float(globals_[:, :3, 3].abs().max()))  # rounding grows with the distances
        if not torch.allclose(rest, eye, rtol=0.0, atol=1e-4 * scale):
            raise SkinnedMeshError(
                "BakedDeformer: the mesh's bind pose must be its rest pose (skinning at rest must be the "
                f"identity, it differs by {float((rest - eye).abs().max()):.3g}); leave inverse_bind and "
                "mesh_transform at their defaults and store the rest mesh as bind_vertices"
            )
        dtype = mesh.dtype
        poses = torch.as_tensor(poses, dtype=dtype)
        vertices = torch.as_tensor(vertices, dtype=dtype)
        mesh.check_samples(poses, vertices, "BakedDeformer: ")
        self.tolerance = float(tolerance)
        self.register_buffer("poses", quat_normalize(poses))
        self.register_buffer("vertices", vertices)

    @property
    def num_poses(self) -> int:
        return self.poses.shape[0]

    def rest_vertices(self) -> Tensor:
        """The rest mesh ``(V, 3)`` (bind = rest for baked samples)."""
        return self.bind_vertices.clone()

    def match_poses(self, rotations: Tensor) -> Tensor:
        """Index ``(Q',)`` of the stored pose equal to each of ``rotations (Q', J, 4)``, -1 if none."""
        self.skeleton.check_pose(rotations)
        if rotations.dim() != 3:
            raise InputError(f"rotations: expected shape (Q, J, 4), got {tuple(rotations.shape)}")
        q = rotations.to(self.poses.device, torch.float64)
        p = self.poses.to(torch.float64)
        # exact float64 normalisation of both sides, so a float32 round trip still matches to ~1e-8
        q = q / torch.linalg.norm(q, dim=-1, keepdim=True).clamp(min=1e-300)
        p = p / torch.linalg.norm(p, dim=-1, keepdim=True)
        Qn, J = p.shape[0], p.shape[1]
        pt = p.permute(1, 2, 0)  # (J, 4, Q)
        out = torch.full((q.shape[0],), -1, dtype=torch.long, device=q.device)
        if Qn == 0 or q.shape[0] == 0:
            return out
        block = max(1, 4_000_000 // (Qn * J))
        for s in range(0, q.shape[0], block):
            qb = q[s : s + block].permute(1, 0, 2)  # (J, b, 4)
            # min over the sign of |q -/+ p|^2 = 2 - 2 |q . p| for unit quaternions; worst joint per pair
            d2 = (2.0 - 2.0 * (qb @ pt).abs()).amax(0)  # (b, Q)
            best, idx = d2.min(1)
            out[s : s + block] = torch.where(best <= self.tolerance**2, idx, torch.full_like(idx, -1))
        return out

    def forward(self, rotations: Tensor) -> Tensor:
        """The stored vertices ``(Q', V, 3)`` of ``rotations (Q', J, 4)``.

        Raises:
            NotEvaluableError: some rotations match no stored pose.
        """
        idx = self.match_poses(rotations)
        missing = int((idx < 0).sum())
        if missing:
            raise NotEvaluableError(
                f"{self.name or 'BakedDeformer'}: {missing} of {idx.shape[0]} poses match none of the "
                f"{self.num_poses} stored poses (tolerance {self.tolerance:g}); baked samples can only "
                "replay the poses they store"
            )
        return self.vertices[idx.to(self.vertices.device)]

    deform = forward

    def _deform(self, rotations: Tensor) -> Tensor:
        return self.forward(rotations)
