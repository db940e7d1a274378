"""What a finished SSDS fit reports in ``metrics.json`` (section ``fit``): its helpers and its controller loss.

- ``helpers``: per helper, in insertion order, its parent joint (name and index), the seed vertex and size of
  the region it was initialised on, and what it bought on the held-back training poses through the stand-in
  controller (:func:`torchrig.fit.heldback.heldback_rmse`): the held-back RMSE before and after it and the
  relative ``heldback_gain``.
- ``rejected_helpers``: the helpers taken out again under ``fit.replace_min_gain`` (their parent joint and held-back
  gain; :mod:`torchrig.fit.replacement`), in order.
- ``heldback_rmse_pct``: the held-back RMSE at each converged helper count ``[0, 1, ..., H]`` (None where not
  measured), the error-vs-H curve of one fit.
- the fit -> controller loss: ``per_pose_train_rmse_pct``, the fitted rig with its per-pose helper transforms on
  the training poses (what the fit reaches), against ``controller_train_rmse_pct``, the same rig with the helper
  transforms predicted by the controller (before refine), and their ratio ``controller_loss_ratio``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from torchrig.fit.ssds import SSDSFitter

__all__ = ["fit_summary", "with_controller_loss"]


def fit_summary(
    fitter: SSDSFitter, train_vertices: Tensor, bbox_diagonal: float, controller_train_rmse_pct: float | None
) -> dict:
    """The ``fit`` section of ``metrics.json`` for a finished fit (see the module docstring).

    Args:
        fitter: the finished :class:`~torchrig.fit.ssds.SSDSFitter`.
        train_vertices: ``(Q, V, 3)`` the source's training vertices (the fit's targets, on the source's vertices).
        bbox_diagonal: the source's bounding-box diagonal (the unit of the % values).
        controller_train_rmse_pct: RMSE on the training poses through the controller, % of the bbox diagonal
            (None: not measured).
    """
    history, rig = fitter.history_, fitter.rig_
    H = rig.num_helpers
    names = rig.skeleton.names
    with torch.no_grad():
        recon = fitter.reconstruct().to(torch.float64)
    y = train_vertices.to(recon)
    diag = float(bbox_diagonal)
    per_pose = 100.0 * float(((recon - y) ** 2).sum(-1).mean().sqrt()) / diag
    curve: list[float | None] = [None] * (H + 1)
    for h in history:  # the measurement of a converged count; a later one of the same count (auto restore) wins
        if "heldback_rmse_pct" in h and h["helpers"] <= H:
            curve[h["helpers"]] = float(h["heldback_rmse_pct"])
    # helpers given back under auto were the last ones; those replaced (replace_min_gain) are marked "rejected"
    inserted = [h for h in history if "parent" in h and not h.get("rejected")][:H]
    helpers = []
    for i, h in enumerate(inserted):
        before, after = curve[i], curve[i + 1]
        gain = None if before is None or after is None or before <= 0 else (before - after) / before
        helpers.append(
            {
                "name": rig.helper_names[i],
                "parent": names[int(h["parent"])],
                "parent_index": int(h["parent"]),
                "seed_vertex": int(h["seed_vertex"]),
                "region_size": int(h["region_size"]),
                "heldback_rmse_pct_before": before,
                "heldback_rmse_pct_after": after,
                "heldback_gain": gain,
            }
        )
    rejected = [
        {"parent": names[int(r["parent"])], "parent_index": int(r["parent"]), "heldback_gain": r["heldback_gain"]}
        for r in (h["helper_rejected"] for h in history if "helper_rejected" in h)
    ]
    summary = {
        "helpers": helpers,
        "rejected_helpers": rejected,
        "heldback_rmse_pct": curve,
        "per_pose_train_rmse_pct": per_pose,
        "controller_train_rmse_pct": None,
        "controller_loss_ratio": None,
        "stop": fitter.stop_reason_,
    }
    return summary if controller_train_rmse_pct is None else with_controller_loss(summary, controller_train_rmse_pct)


def with_controller_loss(summary: dict, controller_train_rmse_pct: float) -> dict:
    """``summary`` (of :func:`fit_summary`) with the training RMSE through the controller and its ratio to the
    per-pose fit's filled in (the controller is fitted after the fit: its loss is known later)."""
    per_pose = summary["per_pose_train_rmse_pct"]
    ok = per_pose > 0 and math.isfinite(controller_train_rmse_pct)
    ratio = controller_train_rmse_pct / per_pose if ok else None
    return {**summary, "controller_train_rmse_pct": controller_train_rmse_pct, "controller_loss_ratio": ratio}
