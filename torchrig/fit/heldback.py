"""Held-back error of an SSDS fit through a stand-in controller: the measure of ``fit.max_helpers: auto``.

The SSDS fit has per-pose helper transforms only for its training poses, but what a helper is worth is
its gain *at runtime*, where a controller predicts those transforms from the pose. At every point where
the fit would insert a helper, :func:`heldback_rmse` measures the fit on every ``every``-th training pose
(the held-back poses, ``q % every == every - 1``) with the helpers' local TRS replaced by a ridge
regression from pose features (degree 2, per joint: the controller's default features,
:func:`torchrig.controller.features.pose_features`) to the controller's targets
(:func:`torchrig.controller.features.encode_targets`),
fitted on the other training poses' per-pose TRS, its strength chosen per target by leave-one-out error
(:func:`ridge_loo`). The ridge is a closed-form stand-in for the cross-validated LASSO controller (one SVD),
cheap enough to run at every insertion; with a fixed small strength it extrapolated badly (on biped_dqs the
first helper then *raised* the held-back RMSE from 0.217 % to 0.338 %).
The skin weights were fitted on the held-back poses too (with their own per-pose transforms), so the
measure sees the controller's generalisation loss, not the weights'.
"""

from __future__ import annotations

import logging

import torch
from torch import Tensor

from torchrig.controller.features import decode_targets, encode_targets, pose_features
from torchrig.errors import InputError
from torchrig.fit.data import FitData
from torchrig.fit.insertion import blend_gain, helper_initialisation
from torchrig.fit.quadratic import homogeneous
from torchrig.fit.snapshot import copy_tree, restore_snapshot, take_snapshot
from torchrig.helper_bones import HelperBones, helper_globals, helper_local_transforms
from torchrig.rotations import quat_conjugate, quat_multiply, quat_normalize
from torchrig.skinning import lbs, skinning_transforms

__all__ = [
    "heldback_split",
    "heldback_rmse",
    "heldback_targets",
    "heldback_predictions",
    "controller_skin_transforms",
    "stand_in_features",
    "candidate_heldback_gain",
    "ridge_loo",
    "helper_gain",
    "AutoHelperBudget",
]
log = logging.getLogger(__name__)


def heldback_split(num_poses: int, every: int = 10) -> Tensor:
    """``(Q,)`` bool, True for the held-back poses ``q % every == every - 1`` (at least one, the last pose,
    and at least one pose left to fit the regression on when ``Q >= 2``)."""
    if num_poses < 1 or every < 2:
        raise InputError(f"heldback_split: need num_poses >= 1 and every >= 2, got {num_poses} and {every}")
    held = torch.arange(num_poses) % every == every - 1
    if not bool(held.any()):
        held[-1] = True
    if num_poses >= 2 and bool(held.all()):
        held[0] = False
    return held


@torch.no_grad()
def heldback_rmse(
    d: FitData, helpers: HelperBones, indices: Tensor, weights: Tensor, held: Tensor, ridge_grid: int = 25
) -> float:
    """RMSE (asset units) of the fit on the held-back poses, helpers driven by a ridge stand-in controller.

    Args:
        d: the fit's data: training poses ``(Q, J, 4)``, the skeleton's rest rotations, bind vertices, targets
            (only the held-back poses' are read), joint globals and skinning matrices ``(Q, J, 4, 4)``.
        helpers: the fit's helpers (``H`` may be 0: then plain LBS of the joints, no regression).
        indices, weights: ``(V, K)`` sparse weights over ``J + H`` bones.
        held: ``(Q,)`` bool, the held-back poses (:func:`heldback_split`).
        ridge_grid: ridge strengths tried per target by :func:`ridge_loo`.
    """
    predicted = heldback_predictions(d, helpers, indices, weights, held, ridge_grid=ridge_grid)
    return float(((predicted - heldback_targets(d, held)) ** 2).sum(-1).mean().sqrt())


def heldback_targets(d: FitData, held: Tensor) -> Tensor:
    """The held-back poses' targets ``(Q_held, V, 3)`` float64."""
    return d.Y.reshape(d.V, d.Q, 3)[:, held.to(d.Y.device)].transpose(0, 1).to(torch.float64)


@torch.no_grad()
def heldback_predictions(
    d: FitData, helpers: HelperBones, indices: Tensor, weights: Tensor, held: Tensor, ridge_grid: int = 25
) -> Tensor:
    """The fit's vertices ``(Q_held, V, 3)`` float64 on the held-back poses, helpers driven by the stand-in
    controller (:func:`controller_skin_transforms`); arguments as :func:`heldback_rmse`."""
    held = held.to(d.poses.device)
    bones = d.M[held].to(torch.float64)
    if helpers.num_helpers > 0:
        bones = torch.cat([bones, controller_skin_transforms(d, helpers, held, ridge_grid)], dim=1)
    return lbs(d.v.to(torch.float64), bones, indices, weights.to(torch.float64))


