"""Skinning source rigs: linear blend skinning and dual-quaternion skinning."""

from __future__ import annotations

from torch import Tensor

from torchrig.deformers.base import Deformer
from torchrig.skinning import dqs

__all__ = ["LBSDeformer", "DQSDeformer"]


class LBSDeformer(Deformer):
    """Linear blend skinning with the mesh's weights: ``LBSDeformer(mesh, name="")`` (weights required)."""

    requires_weights = True

    def _deform(self, rotations: Tensor) -> Tensor:
        return self.blend(self.skin_transforms(rotations))


class DQSDeformer(LBSDeformer):
    """Dual-quaternion skinning with the mesh's weights: no candy-wrapper collapse at twists and bends."""

    def _deform(self, rotations: Tensor) -> Tensor:
        m = self.skin_transforms(rotations)
        return dqs(self.bind_vertices, m, self.weight_indices, self.weight_values)
