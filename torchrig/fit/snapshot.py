"""A copy of an SSDS fit's state at one helper count, to return to when the helpers after it do not pay.

Used by ``fit.max_helpers: auto`` (:class:`torchrig.fit.heldback.AutoHelperBudget`) and by the replacement of a
helper that does not lower the held-back error (:class:`torchrig.fit.replacement.HelperReplacement`).
"""

from __future__ import annotations

from torch import Tensor

from torchrig.helper_bones import HelperBones
from torchrig.weights import SparseWeights

__all__ = ["copy_tree", "take_snapshot", "restore_snapshot", "SNAPSHOT_INFO"]

#: the round's ``info`` entries a snapshot keeps (and a restore puts back): the restored count's numbers
SNAPSHOT_INFO = ("helpers", "loss", "rmse", "rmse_pct_bbox", "heldback_rmse_pct")


def copy_tree(x, device=None):
    """Deep copy of nested dicts / lists of tensors (onto ``device`` when given)."""
    if isinstance(x, Tensor):
        return x.detach().clone() if device is None else x.detach().to(device).clone()
    if isinstance(x, dict):
        return {k: copy_tree(v, device) for k, v in x.items()}
    if isinstance(x, list):
        return [copy_tree(v, device) for v in x]
    return x


def take_snapshot(fitter, info: dict) -> dict:
    """The fit's weights, allowed bones, helpers, per-vertex error, last loss and last helper's region, and ``info``'s
    :data:`SNAPSHOT_INFO` entries (those present), as copies."""
    return {
        "weights": fitter._sw.state(),  # already copies
        "allowed": fitter._allowed.clone(),
        "helpers": copy_tree(fitter._helpers.state()),
        "vertex_sse": fitter._vertex_sse.clone(),
        "prev_loss": fitter._prev_loss,
        "last_region": None if fitter._last_region is None else fitter._last_region.clone(),
        "info": {k: info[k] for k in SNAPSHOT_INFO if k in info},
    }


def restore_snapshot(fitter, snapshot: dict, info: dict) -> None:
    """Put the fit back to ``snapshot`` (of :func:`take_snapshot`) and ``info``'s entries to its numbers."""
    s, dev = snapshot, fitter._d.device
    fitter._sw = SparseWeights.from_state(copy_tree(s["weights"], dev))
    fitter._allowed = s["allowed"].to(dev).clone()
    fitter._helpers = HelperBones.from_state(copy_tree(s["helpers"], dev), device=dev)
    fitter._vertex_sse = s["vertex_sse"].to(dev).clone()
    fitter._prev_loss = s["prev_loss"]
    region = s.get("last_region")
    fitter._last_region = None if region is None else region.to(dev).clone()
    fitter._cache, fitter._fallback = None, None
    info.update(s["info"])