@torch.no_grad()
def controller_skin_transforms(d: FitData, helpers: HelperBones, held: Tensor | None, ridge_grid: int = 25) -> Tensor:
    """Skinning matrices ``(Q_held, H, 4, 4)`` float64 of the helpers on the held-back poses, their local TRS
    predicted by the ridge stand-in controller (:func:`ridge_loo`) fitted on the other poses' per-pose TRS.

    ``held`` None: the stand-in fitted on every training pose and evaluated on all of them, ``(Q, H, 4, 4)``
    (what a controller reproduces of the per-pose transforms; the pull of ``fit.controller_pull``)."""
    dt, H = torch.float64, helpers.num_helpers
    if held is None:
        fit_on = predict_on = torch.ones(d.Q, dtype=torch.bool, device=d.poses.device)
    else:
        predict_on = held.to(d.poses.device)
        fit_on = ~predict_on
    t, q, s = (x.to(dt) for x in helpers.local())
    rest_t, rest_q, rest_s = (x.to(dt) for x in (helpers.rest_translation, helpers.rest_rotation, helpers.rest_scale))
    rest = {"rest_translation": rest_t, "rest_rotation": rest_q, "rest_scale": rest_s}
    y = encode_targets(t, q, s, **rest).reshape(d.Q, 9 * H)
    F = stand_in_features(d)
    pred = ridge_loo(F[fit_on], y[fit_on], F[predict_on], ridge_grid).reshape(-1, H, 9)
    tp, qp, sp = decode_targets(pred, rest_t, rest_q, rest_s)
    hg = helper_globals(d.G[predict_on].to(dt), helpers.parents, helper_local_transforms(tp, qp, sp))
    return skinning_transforms(hg, helpers.inverse_bind(d.ibm).to(dt), d.mesh_inv.to(dt))


@torch.no_grad()
def candidate_heldback_gain(
    d: FitData, region: Tensor, parent: int, held: Tensor, current: Tensor, rigid: bool = False
) -> float:
    """The squared error a new helper on ``region (N,)`` under ``parent`` removes on the held-back poses through
    the stand-in controller: the insertion score of ``fit.insertion_score: heldback``.

    The helper starts as the insertion would start it (:func:`torchrig.fit.insertion.helper_initialisation`, a
    per-pose similarity of the region); its local TRS on the held-back poses are those the ridge stand-in
    predicts from the other poses (:func:`controller_skin_transforms`), and each region vertex takes its best blend
    weight between ``current (Q_held, V, 3)`` (the fit through the stand-in, :func:`heldback_predictions`) and the
    helper (:func:`torchrig.fit.insertion.blend_gain`). A helper whose per-pose motion no sparse function of the
    pose reproduces scores low, however well it fits the training poses.
    """
    rest_t, t, q, s = helper_initialisation(d, region, parent, rigid=rigid)
    hb = HelperBones(d.Q, rigid=rigid, dtype=d.dtype, device=d.device)
    hb.add(parent, rest_t, t, q, s)
    X = controller_skin_transforms(d, hb, held)[:, 0, :3]  # (Q_held, 3, 4)
    h = (X @ homogeneous(d.v[region].to(torch.float64)).T).transpose(1, 2)  # (Q_held, N, 3)
    targets = heldback_targets(d, held)[:, region]
    return float(blend_gain(current[:, region].to(torch.float64), h, targets).sum())


def stand_in_features(d: FitData) -> Tensor:
    """The controller's default pose features of the training poses ``(Q, P)`` float64 (degree 2, per joint)."""
    dt = torch.float64
    rest = quat_conjugate(quat_normalize(d.skeleton.rest_rotations.to(dt)))
    return pose_features(quat_multiply(rest, quat_normalize(d.poses.to(dt))), degree=2, interactions="joint")


def ridge_loo(X: Tensor, Y: Tensor, X_new: Tensor, grid: int = 25) -> Tensor:
    """Ridge regression of ``Y (n, T)`` on ``X (n, P)`` (both centred, an intercept), its strength chosen per
    target by the exact leave-one-out error, predicted at ``X_new (m, P)``: ``(m, T)``.

    One SVD ``X = U S V^T``; for each of ``grid`` strengths ``lam = s_max^2 10^a``, ``a`` in ``[-8, 1]``, the
    leave-one-out residual of sample ``i`` is ``r_i / (1 - h_ii)`` (``h`` the hat matrix' diagonal), so the
    choice costs no refits; features are scaled to unit standard deviation first (as the LASSO controller's).
    """
    mx, my = X.mean(0), Y.mean(0)
    sd = X.std(0).clamp(min=1e-12)
    Xc, Yc = (X - mx) / sd, Y - my
    U, S, Vt = torch.linalg.svd(Xc, full_matrices=False)
    UtY = U.T @ Yc  # (k, T)
    lams = float(S.max()) ** 2 * torch.logspace(-8, 1, grid, dtype=X.dtype, device=X.device)
    best_err = torch.full((Y.shape[1],), float("inf"), dtype=X.dtype, device=X.device)
    best = torch.zeros(Xc.shape[1], Y.shape[1], dtype=X.dtype, device=X.device)
    for lam in lams:
        f = S**2 / (S**2 + lam)  # (k,) shrinkage
        fit = U @ (f[:, None] * UtY)  # (n, T)
        h = (U**2 * f).sum(1).clamp(max=1 - 1e-9)  # (n,)
        err = (((Yc - fit) / (1 - h)[:, None]) ** 2).sum(0)
        better = err < best_err
        coef = Vt.T @ ((S / (S**2 + lam))[:, None] * UtY)  # (P, T)
        best = torch.where(better[None], coef, best)
        best_err = torch.where(better, err, best_err)
    return my + ((X_new - mx) / sd) @ best


