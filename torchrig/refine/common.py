"""What both refine methods share: the fixed skeleton part of the skinning, the rows refine trains, the split,
the early stop."""

from __future__ import annotations

from dataclasses import replace

import torch
from torch import Tensor

from torchrig.rig import ConvertedRig
from torchrig.rotations import transform_points
from torchrig.skinning import skinning_transforms

__all__ = ["Patience", "fixed_joint_points", "rig_rows", "validation_split"]


@torch.no_grad()
def fixed_joint_points(rig: ConvertedRig, poses: Tensor, idx: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """What stays fixed while refining: joint globals ``(Q, J, 4, 4)``, ``inv(mesh)`` ``(4, 4)`` and each
    joint slot's transformed vertex ``M_{q,idx_ik} v_i`` as ``(K, Q, V, 3)`` (one contiguous ``(Q, V, 3)``
    block per slot, so the blend needs no copy) for slots ``idx (V, K)`` over ``J + H`` bones (helper slots
    hold joint 0's, to be masked out)."""
    globals_ = rig.skeleton.forward_kinematics(poses)
    mesh_inverse = torch.linalg.inv(rig.mesh_transform)
    m = skinning_transforms(globals_, rig.inverse_bind, mesh_inverse)  # joints' skin matrices
    joint_idx = torch.where(idx >= rig.skeleton.num_joints, torch.zeros_like(idx), idx)
    v = rig.bind_vertices
    fixed = torch.stack([transform_points(m.index_select(1, joint_idx[:, k]), v) for k in range(idx.shape[1])])
    return globals_, mesh_inverse, fixed


def rig_rows(rig: ConvertedRig, rows: Tensor) -> ConvertedRig:
    """``rig`` restricted to the vertices ``rows (R,)`` (no faces): what refine trains on."""
    return replace(
        rig,
        bind_vertices=rig.bind_vertices[rows],
        faces=rig.faces[:0],
        weight_indices=rig.weight_indices[rows],
        weight_values=rig.weight_values[rows],
    )


def validation_split(Q: int, every: int, device: torch.device | str | None = None) -> tuple[Tensor, Tensor]:
    """Boolean masks ``(train (Q,), val (Q,))``: every ``every``-th pose held back to select the best iterate;
    with too few poses to split, both are all poses (selection on the training poses themselves)."""
    val = torch.arange(Q, device=device) % every == every - 1
    if int(val.sum()) == 0 or int((~val).sum()) == 0:
        val = torch.ones_like(val)
    return (val if bool(val.all()) else ~val), val


class Patience:
    """Early stop on the held-back error: stop once it has not fallen by ``min_improvement`` (relative, on the
    RMSE) for ``patience`` steps (``patience = 0``: never stop early).

    Args:
        start: the held-back mean squared error at step ``start_step`` (the reference to improve on).
    """

    def __init__(self, patience: int, min_improvement: float, start: float, start_step: int = 0) -> None:
        self.patience, self.ratio = int(patience), (1.0 - float(min_improvement)) ** 2  # RMSE ratio on the MSE
        self.ref, self.ref_step = start, start_step

    def stop(self, mse: float, step: int) -> bool:
        """Record the held-back MSE at ``step``; True when the run should stop."""
        if mse < self.ref * self.ratio:
            self.ref, self.ref_step = mse, step
            return False
        return self.patience > 0 and step - self.ref_step >= self.patience
