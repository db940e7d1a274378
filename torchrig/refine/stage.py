"""The refine stage: :func:`refine` runs the configured method between the exact weight re-solves."""

from __future__ import annotations

import logging

from torch import Tensor

from torchrig.controller import ControllerModule
from torchrig.errors import InputError
from torchrig.refine.config import RefineConfig
from torchrig.refine.end_to_end import joint_refine
from torchrig.refine.masked import masked_refine
from torchrig.refine.resolve import resolve_through_controller
from torchrig.rig import ConvertedRig
from torchrig.threads import cpu_threads

__all__ = ["refine"]

log = logging.getLogger("torchrig")


def refine(
    rig: ConvertedRig,
    module: ControllerModule,
    poses: Tensor,
    targets: Tensor,
    cfg: RefineConfig,
    tb=None,
    bbox_diagonal: float = 1.0,
    validation_every: int = 10,
    eval_every: int = 10,
) -> tuple[ConvertedRig, ControllerModule]:
    """Jointly optimise ``rig``'s weights and ``module``'s coefficients on the training vertices.

    Args:
        rig: the fitted rig (weights over J + H bones).
        module: its controller (buffers; copied, not modified).
        poses: ``(Q, J, 4)`` training poses; targets: ``(Q, V, 3)`` source vertices.
        cfg: a :class:`RefineConfig` (validated here): ``method="masked"`` is
            :func:`torchrig.refine.masked.masked_refine`; ``"joint"`` is :func:`torchrig.refine.end_to_end.joint_refine`
            (supports re-selected, helper binds, L1 proximal controller).
        tb: optional SummaryWriter (``refine/train_rmse_pct``, ``refine/val_rmse_pct``: RMSE over the
            helper-influenced vertices, the only ones refine changes).
        validation_every: every n-th training pose is held out for selecting the best iterate.

    Returns:
        ``(refined rig, refined controller module)``; the inputs are left untouched.
    """
    if poses.shape[0] != targets.shape[0]:
        raise InputError(f"refine: {poses.shape[0]} poses but {targets.shape[0]} target meshes")
    cfg.validate()
    with cpu_threads(cfg.num_threads, rig.bind_vertices.device):
        if cfg.iterations > 0 and cfg.resolve in ("before", "both"):
            rig = resolve_through_controller(rig, module, poses, targets)
        method = joint_refine if cfg.method == "joint" else masked_refine
        rig, module = method(rig, module, poses, targets, cfg, tb, bbox_diagonal, validation_every, eval_every)
        if cfg.iterations > 0 and cfg.resolve in ("after", "both"):
            rig = resolve_through_controller(rig, module, poses, targets)
        return rig, module
