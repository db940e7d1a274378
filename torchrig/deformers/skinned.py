"""Skinning source rigs: linear blend skinning and dual-quaternion skinning."""

from __future__ import annotations

from torch import Tensor

from torchrig.deformers.base import Deformer
from torchrig.skinning import dqs, lbs

__all__ = ["LBSDeformer", "DQSDeformer"]


class LBSDeformer(Deformer):
    """Linear blend skinning with the rig's weights (``weight_indices``/``weight_values`` required)."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        if self.weight_indices is None:
            raise ValueError(f"{type(self).__name__}: skin weights are required")

    def _deform(self, rotations: Tensor) -> Tensor:
        m = self.skin_transforms(rotations)
        return lbs(self.bind_vertices, m, self.weight_indices, self.weight_values)


class DQSDeformer(LBSDeformer):
    """Dual-quaternion skinning with the rig's weights: no candy-wrapper collapse at twists and bends."""

    def _deform(self, rotations: Tensor) -> Tensor:
        m = self.skin_transforms(rotations)
        return dqs(self.bind_vertices, m, self.weight_indices, self.weight_values)
