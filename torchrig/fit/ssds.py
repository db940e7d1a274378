"""SSDS: smooth skinning decomposition with similarity transformations (Mukai 2018), in PyTorch.

See :class:`SSDSFitter` for the objective and the algorithm, :mod:`torchrig.fit.quadratic` for
the quadratic forms that make each block step cheap, :mod:`torchrig.fit.steps` for the steps,
:mod:`torchrig.fit.qp` for the exact weights solver and :mod:`torchrig.fit.insertion` for where
new helpers go.

Cost model (``Q`` poses, ``V`` vertices, ``B = J + H`` bones, ``C`` candidates): the targets are
held once as a float64 ``(V, 3Q)`` matrix; the joints' Gram ``(J, J, 4, 4)`` and correlations
``(V, J, 4)`` are computed once; a round costs one GEMM ``(V, 3Q) @ (3Q, 4H)`` for the helpers'
correlations, one ``(V_h, 3Q) @ (3Q, 4H)`` for the helper step (``V_h`` the vertices a helper
influences), ``O(V C^2)`` per active-set iteration of the weights QP and, per Levenberg-Marquardt iteration of the
helper step (:mod:`torchrig.fit.helper_lm`), ``O(Q (9 m)^3)`` for each group of ``m`` helpers that share
vertices. No round skins all ``Q x V`` (pose, vertex) pairs. Coincident vertices whose targets agree
are fitted once (:mod:`torchrig.fit.weld`).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict

import torch
from torch import Tensor

from torchrig.deformers.base import Deformer
from torchrig.errors import InputError
from torchrig.fit.clusters import residual_clusters
from torchrig.fit.data import FitData, fit_meshes, initial_weights, prepare_data
from torchrig.fit.heldback import (
    AutoHelperBudget,
    candidate_heldback_gain,
    controller_skin_transforms,
    heldback_predictions,
    heldback_rmse,
    heldback_split,
    helper_gain,
    stand_in_features,
)
from torchrig.fit.helper_lm import helper_step_lm
from torchrig.fit.insertion import (
    InsertionScene,
    Ownership,
    RegionRule,
    choose_insertion,
    dilate,
    grow_region,
    helper_initialisation,
    mirror_map,
    mirror_pair,
    owned_by,
    region_parent,
)
from torchrig.fit.quadratic import (
    BoneQuadratics,
    add_displacement_prior,
    extend_quadratics,
    helper_quadratic,
    pose_chunks,
    quadratic_loss,
    vertex_error,
    vertex_quadratic,
)
from torchrig.fit.replacement import HelperReplacement
from torchrig.fit.ssds_config import SSDSConfig
from torchrig.fit.steps import (
    FitDivergedError,
    HelperProblem,
    WeightsProblem,
    helper_step,
    reselect_candidates,
    safeguard_weights,
    solve_weights_qp,
    solve_weights_softmax,
)
from torchrig.fit.weld import WeldMap
from torchrig.helper_bones import HelperBones
from torchrig.rig import ConvertedRig
from torchrig.rotations import quat_standardize
from torchrig.sampling.measures import stable_argmax
from torchrig.skinning import lbs
from torchrig.threads import cpu_threads
from torchrig.weights import SparseWeights, laplacian_smoothness
from torchrig.weights import support_logits as _support_logits

__all__ = ["SSDSConfig", "SSDSFitter", "FitDivergedError"]

_STATE_FORMAT = "torchrig.ssds/1"
log = logging.getLogger(__name__)


class SSDSFitter:
    """Fit sparse skin weights and per-pose helper-bone transforms to a source rig's samples.

    Objective (Mukai 2018, eq. 4), over training poses ``q`` and vertices ``i``::

        E = sum_{q,i} || y_qi - sum_j w_ij M_qj v_i - sum_h w_ih G_qh v_i ||^2
            + lambda Q d^2 sum_{(a,b) in edges} ||w_a - w_b||^2

    ``M_qj`` the skeleton skinning matrices (``source.skin_transforms``), ``G_qh`` the helper
    skinning matrices (per-pose local scale · rotation · translation under the parent joint),
    ``v_i`` bind vertices, ``y_qi`` targets; weights non-negative, summing to one, at most ``K``
    non-zeros; ``d`` the bbox diagonal. The reported ``loss`` is ``E / (Q V d^2)``. The helper step also
    minimises the displacement prior ``nu sum_{q,h} sum_{i: w_ih > 0} ||(G_qh - M_{q,p(h)}) v_i||^2``
    (``fit.helper_prior``, :func:`torchrig.fit.quadratic.add_displacement_prior`), which keeps a helper from
    trading weight for amplitude; it is not part of the reported loss.

    Block-coordinate descent, one *round* = weights step + helper step (Dem Bones style):

    1. weights step (helpers frozen): re-select each vertex's candidates, then the exact
       per-vertex QP (default) or LBFGS/Adam on softmax logits, over ``C`` candidates then the top ``K``;
    2. helper step (weights frozen): LBFGS/Adam on the per-pose helper TRS;
    3. when the loss stalls (``tol``, ``patience``) and the budget allows, insert a helper at the
       worst vertex's region, initialised by a per-pose Umeyama similarity;
    4. stop at the helper budget once converged, at ``target_rmse``, or after ``max_rounds`` (default:
       ``(max_helpers + 1) x max_rounds_per_helper``, which always reaches the helper budget; the last
       history entry's ``stop`` says which, and a round limit that cut the budget short is warned about).

    Learned attributes (after :meth:`fit` or :meth:`load_state_dict`): ``rig_`` (a
    :class:`torchrig.rig.ConvertedRig`), ``helper_translation_ (Q, H, 3)``,
    ``helper_rotation_ (Q, H, 4)``, ``helper_scale_ (Q, H, 3)``, ``history_`` (one dict per
    round: round, helpers, loss, rmse, rmse_pct_bbox, seconds, ...), ``stage_seconds_``.

    Args:
        config: an :class:`SSDSConfig` (default settings if None).
        callbacks: ``f(fitter, info)`` called at the end of every round with that round's
            history entry plus ``final`` (bool) and ``inserted`` (bool).
    """

    def __init__(self, config: SSDSConfig | None = None, callbacks: list[Callable] | None = None) -> None:
        self.config = SSDSConfig() if config is None else config
        self.config.validate()
        self.callbacks = list(callbacks or [])
        self.history_: list[dict] = []
        self.stage_seconds_: dict[str, float] = {}
        self._round = -1
        self._done = False
        self._stall = 0
        self._at_count = 0
        self._prev_loss: float | None = None
        self._has_data = False
        self._cache = None
        self._fallback: tuple[Tensor, Tensor] | None = None
        self._auto: AutoHelperBudget | None = None
        self._replace: HelperReplacement | None = None
        self._heldback_prev: float | None = None
        self._last_region: Tensor | None = None  # the last helper's insertion region (fit.insertion_pairs)
        #: the rig just before the first helper went in: the LBS-only fit of the same data (None until then)
        self.lbs_rig_: ConvertedRig | None = None

    # ============================================================================== public API
    def fit(
        self,
        source: Deformer,
        poses: Tensor,
        vertices: Tensor,
        dependency: Tensor | None = None,
        lock: Tensor | None = None,
        resume_state: dict | None = None,
    ) -> SSDSFitter:
        """Fit to ``vertices (Q, V, 3)`` of ``poses (Q, J, 4)``; returns ``self``.

        Args:
            source: the source rig (skeleton, bind vertices, faces, inverse bind, mesh transform,
                optional skin weights); it is never asked to deform.
            poses: ``(Q, J, 4)`` local joint rotations of the training poses.
            vertices: ``(Q, V, 3)`` the source's deformation of them.
            dependency: optional ``(V, J)`` dependency matrix (initialisation, parent choice).
            lock: optional ``(V,)`` bool, vertices whose initial weights are kept.
            resume_state: a :meth:`state_dict` of an interrupted fit of the same data: continues
                after its last completed round, to the result of an uninterrupted run.
        """
        with cpu_threads(self.config.num_threads, torch.device(self.config.device)):
            return self._fit(source, poses, vertices, dependency=dependency, lock=lock, resume_state=resume_state)

    def _fit(self, source, poses, vertices, *, dependency, lock, resume_state) -> SSDSFitter:
        cfg = self.config
        torch.manual_seed(cfg.seed)
        t0 = time.perf_counter()
        device, dtype = torch.device(cfg.device), getattr(torch, cfg.dtype)
        self._d = prepare_data(source, poses, vertices, dependency, lock, device=device, dtype=dtype, welding=cfg.weld)
        self._has_data = True
        if resume_state is not None:
            self._check_resume(resume_state)
            self.load_state_dict(resume_state)
        else:
            self._init_state()
        self._tick("prepare", t0)
        r = self._round
        while not self._done and r + 1 < self._round_budget():
            r += 1
            t_round = time.perf_counter()
            self._step(self._weights_step, "weights", r)
            self._step(self._helper_step, "helper", r)
            info = self._evaluate(r)
            inserted = self._decide(r, info)
            budget = self._round_budget()  # a replaced helper adds its rounds (replace_min_gain)
            final = self._done or r == budget - 1
            if final:
                info["stop"] = self._stop_reason(info, budget)
            info["seconds"] = time.perf_counter() - t_round
            self.history_.append(dict(info))
            self._round = r
            self._publish()
            for cb in self.callbacks:
                cb(self, dict(info, final=final, inserted=inserted))
        self._publish()
        return self

    def _round_budget(self) -> int:
        """The fit's round budget: :meth:`SSDSConfig.round_budget` with the helpers replaced so far."""
        return self.config.round_budget(0 if self._replace is None else self._replace.total)

    @property
    def stop_reason_(self) -> str:
        """Why the fit ended: ``"helper_budget"``, ``"target_rmse"``, ``"max_rounds"`` or ``"helper_gain"`` (under
        ``max_helpers: auto``, the helpers after the last accepted count gained less than ``auto_min_gain`` on the
        held-back poses and were removed; under ``replace_min_gain``, ``replace_retries + 1`` helpers in a row
        gained less than it) ("" while running)."""
        return str(self.history_[-1].get("stop", "")) if self.history_ else ""

    def _stop_reason(self, info: dict, budget: int) -> str:
        cfg = self.config
        info["helper_budget"] = cfg.helper_budget()
        if info["rmse"] <= cfg.target_rmse * self._d.diag:
            return "target_rmse"
        if info.get("auto_rejected"):
            return "helper_gain"
        if info.get("replace_stop"):
            r = info["helper_rejected"]
            info["stop_detail"] = (
                f"{cfg.replace_retries + 1} helpers in a row gained less than fit.replace_min_gain="
                f"{cfg.replace_min_gain} on the held-back poses (the last {r['heldback_gain']:.4f}); the fit kept "
                f"{self._helpers.num_helpers} of fit.max_helpers={cfg.max_helpers}"
            )
            return "helper_gain"
        if self._done:
            return "helper_budget"
        if self._helpers.num_helpers < cfg.helper_budget():
            cap = f"auto (at most {cfg.auto_max_helpers})" if cfg.max_helpers == "auto" else cfg.max_helpers
            info["stop_detail"] = (
                f"fit.max_rounds={budget} ended the fit with {self._helpers.num_helpers} of fit.max_helpers={cap} "
                f"helpers; raise fit.max_rounds or leave it 0 (automatic: (max_helpers + 1) x max_rounds_per_helper "
                f"= {(cfg.helper_budget() + 1) * cfg.max_rounds_per_helper})"
            )
            log.warning("SSDS fit: %s", info["stop_detail"])
        return "max_rounds"

    def reconstruct(self) -> Tensor:
        """The fitted rig's deformation of the training poses with their fitted helper transforms: ``(Q, V, 3)``."""
        self._require_fitted()
        Q = self._d.poses.shape[0]
        out = []
        with torch.no_grad():
            for sl in pose_chunks(Q, self.rig_.bind_vertices.shape[0]):
                out.append(
                    self.rig_.deform(
                        self._d.poses[sl],
                        self.helper_translation_[sl],
                        self.helper_rotation_[sl],
                        self.helper_scale_[sl],
                    )
                )
        return torch.cat(out, 0)

    def vertex_rmse(self) -> Tensor:
        """Per-vertex RMS error over the training poses (last round): ``(V,)`` over the source's vertices."""
        self._require_fitted()
        return self._d.weld.expand(torch.sqrt(self._vertex_sse / self._d.poses.shape[0]))

    # ============================================================================== the steps
    def _weights_step(self, r: int) -> None:
        t0 = time.perf_counter()
        cfg, sw = self.config, self._sw
        quad = self._quadratics()
        with torch.no_grad():
            idx, w = sw(support=sw.support())
        if cfg.helper_growth > 0 and self._helpers.num_helpers:
            self._grow_helper_reach(idx, w)
        cand, valid, w0 = reselect_candidates(quad, idx, w, self._allowed[:, : sw.num_bones], sw.num_candidates)
        # per vertex, sum_q ||y_qi - P_qi w||^2 = w^T A_i w - 2 b_i^T w + c_i with P_qi = [X_qc v~_i]_c, so
        # A_i[c, d] = v~_i^T S_cd v~_i and b_i[c] = v~_i . T_ic (S, T: quadratic.py): O(V C^2), not O(Q V C)
        A, b = vertex_quadratic(quad.vh, quad.S, quad.T, cand)
        lam = cfg.smoothness * self._d.Q * self._d.diag**2
        start = {"candidates": cand, "valid": valid, "w0": w0, "k": sw.k, "lock": sw.lock}
        problem = WeightsProblem(A, b, **start, smoothness=lam, edges=self._d.edges)
        if cfg.weights_optimizer == "qp":
            w = solve_weights_qp(problem, cfg.smoothness_sweeps)
        else:
            lr = cfg.learning_rates()["weights_lr"]
            method, iterations = cfg.weights_optimizer, cfg.weights_iterations
            w = solve_weights_softmax(problem, self._d.c, self._d.norm, method=method, iterations=iterations, lr=lr)
        self._check_finite(quadratic_loss(w, A, b, self._d.c), "weights", r)
        if cfg.smoothness == 0:  # per vertex: never worse than the step's start or the pre-insertion weights
            others = [self._current_weights()] + ([self._fallback] if self._fallback is not None else [])
            cand, valid, w = safeguard_weights(quad, problem, w, others)
        self._fallback = None
        sw.set_candidates(cand, valid, _support_logits(w, exact=torch.ones_like(sw.lock)))
        self._tick("weights", t0)

    def _grow_helper_reach(self, idx: Tensor, w: Tensor) -> None:
        """Let each helper reach ``helper_growth`` more rings around the vertices it already weights."""
        J, H = self._d.J, self._helpers.num_helpers
        on = (idx >= J) & (w > 0)  # (V, K) slots weighting a helper
        support = torch.zeros(self._d.V, H, dtype=torch.bool, device=idx.device)
        support[torch.nonzero(on)[:, 0], idx[on] - J] = True
        grown = dilate(support, self._d.edges, self.config.helper_growth)
        self._allowed[:, J : J + H] |= grown & ~self._sw.lock[:, None]

    def _helper_step(self, r: int) -> None:
        hb = self._helpers
        if hb.num_helpers == 0:
            return
        t0 = time.perf_counter()
        cfg, J = self.config, self._d.J
        idx, w = self._current_weights()
        is_h = (idx >= J) & (w > 0)
        rows = torch.nonzero(is_h.any(1))[:, 0]
        if rows.numel() == 0:
            return
        idx_a, w_a = idx[rows], w[rows]
        j_a = idx_a < J
        Wj = torch.zeros(rows.numel(), J, dtype=w.dtype, device=w.device)
        Wj.scatter_add_(1, torch.where(j_a, idx_a, 0), torch.where(j_a, w_a, 0.0))
        Wh = torch.zeros(rows.numel(), hb.num_helpers, dtype=w.dtype, device=w.device)
        Wh.scatter_add_(1, torch.where(j_a, 0, idx_a - J), torch.where(j_a, 0.0, w_a))
        # the skeleton part of the prediction enters once per step, through Z_jh (see helper_quadratic)
        SH, R = helper_quadratic(self._d.vh[rows], self._d.Y[rows], Wj, Wh, self._d.M)
        # the helpers' displacement prior nu sum_i ||(X_qh - M_q,p(h)) v~_i||^2 (fixes the weight-amplitude trade)
        X0 = self._d.M[:, hb.parents]
        SH, R, prior = add_displacement_prior(SH, R, self._d.vh[rows], Wh, X0, nu=cfg.helper_prior)
        if cfg.controller_pull > 0 and self._d.Q >= 2:  # toward what a controller reproduces of the transforms
            Xc = controller_skin_transforms(self._d, hb, None).to(SH.dtype)
            SH, R, pull = add_displacement_prior(SH, R, self._d.vh[rows], Wh, Xc, nu=cfg.controller_pull)
            prior += pull
        joints = self._joint_quadratics().rows(rows)  # the affected vertices' error with their helper weights at 0
        energy = vertex_error(joints, torch.where(j_a, idx_a, 0), torch.where(j_a, w_a, 0.0)).sum()
        left = self._d.mesh_inv @ self._d.G[:, hb.parents]
        right = hb.inverse_bind(self._d.ibm)
        lr = cfg.learning_rates()["helper_lr"]
        energy = max(float(energy), 1e-20 * self._d.norm)
        trs = {"translation": hb.translation, "rotation": hb.rotation, "log_scale": hb.log_scale}
        form = {"left": left, "right": right, "SH": SH, "R": R, "energy": energy, "constant": prior}
        problem = HelperProblem(**trs, **form, rigid=hb.rigid, unit=self._d.diag, max_log_scale=cfg.max_log_scale)
        if cfg.helper_optimizer == "lm":  # per-pose Gauss-Newton, analytic Jacobians (no autograd)
            t, q, ls, loss = helper_step_lm(problem, cfg.helper_iterations)
        else:
            t, q, ls, loss = helper_step(problem, cfg.helper_optimizer, cfg.helper_iterations, lr)
        self._check_finite(torch.tensor(loss), "helper", r)
        with torch.no_grad():
            hb.translation.copy_(t)
            hb.rotation.copy_(q)
            hb.log_scale.copy_(ls)
        self._cache = None
        self._tick("helpers", t0)

    def _evaluate(self, r: int) -> dict:
        t0 = time.perf_counter()
        idx, w = self._current_weights()
        self._vertex_sse = vertex_error(self._quadratics(), idx, w)
        sse = float(self._vertex_sse.sum())
        lam = self.config.smoothness * self._d.Q * self._d.diag**2
        smooth = lam * float(laplacian_smoothness(idx, w, self._d.edges)) if lam > 0 else 0.0
        loss = (sse + smooth) / self._d.norm
        self._check_finite(torch.tensor(loss), "evaluation", r)
        rmse = math.sqrt(sse / (self._d.Q * self._d.V))
        self._tick("evaluate", t0)
        return {
            "round": r,
            "helpers": self._helpers.num_helpers,
            "loss": loss,
            "rmse": rmse,
            "rmse_pct_bbox": 100.0 * rmse / self._d.diag,
            **self.config.learning_rates(),
        }

    def _joint_quadratics(self) -> BoneQuadratics:
        """The quadratic forms over the ``J`` joints alone (computed once, :func:`prepare_data`)."""
        return BoneQuadratics(self._d.vh, self._d.S_joints, self._d.T_joints, self._d.c)

    def _quadratics(self) -> BoneQuadratics:
        """The forms over the ``J + H`` bones: Gram ``S (B, B, 4, 4)``, correlations ``T (V, B, 4)`` (cached).

        The joints' blocks never change and are computed once (:func:`prepare_data`); only the helper
        blocks are recomputed after each helper step or insertion (one GEMM ``(V, 3Q) @ (3Q, 4H)``).
        """
        if self._cache is not None:
            return self._cache
        H = self._helpers.num_helpers
        if H == 0:
            self._cache = self._joint_quadratics()
            return self._cache
        with torch.no_grad():
            Xh = self._helpers.skin_transforms(self._d.G, self._d.ibm, self._d.mesh_inv)
        S, T = extend_quadratics(self._d.S_joints, self._d.T_joints, self._d.M, Xh, self._d.Y)
        self._cache = BoneQuadratics(self._d.vh, S, T, self._d.c)
        return self._cache

    def _decide(self, r: int, info: dict) -> bool:
        """Convergence bookkeeping; inserts a helper when due. Returns whether one was inserted."""
        cfg = self.config
        loss = info["loss"]
        prev = self._prev_loss
        rel = math.inf if prev is None or prev <= 0 else (prev - loss) / prev
        self._stall = self._stall + 1 if rel < cfg.tol else 0
        self._at_count += 1
        self._prev_loss = loss
        converged = self._stall >= cfg.patience or self._at_count >= cfg.max_rounds_per_helper
        info["converged"] = int(converged)
        if info["rmse"] <= cfg.target_rmse * self._d.diag:
            self._done = True
            return False
        if not converged:
            return False
        if self._auto is None:  # what the helpers so far are worth through a stand-in controller (heldback.py)
            self._measure_heldback(info)
            if self._replace is not None and self._replace.check(self, info) == "stop":  # replacement.py
                info["replace_stop"] = True
                self._done = True
                return False
        if self._auto is not None and self._auto.check(self, info):  # max_helpers: auto (heldback.py)
            msg = "SSDS fit: the last %d helpers gained %.4f each < fit.auto_min_gain=%g on the held-back poses; %s"
            kept = f"{info['helpers']} helpers kept"
            log.info(msg, info["auto_rejected"], info["heldback_gain"], cfg.auto_min_gain, kept)
            self._done = True
            return False
        if self._helpers.num_helpers >= cfg.helper_budget():
            if self._auto is not None:  # at auto_max_helpers: helpers not yet accepted are given back
                self._auto.at_budget(self, info)
            self._done = True
            return False
        if self._helpers.num_helpers == 0:
            self._publish()
            self.lbs_rig_ = self.rig_
        if self._replace is not None:
            self._replace.before_insert(self, info)
        t0 = time.perf_counter()
        info.update(self._insert_helper())
        self._stall, self._at_count = 0, 0
        self._tick("insertion", t0)
        return True

    def _measure_heldback(self, info: dict) -> None:
        """Record the converged fit's ``heldback_rmse_pct`` and, after the first count, ``heldback_gain``: the
        relative held-back gain of the helper inserted last (:func:`torchrig.fit.heldback.heldback_rmse`)."""
        d = self._d
        held = heldback_split(d.Q)
        if int((~held).sum()) < 2:  # too few poses left to fit the stand-in controller on
            return
        idx, w = self._current_weights()
        e = heldback_rmse(d, self._helpers, idx, w, held)
        info["heldback_rmse_pct"] = 100.0 * e / d.diag
        if self._heldback_prev is not None:
            info["heldback_gain"] = helper_gain(self._heldback_prev, e)
        self._heldback_prev = e

    def _insert_helper(self) -> dict:
        cfg, sw, hb = self.config, self._sw, self._helpers
        idx, w = self._current_weights()
        gain = None
        excluded = [] if self._replace is None else self._replace.excluded  # parents of rejected helpers
        pair = self._mirror_pair(idx, w, excluded) if cfg.insertion_pairs else None
        if pair is not None:  # the last helper's left/right counterpart
            seed, region, parent = pair
        elif cfg.insertion_candidates > 1 or cfg.insertion_clusters > 0:  # several regions over the whole body
            seed, region, parent, gain = self._choose_insertion(idx, w, excluded)
        else:
            seed, region, parent = self._worst_region(idx, w, excluded)
        rest_t, t, q, s = helper_initialisation(self._d, region, parent, rigid=hb.rigid)
        s = s.clamp(math.exp(-cfg.max_log_scale), math.exp(cfg.max_log_scale))
        self._fallback = self._current_weights()
        hb.add(parent, rest_t, t, q, s)
        self._cache = None
        bone = sw.add_bones(1)[0]
        centre = self._d.v[region].mean(0)
        radius = float(torch.linalg.norm(self._d.v[region] - centre, dim=1).max().clamp(min=1e-12))
        near = torch.linalg.norm(self._d.v - centre, dim=1) <= cfg.helper_reach * radius
        self._allowed[:, bone] = near & ~sw.lock
        self._allowed[region[~sw.lock[region]], bone] = True
        sw.insert_candidate(region, bone, cfg.helper_init_weight)
        self._last_region = region.clone()
        out = {"seed_vertex": seed, "parent": parent, "region_size": int(region.numel())}
        if gain is not None:  # the winning candidate's score (squared error, asset units)
            out["insertion_score"] = gain
        return out

    def _replacement(self) -> HelperReplacement | None:
        """The replacement of helpers that do not pay (``fit.replace_min_gain``), or None when off for this fit."""
        cfg, d = self.config, self._d
        fit_poses = int((~heldback_split(d.Q)).sum())
        features = int(stand_in_features(d).shape[1])  # 9 per joint
        per_feature = fit_poses / max(features, 1)
        if not cfg.replaces_helpers(per_feature):
            if cfg.replace_min_gain is not None and cfg.max_helpers != "auto":
                log.info(
                    "SSDS fit: %d training poses for the stand-in controller's %d pose features, %.2f per feature < "
                    "fit.replace_min_poses_per_feature=%g: every helper is kept",
                    fit_poses, features, per_feature, cfg.replace_min_poses_per_feature,
                )  # fmt: skip
            return None
        return HelperReplacement(cfg.replace_min_gain, cfg.replace_retries)

    def _worst_region(self, idx: Tensor, w: Tensor, excluded: list[int]) -> tuple[int, Tensor, int]:
        """The region of the worst vertex (the paper's rule) whose parent is not in ``excluded``: seed, region, parent.

        Seeds that depend mostly on an excluded joint, and regions whose parent is one, are passed over; if every
        region has such a parent, the first one found is taken.
        """
        cfg, d, owner = self.config, self._d, self._ownership(idx, w)
        err = self._vertex_sse.masked_fill(self._sw.lock, -1.0)
        if excluded:
            err = err.masked_fill(owned_by(owner, d.V, excluded), -1.0)
        rule = RegionRule.from_config(cfg, d.V)
        first = None
        while True:
            # the worst vertex; near-ties (a symmetric mesh) to the lowest index, independent of float rounding
            seed = stable_argmax(err, 1e-6 * float(err.max()))
            region = grow_region(seed, d.edges, d.V, rule, self._vertex_sse)
            parent = region_parent(region, owner)
            if parent not in excluded:
                return seed, region, parent
            first = first or (seed, region, parent)
            err[region] = -1.0
            if float(err.max()) <= 0:
                return first

    def _choose_insertion(self, idx: Tensor, w: Tensor, excluded: list[int]) -> tuple[int, Tensor, int, float]:
        cfg, d, hb = self.config, self._d, self._helpers
        with torch.no_grad():
            bones = torch.cat([d.M, hb.skin_transforms(d.G, d.ibm, d.mesh_inv)], dim=1)
            current = lbs(d.v, bones, idx, w)  # (Q, V, 3)
        targets = d.Y.reshape(d.V, d.Q, 3).transpose(0, 1)
        scene = InsertionScene(self._vertex_sse, d.edges, d.v, targets, current, lock=self._sw.lock)
        rule = RegionRule.from_config(cfg, d.V)
        score = None
        held = heldback_split(d.Q)
        if cfg.insertion_score == "heldback" and int((~held).sum()) >= 2:  # the gain through the stand-in controller
            through = heldback_predictions(d, hb, idx, w, held)

            def score(region: Tensor, parent: int) -> float:
                return candidate_heldback_gain(d, region, parent, held, through, rigid=hb.rigid)

        mirror = self._mirror() if cfg.insertion_mirror else None
        owner = self._ownership(idx, w)
        extra = []
        if cfg.insertion_clusters > 0:  # Dem Bones-style: clusters of the residual trajectories (clusters.py)
            extra = residual_clusters(
                targets - current, self._vertex_sse, cfg.insertion_clusters, rule.min_size, rule.max_size, self._sw.lock
            )
        pick = choose_insertion(
            scene, owner, rule, cfg.insertion_candidates, hb.rigid, score=score, mirror=mirror, exclude=excluded,
            extra=extra,
        )  # fmt: skip
        return pick["seed"], pick["region"], pick["parent"], pick["gain"]

    def _mirror_pair(self, idx: Tensor, w: Tensor, excluded: list[int]) -> tuple[int, Tensor, int] | None:
        """``fit.insertion_pairs``: the last helper's counterpart (:func:`~torchrig.fit.insertion.mirror_pair`)."""
        mirror = self._mirror()
        if mirror is None or self._last_region is None:
            return None
        owner, parents = self._ownership(idx, w), self._helpers.parents
        return mirror_pair(self._last_region, mirror, self._sw.lock, self._vertex_sse, owner, parents, excluded)

    def _mirror(self) -> Tensor | None:
        """Each fitted vertex's mirror image (:func:`torchrig.fit.insertion.mirror_map`; computed once)."""
        if not hasattr(self, "_mirror_cache"):
            self._mirror_cache = mirror_map(self._d.v)
        return self._mirror_cache

    def _ownership(self, idx: Tensor, w: Tensor) -> Ownership:
        """Which joint each vertex depends on, for the current weights ``(V, K)``."""
        return Ownership(self._d.J, self._d.dependency, idx, w, self._helpers.parents)

    # ============================================================================== setup
    def _init_state(self) -> None:
        cfg = self.config
        V, J, dev, dt = self._d.V, self._d.J, self._d.device, self._d.dtype
        w_init, prior = initial_weights(self._d, cfg.init_weights)
        C = cfg.candidates or min(J + cfg.helper_budget(), 2 * cfg.max_influences)
        self._sw = SparseWeights.from_dense(
            prior, cfg.max_influences, C, weights=w_init, floor=None, lock=self._d.lock
        ).to(dev)
        self._allowed = torch.zeros(V, J + cfg.helper_budget(), dtype=torch.bool, device=dev)
        sw = self._sw
        self._allowed[:, :J].scatter_(1, sw.candidates, sw.valid)
        self._helpers = HelperBones(self._d.Q, rigid=cfg.rigid_helpers, dtype=dt, device=dev)
        self._vertex_sse = torch.zeros(V, dtype=torch.float64, device=dev)
        self._round, self._done, self._stall, self._at_count, self._prev_loss = -1, False, 0, 0, None
        self._fallback = None
        self._auto = AutoHelperBudget(cfg.auto_min_gain) if cfg.max_helpers == "auto" else None
        self._replace = self._replacement()
        self._heldback_prev = None
        self._last_region = None
        self.history_, self.stage_seconds_ = [], {}
        self._publish()

    # ============================================================================== helpers
    def _current_weights(self) -> tuple[Tensor, Tensor]:
        """The current sparse weights ``(V, K)`` (no autograd)."""
        with torch.no_grad():
            idx, w = self._sw()
        return idx, w.detach()

    def _step(self, fn: Callable[[int], None], step: str, r: int) -> None:
        try:
            fn(r)
        except FitDivergedError as e:
            raise self._diverged(step, r, str(e)) from None

    def _diverged(self, step: str, r: int, what: str) -> FitDivergedError:
        return FitDivergedError(
            f"SSDS fit diverged in the {step} step of round {r} ({self._helpers.num_helpers} helpers): {what}. "
            "Try a smaller learning rate, optimizer 'lbfgs' (or weights_optimizer 'qp'), or dtype 'float64'."
        )

    def _check_finite(self, loss: Tensor, step: str, r: int) -> None:
        if not bool(torch.isfinite(torch.as_tensor(loss)).all()):
            raise self._diverged(step, r, f"the loss is {float(loss)}")

    def _tick(self, stage: str, t0: float) -> None:
        self.stage_seconds_[stage] = self.stage_seconds_.get(stage, 0.0) + time.perf_counter() - t0

    def _require_fitted(self) -> None:
        if not hasattr(self, "rig_"):
            raise RuntimeError("SSDSFitter: call fit() or load_state_dict() first")

    def _helper_names(self) -> list[str]:
        names, taken = [], set(self._d.skeleton.names)
        for h in range(self._helpers.num_helpers):
            n = f"helper_{h}"
            while n in taken:
                n += "_"
            names.append(n)
            taken.add(n)
        return names

    def _publish(self) -> None:
        """Expose the current state as ``rig_`` and ``helper_*_``."""
        idx, w = self._current_weights()
        hb, wm = self._helpers, self._d.weld
        self.rig_ = ConvertedRig(  # on the source's vertex list: welded copies get identical weights
            skeleton=self._d.skeleton,
            bind_vertices=self._d.rig_v,
            faces=self._d.rig_faces,
            inverse_bind=self._d.ibm,
            mesh_transform=self._d.mesh_transform,
            weight_indices=wm.expand(idx),
            weight_values=wm.expand(w),
            helper_parents=hb.parents.clone(),
            helper_rest_translation=hb.rest_translation.clone(),
            helper_rest_rotation=hb.rest_rotation.clone(),
            helper_rest_scale=hb.rest_scale.clone(),
            helper_names=self._helper_names(),
        )
        with torch.no_grad():
            t, q, s = hb.local()
            self.helper_translation_ = t.detach().clone()
            self.helper_rotation_ = quat_standardize(q.detach())
            self.helper_scale_ = s.detach().clone()

    # ============================================================================== state
    def state_dict(self) -> dict:
        """Plain dict (tensors on CPU, ints, floats, lists, dicts) of everything a resume needs."""
        self._require_fitted()

        def cpu(d: dict) -> dict:
            return {k: (v.detach().cpu() if isinstance(v, Tensor) else v) for k, v in d.items()}

        return {
            "format": _STATE_FORMAT,
            "config": asdict(self.config),
            "shape": {"poses": self._d.Q, "vertices": self._d.V, "joints": self._d.J},
            "round": self._round,
            "done": self._done,
            "stall": self._stall,
            "rounds_at_count": self._at_count,
            "prev_loss": self._prev_loss,
            "history": [dict(h) for h in self.history_],
            "stage_seconds": dict(self.stage_seconds_),
            "weights": cpu(self._sw.state()),
            "allowed": self._allowed.cpu(),
            "helpers": cpu(self._helpers.state()),
            "vertex_sse": self._vertex_sse.cpu(),
            "weld_inverse": self._d.weld.inverse.cpu(),
            "fallback": None if self._fallback is None else [x.cpu() for x in self._fallback],
            "auto": None if self._auto is None else self._auto.state(),
            "replace": None if self._replace is None else self._replace.state(),
            "heldback_prev": self._heldback_prev,
            "last_region": None if self._last_region is None else self._last_region.cpu(),
            "poses": self._d.poses.cpu(),
            "rig": {k: (v.cpu() if isinstance(v, Tensor) else v) for k, v in self.rig_.state_dict().items()},
        }

    def load_state_dict(self, d: dict) -> None:
        """Restore a :meth:`state_dict`: ``rig_``, ``helper_*_``, ``history_`` (and, for a resume, the fit state)."""
        if d.get("format") != _STATE_FORMAT:
            raise InputError(f"SSDSFitter.load_state_dict: expected format {_STATE_FORMAT!r}, got {d.get('format')!r}")
        cfg = self.config
        dev, dt = torch.device(cfg.device), getattr(torch, cfg.dtype)
        if not self._has_data:  # no data given: the poses and the rig's fixed parts come from the checkpoint
            rig = ConvertedRig.from_state_dict(d["rig"]).to(dtype=dt, device=dev)
            shape = d["shape"]
            inv = d.get("weld_inverse")
            V0 = rig.bind_vertices.shape[0]
            wm = WeldMap.identity_map(V0, dev) if inv is None else WeldMap.from_inverse(inv.to(dev))
            mesh, rig_mesh = fit_meshes(rig, wm, dev, dt)
            sizes = {"Q": int(shape["poses"]), "V": int(shape["vertices"]), "J": int(shape["joints"])}
            meshes = {"mesh": mesh, "rig_mesh": rig_mesh, "weld": wm}
            self._d = FitData(**sizes, device=dev, dtype=dt, **meshes, poses=d["poses"].to(dev, dt))
        self._round, self._done = int(d["round"]), bool(d["done"])
        self._stall, self._at_count = int(d["stall"]), int(d["rounds_at_count"])
        self._prev_loss = None if d["prev_loss"] is None else float(d["prev_loss"])
        self.history_ = [dict(h) for h in d["history"]]
        self.stage_seconds_ = dict(d["stage_seconds"])
        wd = {k: (v.to(dev) if isinstance(v, Tensor) else v) for k, v in d["weights"].items()}
        wd["logits"] = wd["logits"].to(dt)
        self._sw = SparseWeights.from_state(wd)
        self._allowed = d["allowed"].to(dev)
        hd = {k: (v.to(dev) if isinstance(v, Tensor) else v) for k, v in d["helpers"].items()}
        for k in ("rest_translation", "rest_rotation", "rest_scale", "translation", "rotation", "log_scale"):
            hd[k] = hd[k].to(dt)
        self._helpers = HelperBones.from_state(hd, device=dev)
        self._cache = None
        self._vertex_sse = d["vertex_sse"].to(dev)
        fb = d.get("fallback")
        self._fallback = None if fb is None else (fb[0].to(dev), fb[1].to(dev, dt))
        self._auto = AutoHelperBudget(cfg.auto_min_gain) if cfg.max_helpers == "auto" else None
        if self._auto is not None:
            self._auto.load(d.get("auto"))
        self._replace = self._replacement()
        if self._replace is not None:
            self._replace.load(d.get("replace"))
        self._heldback_prev = d.get("heldback_prev")
        region = d.get("last_region")
        self._last_region = None if region is None else region.to(dev)
        self._publish()

    def _check_resume(self, d: dict) -> None:
        if d.get("format") != _STATE_FORMAT:
            raise InputError(
                f"SSDSFitter.fit(resume_state=...): expected format {_STATE_FORMAT!r}, got {d.get('format')!r}"
            )
        got = (int(d["shape"]["poses"]), int(d["shape"]["vertices"]), int(d["shape"]["joints"]))
        have = (self._d.Q, self._d.V, self._d.J)
        if got != have or int(d["allowed"].shape[1]) != self._d.J + self.config.helper_budget():
            raise InputError(
                f"SSDSFitter.fit(resume_state=...): the checkpoint is for (Q, V, J) = {got} and "
                f"{int(d['allowed'].shape[1]) - got[2]} max helpers; this fit has {have} and "
                f"{self.config.helper_budget()}"
            )
