"""Sanity guards of a conversion: a source whose mesh and skinning disagree fails the run, with what disagrees.

A conversion starts from the source's bind mesh and skinning matrices and fits LBS weights on the skeleton. If
those do not describe the source (a bind mesh in another frame than its skinning matrices assume, targets that
are not this mesh deformed by this skeleton), every number after it is meaningless though every stage succeeds.
Two checks catch it, both cheap:

- :func:`check_rest_pose`, before sampling: the source's mesh skinned at the rest pose (its bind vertices, the
  rest skinning matrices ``inv(W_mesh) @ G_j @ IBM_j``, its skin weights) must be the source's rest mesh, within
  ``REST_TOLERANCE`` of the bbox diagonal;
- :func:`check_lbs_refit`, after the fit: the LBS-only refit on the training poses (the fit's last round before
  the first helper) fails the run when its RMSE is both above ``LBS_REFIT_TOLERANCE`` % of the diagonal and above
  ``LBS_REFIT_RATIO`` times the RMS motion of the training targets from the rest mesh (the skeleton explains less
  than three quarters of the motion). Measured (60 two-step poses, RMSE / motion, % of the diagonal):
  RiggedSimple DQS 0.47 / 55.8, the demos big_arm 0.23 / 39.1, muscle_leg 0.09 / 64.2, biped_deltamush
  0.11 / 16.3 -- and Delta Mush on the tiny shared assets, far above 5 % and still right: RiggedSimple
  11.3 / 56.1 (ratio 0.20), SimpleSkin 17.5 / 43.5 (ratio 0.40). Targets that are not this mesh moved by this
  skeleton are off by about their whole motion (ratio about 1).
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchrig.deformers.base import Deformer, NotEvaluableError
from torchrig.errors import TorchrigError
from torchrig.skinning import lbs

__all__ = [
    "InconsistentSourceError",
    "check_rest_pose",
    "check_lbs_refit",
    "REST_TOLERANCE",
    "LBS_REFIT_TOLERANCE",
    "LBS_REFIT_RATIO",
]

#: largest distance, as a fraction of the bbox diagonal, between the skinned rest pose and the source's rest mesh
REST_TOLERANCE = 1e-3
#: LBS-only training RMSE, % of the bbox diagonal, above which the refit is compared with the motion
LBS_REFIT_TOLERANCE = 5.0
#: largest LBS-only training RMSE over the RMS motion of the training targets from the rest mesh (above the tolerance)
LBS_REFIT_RATIO = 0.5


class InconsistentSourceError(TorchrigError, ValueError):
    """The source's mesh, skinning and deformations disagree: converting it would give meaningless numbers."""


def _where(source: Deformer) -> str:
    info = getattr(source, "source_info", {}) or {}
    path = info.get("path")
    return f"source {source.name!r}" + (f" ({path})" if path else "")


def check_rest_pose(source: Deformer) -> None:
    """Raise unless the source's bind mesh, skinned at the rest pose, is its rest mesh (module docstring).

    Without skin weights the rest skinning matrices are applied as one (each joint's must give the rest mesh
    where it is used, so the bind vertices themselves are compared when they all are the identity).

    Raises:
        InconsistentSourceError: names the source, the largest distance (% of the diagonal) and the vertex.
    """
    try:
        with torch.no_grad():
            rest = source.rest_vertices()
    except (NotEvaluableError, NotImplementedError):
        return  # a rig that cannot deform at all: nothing to compare with
    with torch.no_grad():
        m = source.skin_transforms(source.skeleton.rest_pose(1).to(source.bind_vertices))
        if source.weight_indices is not None:
            skinned = lbs(source.bind_vertices, m, source.weight_indices, source.weight_values)[0]
        else:
            eye = torch.eye(4, dtype=m.dtype, device=m.device)
            skinned = source.bind_vertices if bool((m - eye).abs().max() <= 1e-6) else None
    diag = float(torch.linalg.norm(rest.max(0).values - rest.min(0).values).clamp(min=1e-30))
    if skinned is None:
        raise InconsistentSourceError(
            f"{_where(source)}: the rest pose does not reproduce the source: its rest skinning matrices "
            "(inv(mesh_transform) @ rest global @ inverse_bind) are not the identity and it has no skin weights to "
            "blend them, so the bind mesh cannot be the rest mesh the fit starts from"
        )
    dist = torch.linalg.norm(skinned.to(rest) - rest, dim=-1)
    worst = int(dist.argmax())
    if float(dist[worst]) > REST_TOLERANCE * diag:
        raise InconsistentSourceError(
            f"{_where(source)}: the rest pose does not reproduce the source: skinning bind_vertices at the rest pose "
            f"(inverse_bind, mesh_transform, skin weights) is up to {100.0 * float(dist[worst]) / diag:.3g} % of the "
            f"bbox diagonal from the source's rest mesh (vertex {worst}; expected at most {100.0 * REST_TOLERANCE:.3g} "
            "%): the bind mesh and the bind matrices are not in one frame"
        )


def check_lbs_refit(history: list[dict], source: Deformer, targets: Tensor) -> None:
    """Raise if the fit's LBS-only refit (its last round without helpers) does not explain the training targets.

    Args:
        history: the fit's rounds (``SSDSFitter.history_``: ``helpers``, ``rmse_pct_bbox`` per round).
        source: the source rig (named in the message; its rest mesh and diagonal measure the motion).
        targets: ``(Q, V, 3)`` the training poses' source vertices.

    Raises:
        InconsistentSourceError: names the source, the RMSE, the motion and the limits (module docstring).
    """
    lbs_only = [h for h in history if int(h.get("helpers", 0)) == 0]
    if not lbs_only:
        return
    rmse = float(lbs_only[-1]["rmse_pct_bbox"])
    if rmse <= LBS_REFIT_TOLERANCE:
        return
    with torch.no_grad():
        rest = source.rest_vertices()
        diag = float(torch.linalg.norm(rest.max(0).values - rest.min(0).values).clamp(min=1e-30))
        motion = 100.0 * float(((targets.to(rest) - rest) ** 2).sum(-1).mean().sqrt()) / diag
    if not rmse <= LBS_REFIT_RATIO * motion:
        raise InconsistentSourceError(
            f"{_where(source)}: the LBS-only refit on the training poses has an RMSE of {rmse:.3g} % of the bbox "
            f"diagonal, {rmse / max(motion, 1e-30):.2f} of the training targets' RMS motion from the rest mesh "
            f"({motion:.3g} %; expected at most {LBS_REFIT_TOLERANCE:g} %, or at most {LBS_REFIT_RATIO:g} of the "
            "motion): the source's deformations are not its bind mesh moved by its skeleton (a bind mesh in another "
            "frame than its skinning matrices, or targets of another mesh, vertex order or skeleton)"
        )
