"""The weights re-solved against the controller's predictions (``refine.resolve``), around refine.

The SSDS fit solves the weights against the *per-pose* helper transforms; at runtime the controller's
*predictions* drive the helpers. :func:`resolve_through_controller` re-solves every vertex's top-K weights by
non-negative least squares against the skeleton's and the controller-predicted helper skinning matrices on the
training poses (:func:`torchrig.refine.weight_solve.resolve_weights`: exact per vertex, over the bones its 1-ring
already uses, a vertex keeps its weights where the new ones would not lower its training error). It is the last
step of the strongest peer pipeline (docs/benchmarks.md); here it runs before refine (a better start: the exact
optimum of the weights for the LASSO controller) and after it (the exact optimum for the refined controller and
binds). Coincident vertices with equal weights are solved once (their 1-rings merged, as the fit's weld), so
copies of a vertex along a seam keep identical weights; copies whose targets disagree keep their weights.
"""

from __future__ import annotations

import logging
from dataclasses import replace

import torch
from torch import Tensor

from torchrig.controller import ControllerModule
from torchrig.refine.weight_solve import resolve_weights
from torchrig.rig import ConvertedRig

__all__ = ["resolve_through_controller"]

log = logging.getLogger("torchrig")


@torch.no_grad()
def resolve_through_controller(
    rig: ConvertedRig, module: ControllerModule, poses: Tensor, targets: Tensor, rings: int = 1
) -> ConvertedRig:
    """``rig`` with every vertex's weights re-solved against ``module``'s predicted helper transforms.

    Args:
        rig: the converted rig (weights ``(V, K)`` over ``J + H`` bones).
        module: its controller.
        poses: ``(Q, J, 4)`` training poses; targets: ``(Q, V, 3)`` the source's vertices of them.
        rings: candidate bones per vertex: those its ``rings``-ring neighbourhood uses.

    Returns:
        A new rig (weights ``(V, K)``, never a higher training error through ``module`` per vertex).
    """
    if rig.num_helpers == 0:
        return rig
    v, idx, val = rig.bind_vertices, rig.weight_indices, rig.weight_values
    key = torch.cat([v.double(), idx.double(), val.double()], dim=1)
    _, inverse = torch.unique(key, dim=0, return_inverse=True)
    G = int(inverse.max()) + 1
    first = torch.full((G,), v.shape[0], dtype=torch.long, device=v.device).scatter_reduce(
        0, inverse, torch.arange(v.shape[0], device=v.device), reduce="amin"
    )  # (G,) one representative per group of coincident vertices with equal weights
    tgt = targets.to(torch.float64)
    dev = (tgt - tgt[:, first[inverse]]).norm(dim=-1).amax(0)  # (V,) each copy's largest distance to its group's
    tol = 1e-6 * float((v.amax(0) - v.amin(0)).norm().clamp(min=1e-12))
    consistent = ~torch.zeros(G, dtype=torch.bool, device=v.device).index_put_(
        (inverse[dev > tol],), torch.tensor(True, device=v.device)
    )
    bones = rig.bone_transforms(poses.to(v), *(x.to(v) for x in module(poses.to(torch.float32))))
    res = resolve_weights(
        v[first], inverse[rig.faces], bones, targets[:, first], idx[first], val[first], rig.max_influences, rings=rings
    )
    keep = ~consistent[inverse]  # copies whose targets disagree keep their weights
    new_idx = torch.where(keep[:, None], idx, res.weight_indices.to(idx)[inverse])
    new_val = torch.where(keep[:, None], val, res.weight_values.to(val)[inverse])
    log.info(
        "refine: weights re-solved against the controller's predictions: training RMSE %.4g -> %.4g, %d of %d "
        "vertex groups changed",
        res.rmse_before, res.rmse_after, res.changed, G,
    )  # fmt: skip
    return replace(rig, weight_indices=new_idx, weight_values=new_val)
