"""Held-back error of an SSDS fit through a stand-in controller: the measure of ``fit.max_helpers: auto``.

The SSDS fit has per-pose helper transforms only for its training poses, but what a helper is worth is
its gain *at runtime*, where a controller predicts those transforms from the pose. At every point where
the fit would insert a helper, :func:`heldback_rmse` measures the fit on every ``every``-th training pose
(the held-back poses, ``q % every == every - 1``) with the helpers' local TRS replaced by a ridge
regression from pose features (degree 2, per joint: the controller's default features,
:func:`torchrig.features.pose_features`) to the controller's targets (:func:`torchrig.features.encode_targets`),
fitted on the other training poses' per-pose TRS. The ridge is a closed-form stand-in for the LASSO
controller (one solve of a ``(P, P)`` system, no cross-validation), cheap enough to run at every insertion.
The skin weights were fitted on the held-back poses too (with their own per-pose transforms), so the
measure sees the controller's generalisation loss, not the weights'.
"""

from __future__ import annotations

import logging

import torch
from torch import Tensor

from torchrig.features import decode_targets, encode_targets, pose_features
from torchrig.helper_bones import HelperBones, helper_globals, helper_local_transforms
from torchrig.rotations import quat_conjugate, quat_multiply, quat_normalize
from torchrig.skinning import lbs, skinning_transforms

__all__ = ["heldback_split", "heldback_rmse", "helper_gain", "AutoHelperBudget"]
log = logging.getLogger(__name__)


def heldback_split(num_poses: int, every: int = 10) -> Tensor:
    """``(Q,)`` bool, True for the held-back poses ``q % every == every - 1`` (at least one, the last pose,
    and at least one pose left to fit the regression on when ``Q >= 2``)."""
    if num_poses < 1 or every < 2:
        raise ValueError(f"heldback_split: need num_poses >= 1 and every >= 2, got {num_poses} and {every}")
    held = torch.arange(num_poses) % every == every - 1
    if not bool(held.any()):
        held[-1] = True
    if num_poses >= 2 and bool(held.all()):
        held[0] = False
    return held


@torch.no_grad()
def heldback_rmse(
    poses: Tensor,
    rest_rotations: Tensor,
    vertices: Tensor,
    targets: Tensor,
    joint_globals: Tensor,
    joint_skin: Tensor,
    joint_inverse_bind: Tensor,
    mesh_inverse: Tensor,
    helpers: HelperBones,
    indices: Tensor,
    weights: Tensor,
    held: Tensor,
    ridge: float = 1e-3,
) -> float:
    """RMSE (asset units) of the fit on the held-back poses, helpers driven by a ridge stand-in controller.

    Args:
        poses: ``(Q, J, 4)`` local joint rotations of the training poses.
        rest_rotations: ``(J, 4)`` the joints' rest rotations.
        vertices: ``(V, 3)`` bind vertices.
        targets: ``(Q, V, 3)`` the source's vertices (only the held-back rows are read).
        joint_globals: ``(Q, J, 4, 4)`` joint global transforms; joint_skin ``(Q, J, 4, 4)`` joint skinning matrices.
        joint_inverse_bind: ``(J, 4, 4)``; mesh_inverse ``(4, 4)``.
        helpers: the fit's helpers (``H`` may be 0: then plain LBS of the joints, no regression).
        indices, weights: ``(V, K)`` sparse weights over ``J + H`` bones.
        held: ``(Q,)`` bool, the held-back poses (:func:`heldback_split`).
        ridge: ridge strength relative to the mean diagonal of the features' Gram matrix.
    """
    held = held.to(poses.device)
    dt = torch.float64
    bones = joint_skin[held].to(dt)
    H = helpers.num_helpers
    if H > 0:
        t, q, s = helpers.local()
        y = encode_targets(
            t.to(dt), q.to(dt), s.to(dt), helpers.rest_translation.to(dt), helpers.rest_rotation.to(dt),
            helpers.rest_scale.to(dt),
        ).reshape(poses.shape[0], 9 * H)  # fmt: skip
        rel = quat_multiply(quat_conjugate(quat_normalize(rest_rotations.to(dt))), quat_normalize(poses.to(dt)))
        F = pose_features(rel, degree=2, interactions="joint")  # (Q, P)
        Ff, yf = F[~held], y[~held]
        gram = Ff.T @ Ff
        lam = ridge * float(gram.diagonal().mean().clamp(min=1e-30))
        coef = torch.linalg.solve(gram + lam * torch.eye(gram.shape[0], dtype=dt, device=gram.device), Ff.T @ yf)
        pred = (F[held] @ coef).reshape(-1, H, 9)
        tp, qp, sp = decode_targets(
            pred, helpers.rest_translation.to(dt), helpers.rest_rotation.to(dt), helpers.rest_scale.to(dt)
        )
        hg = helper_globals(joint_globals[held].to(dt), helpers.parents, helper_local_transforms(tp, qp, sp))
        xh = skinning_transforms(hg, helpers.inverse_bind(joint_inverse_bind).to(dt), mesh_inverse.to(dt))
        bones = torch.cat([bones, xh], dim=1)
    predicted = lbs(vertices.to(dt), bones, indices, weights.to(dt))
    return float(((predicted - targets[held].to(dt)) ** 2).sum(-1).mean().sqrt())