def helper_gain(before: float, after: float) -> float:
    """Relative gain of one helper on the held-back RMSE: ``(before - after) / before`` (0 when ``before`` is 0)."""
    return 0.0 if before <= 0 else (before - after) / before


class AutoHelperBudget:
    """The decision of ``fit.max_helpers: auto`` inside :class:`torchrig.fit.ssds.SSDSFitter`.

    At every point where the fit has converged at ``H`` helpers (before inserting the next), :meth:`check`
    measures the held-back RMSE ``E_H`` (:func:`heldback_rmse`). A count is *accepted* (and a snapshot of the
    fit's state kept) when the helpers added since the last accepted count ``A`` gained at least ``min_gain``
    each on average, ``(E_A - E_H) / E_A / (H - A) >= min_gain`` (:func:`helper_gain`); after ``patience``
    helpers without that, the fit is restored to the accepted snapshot and ends. One helper of little gain
    may thus be followed by one that pays (on biped_dqs the first helper gains 2 %, docs/benchmarks.md).
    A fit already exact to round-off (``E_A`` below ``exact`` bbox diagonals, a plain LBS source) counts every
    gain as 0: relative changes of round-off noise are not gains.
    """

    patience = 2
    exact = 1e-6  # held-back RMSE, in bbox diagonals, below which the fit counts as exact (no gain to be had)

    def __init__(self, min_gain: float, every: int = 10) -> None:
        self.min_gain, self.every = float(min_gain), int(every)
        self.prev: float | None = None  # E_A, the accepted count's held-back RMSE
        self.snapshot: dict | None = None

    def check(self, fitter, info: dict) -> bool:
        """Measure the converged fit, record ``heldback_rmse_pct`` and ``heldback_gain`` (the average gain per
        helper since the last accepted count) in ``info``; True when the fit was restored to that count."""
        d, hb = fitter._d, fitter._helpers
        idx, w = fitter._current_weights()
        e = heldback_rmse(d, hb, idx, w, heldback_split(d.Q, self.every))
        info["heldback_rmse_pct"] = 100.0 * e / d.diag
        H = hb.num_helpers
        gain = None
        if self.prev is not None:
            added = H - int(self.snapshot["info"]["helpers"])
            # a fit already exact to round-off (held-back RMSE < 1e-6 bbox diagonals) gains nothing from a helper
            gain = 0.0 if self.prev < self.exact * d.diag else helper_gain(self.prev, e) / max(added, 1)
            info["heldback_gain"] = gain
        last = "" if gain is None else f", gain per helper since the last accepted count {gain:.4f}"
        msg = "SSDS fit (max_helpers: auto): %d helpers, held-back RMSE %.4f%% of bbox%s"
        log.info(msg, H, info["heldback_rmse_pct"], last)
        if gain is not None and gain < self.min_gain:
            if added >= self.patience:
                self._restore(fitter, info)
                return True
            return False
        self.prev = e
        self.snapshot = take_snapshot(fitter, info)
        return False

    def at_budget(self, fitter, info: dict) -> None:
        """At ``auto_max_helpers`` (the fit ends): restore the accepted snapshot if the last helpers did not pay."""
        if self.snapshot is not None and int(self.snapshot["info"]["helpers"]) < fitter._helpers.num_helpers:
            self._restore(fitter, info)

    def _restore(self, fitter, info: dict) -> None:
        helpers = int(info["helpers"])
        restore_snapshot(fitter, self.snapshot, info)
        info["auto_rejected"] = helpers - int(info["helpers"])  # helpers given back

    def state(self) -> dict:
        """Plain dict (CPU tensors) for the fitter's ``state_dict``."""
        return {"prev": self.prev, "snapshot": copy_tree(self.snapshot, "cpu")}

    def load(self, d: dict | None) -> None:
        """Restore :meth:`state` (None: nothing measured yet)."""
        d = d or {}
        self.prev = d.get("prev")
        self.snapshot = copy_tree(d.get("snapshot"))