def helper_gain(before: float, after: float) -> float:
    """Relative gain of one helper on the held-back RMSE: ``(before - after) / before`` (0 when ``before`` is 0)."""
    return 0.0 if before <= 0 else (before - after) / before


def _copy(x, device=None):
    """Deep copy of nested dicts / lists of tensors (onto ``device`` when given)."""
    if isinstance(x, Tensor):
        return x.detach().clone() if device is None else x.detach().to(device).clone()
    if isinstance(x, dict):
        return {k: _copy(v, device) for k, v in x.items()}
    if isinstance(x, list):
        return [_copy(v, device) for v in x]
    return x


class AutoHelperBudget:
    """The decision of ``fit.max_helpers: auto`` inside :class:`torchrig.fit.ssds.SSDSFitter`.

    At every point where the fit has converged at ``H`` helpers (before inserting the next), :meth:`check`
    measures the held-back RMSE ``E_H`` (:func:`heldback_rmse`) and keeps a snapshot of the fit's state. When
    the helper inserted last gained less than ``min_gain`` (``(E_{H-1} - E_H) / E_{H-1}``,
    :func:`helper_gain`), the fit is restored to the snapshot of ``H - 1`` helpers and ends: the result has
    the helpers whose held-back gain passed the threshold, each one's gain in the history.
    """

    def __init__(self, min_gain: float, every: int = 10) -> None:
        self.min_gain, self.every = float(min_gain), int(every)
        self.prev: float | None = None
        self.snapshot: dict | None = None

    def check(self, fitter, info: dict) -> bool:
        """Measure the converged fit, record ``heldback_rmse_pct`` (and ``heldback_gain``) in ``info``;
        True when the last helper did not pay (the fitter was then restored to ``H - 1`` helpers)."""
        d, hb = fitter._d, fitter._helpers
        idx, w = fitter._current_weights()
        targets = d.Y.reshape(d.V, d.Q, 3).transpose(0, 1)
        held = heldback_split(d.Q, self.every)
        e = heldback_rmse(
            d.poses, d.skeleton.rest_rotations, d.v, targets, d.G, d.M, d.ibm, d.mesh_inv, hb, idx, w, held
        )
        info["heldback_rmse_pct"] = 100.0 * e / d.diag
        gain = None if self.prev is None else helper_gain(self.prev, e)
        last = "" if gain is None else f", gain of the last helper {gain:.4f}"
        log.info("SSDS fit (max_helpers: auto): %d helpers, held-back RMSE %.4f%% of bbox%s",
                 hb.num_helpers, info["heldback_rmse_pct"], last)  # fmt: skip
        if gain is not None:
            info["heldback_gain"] = gain
            if gain < self.min_gain and self.snapshot is not None:
                self._restore(fitter, info)
                return True
        self.prev = e
        self.snapshot = {
            "weights": fitter._sw.state(),
            "allowed": fitter._allowed.clone(),
            "helpers": _copy(hb.state()),
            "vertex_sse": fitter._vertex_sse.clone(),
            "prev_loss": fitter._prev_loss,
            "info": {k: info[k] for k in ("helpers", "loss", "rmse", "rmse_pct_bbox", "heldback_rmse_pct")},
        }
        return False

    def _restore(self, fitter, info: dict) -> None:
        from torchrig.helper_bones import HelperBones
        from torchrig.weights import SparseWeights

        s, dev = self.snapshot, fitter._d.device
        fitter._sw = SparseWeights.from_state(_copy(s["weights"], dev))
        fitter._allowed = s["allowed"].to(dev).clone()
        fitter._helpers = HelperBones.from_state(_copy(s["helpers"], dev), device=dev)
        fitter._vertex_sse = s["vertex_sse"].to(dev).clone()
        fitter._prev_loss = s["prev_loss"]
        fitter._cache, fitter._fallback = None, None
        info["auto_rejected"] = 1  # the helper measured last was given back: info now describes H - 1 helpers
        info.update(s["info"])

    def state(self) -> dict:
        """Plain dict (CPU tensors) for the fitter's ``state_dict``."""
        return {"prev": self.prev, "snapshot": _copy(self.snapshot, "cpu")}

    def load(self, d: dict | None) -> None:
        """Restore :meth:`state` (None: nothing measured yet)."""
        d = d or {}
        self.prev = d.get("prev")
        self.snapshot = _copy(d.get("snapshot"))
