"""Joint refine (``refine.method: joint``): weights, helper binds and a sparse controller, through the controller.

The runtime deforms ``rig.deform(q, *ctrl(q))``; this stage minimises that path's vertex error

    L(w, R0, C, b) = mean_qi || y_qi - sum_k w_ik M_{q, idx_ik}(R0, ctrl_{C,b}(q)) v_i ||^2 / L_0
                     + l1 * sum |C|                                                     (1)

jointly, by autograd, over

* the skin weights ``w = softmax(logits)`` on each vertex's support. Supports are re-selected between
  phases: each phase first optimises the softmax over a wider candidate set (the vertex's support
  plus the bones its mesh neighbours within ``candidate_rings`` rings use, ``K + candidates_extra``
  in all), then keeps each vertex's top ``K`` and continues on those;
* each helper's bind (rest) transform ``R0_h = T(t0) R(q0) S(s0)`` (``train_bind``): the rig's inverse
  bind ``inv(R0_h) IBM_p`` and the controller's decoding rest ``L_qh = T(t0 + y_t) R(q0 r(y_r))
  S(s0 exp(y_s))`` move together, so an anchored controller stays exact at rest;
* the controller ``y = (z C^T + b) * target_std`` as a linear layer. With ``learn_pattern`` all
  ``T x P`` coefficients train (the LASSO pattern is only the start): after every Adam step the L1
  term of (1) is applied as a proximal soft threshold in Adam's metric (:mod:`torchrig.refine.prox`), so
  zeros are exact and the sparsity pattern is learned; the last stage then re-fits the learned
  pattern's coefficients without the L1 term (``debias``, as the relaxed lasso). By default
  (``learn_pattern=False``, which generalised better on muscle_leg, docs/benchmarks.md) the LASSO
  pattern is kept and the coefficients inside it train without L1.

``L_0`` is the starting training loss, which makes ``l1`` relative. Adam with a cosine learning-rate
schedule restarted each stage (down to ``0.05 lr``), minibatches of ``batch_poses`` poses. Every
``validation_every``-th training pose is held back, and the iterate with the lowest held-back error
among the ``K``-sparse ones (the starting point included) is returned, so the result is never worse
than the input on those poses. Only the vertices that have (or may gain) a helper in their support
are optimised: the others' weights are the exact optimum of the fit's weights step already.
"""

from __future__ import annotations

import copy
import logging
import math
from dataclasses import replace

import torch
from torch import Tensor

from torchrig.controller import ControllerModule
from torchrig.controller.features import TARGETS_PER_HELPER, decode_targets
from torchrig.helper_bones import helper_globals, helper_local_transforms
from torchrig.refine.common import Patience, rig_rows, validation_split
from torchrig.refine.prox import adam_prox_l1_
from torchrig.rig import ConvertedRig
from torchrig.rotations import quat_multiply, quat_normalize, rotvec_to_quat, trs_to_matrix
from torchrig.skinning import skinning_transforms
from torchrig.weights import mesh_edges

__all__ = ["candidate_supports", "joint_refine"]

log = logging.getLogger("torchrig")

_MIN_LR_RATIO = 0.05  # cosine schedule floor, as a fraction of cfg.lr


def candidate_supports(
    weight_indices: Tensor, weight_values: Tensor, faces: Tensor, num_bones: int, extra: int, rings: int = 2
) -> tuple[Tensor, Tensor]:
    """Each vertex's candidate bones: its support first, then the bones its mesh neighbours use.

    Neighbour bones are ranked by ``(A^r W)_ib``, the weight mass the vertices within ``rings`` rings
    (``A`` the 0/1 adjacency with self loops) give bone ``b``.

    Args:
        weight_indices, weight_values: ``(V, K)`` the current sparse weights over ``num_bones`` bones.
        faces: ``(F, 3)`` (no faces: no neighbours, the candidates are the supports).
        extra: candidates beyond ``K`` per vertex.

    Returns:
        ``indices (V, K + extra)`` long and ``valid (V, K + extra)`` bool; slots ``< K`` hold the current
        support in its order (``valid`` where its weight is non-zero).
    """
    V, K = weight_indices.shape
    dense = torch.zeros(V, num_bones, dtype=torch.float64, device=weight_values.device)
    dense.scatter_add_(1, weight_indices, weight_values.to(torch.float64))
    own = dense > 0
    score = dense.clone()
    if faces.numel() and rings > 0 and extra > 0:
        e = mesh_edges(faces, V).to(weight_indices.device)
        for _ in range(rings):  # score <- A score (self loop included)
            nxt = score.clone()
            nxt.index_add_(0, e[:, 0], score[e[:, 1]])
            nxt.index_add_(0, e[:, 1], score[e[:, 0]])
            score = nxt
    score = torch.where(own, torch.full_like(score, -1.0), score)  # the support is placed separately
    top = torch.topk(score, min(extra, num_bones), dim=1)
    idx = torch.cat([weight_indices, top.indices], dim=1)
    valid = torch.cat([weight_values > 0, top.values > 0], dim=1)
    if extra > top.indices.shape[1]:  # fewer bones than candidate slots: pad
        pad = extra - top.indices.shape[1]
        idx = torch.cat([idx, idx[:, :1].expand(V, pad)], dim=1)
        valid = torch.cat([valid, valid.new_zeros(V, pad)], dim=1)
    return idx, valid


class _Path:
    """Differentiable runtime path on the working rows: ``pred (Q', R, 3)`` of weights over candidate slots.

    One matrix product per call: with ``W (R, J + H)`` the weights scattered from the candidate slots and
    ``v~ = (v, 1)``, ``pred_ri = sum_{b, k} (W_rb v~_rk) M_{q, b, a, k}``, a ``(R, 4 (J + H)) @ (4 (J + H), 3 Q')``
    product whose cost grows with the rows refine changes. The joints' skinning matrices are fixed (the poses do
    not change) and precomputed; the helpers' come from the controller and the helper binds on every call.
    """

    def __init__(self, rig: ConvertedRig, module: ControllerModule, poses: Tensor, idx: Tensor) -> None:
        J, self.H = rig.skeleton.num_joints, rig.num_helpers
        self.rig, self.module, self.idx, self.bones = rig, module, idx, J + self.H
        v = rig.bind_vertices
        with torch.no_grad():
            self.globals = rig.skeleton.forward_kinematics(poses)  # (Q, J, 4, 4)
            self.mesh_inverse = torch.linalg.inv(rig.mesh_transform)
            mj = skinning_transforms(self.globals, rig.inverse_bind, self.mesh_inverse)
            self.joint_m = mj[..., :3, :].contiguous()  # (Q, J, 3, 4)
            # standardised, clamped controller features, fixed as well (module.forward's first half)
            f = torch.clamp(module.features(poses.to(v.dtype)), module.feature_min, module.feature_max)
            self.z = (f - module.feature_mean) / module.feature_std  # (Q, P)
        self.vh = torch.cat([v, torch.ones_like(v[:, :1])], 1)  # (R, 4)
        self.ibm_parent = rig.inverse_bind[rig.helper_parents]  # (H, 4, 4)

    def __call__(self, weights: Tensor, coef: Tensor, intercept: Tensor, rest: tuple, batch: Tensor | None) -> Tensor:
        pick = (lambda x: x) if batch is None else (lambda x: x.index_select(0, batch))
        m, rig = self.module, self.rig
        R = weights.shape[0]
        dense = weights.new_zeros(R, self.bones).scatter_add(1, self.idx, weights)  # (R, J + H)
        x = (dense[:, :, None] * self.vh[:, None, :]).reshape(R, 4 * self.bones)
        rt, rq, rs = rest
        y = (pick(self.z) @ coef.T + intercept) * m.target_std  # (Q', T), as ControllerModule.forward
        t, q, s = decode_targets(y.reshape(y.shape[0], self.H, TARGETS_PER_HELPER), rt, rq, rs)
        hg = helper_globals(pick(self.globals), rig.helper_parents, helper_local_transforms(t, q, s))
        ibm = torch.linalg.inv(trs_to_matrix(rt, rq, rs)) @ self.ibm_parent
        mh = skinning_transforms(hg, ibm, self.mesh_inverse)  # (Q', H, 4, 4)
        mats = torch.cat([pick(self.joint_m), mh[..., :3, :]], 1)  # (Q', J + H, 3, 4)
        Qb = mats.shape[0]
        pred = x @ mats.permute(1, 3, 0, 2).reshape(4 * self.bones, Qb * 3)  # (R, Q' * 3)
        return pred.reshape(R, Qb, 3).transpose(0, 1)


def joint_refine(full_rig, module, poses, targets, cfg, tb, bbox_diagonal, validation_every, eval_every):
    """See the module docstring; arguments and result as :func:`torchrig.refine.refine`."""
    J, K, H = full_rig.skeleton.num_joints, full_rig.max_influences, full_rig.num_helpers
    extra = int(cfg.candidates_extra)
    cand, valid = candidate_supports(
        full_rig.weight_indices,
        full_rig.weight_values,
        full_rig.faces,
        J + H,
        extra,
        cfg.candidate_rings,
    )
    rows = torch.nonzero(((cand >= J) & valid).any(1))[:, 0]
    if rows.numel() == 0 or H == 0 or cfg.iterations <= 0:
        return full_rig, copy.deepcopy(module).to(torch.float32)
    dt = full_rig.bind_vertices.dtype
    module = copy.deepcopy(module).to(dt)
    rig = rig_rows(full_rig, rows)
    cand, valid, targets = cand[rows], valid[rows], targets[:, rows].to(dt)
    train, val = validation_split(poses.shape[0], validation_every, poses.device)
    tr_path, va_path = _Path(rig, module, poses[train], cand), _Path(rig, module, poses[val], cand)
    tr_y, va_y = targets[train], targets[val]

    # parameters: logits over the candidates, controller coefficients, helper-bind deltas
    dev = rig.bind_vertices.device
    w0 = torch.cat([rig.weight_values, torch.zeros(rows.numel(), cand.shape[1] - K, dtype=dt, device=dev)], 1)
    logits = torch.where(valid & (w0 > 0), w0.clamp(min=1e-12).log(), torch.full_like(w0, -math.inf))
    narrow = logits.clone()  # the K-sparse logits (support slots only)
    wide_init = math.log(1e-3)  # a newly offered candidate starts at ~1e-3 of the vertex's weight
    coef = module.effective_coef().detach().clone().requires_grad_(True)
    anchored = not module.info.get("fit_intercept", True)
    intercept = module.intercept.detach().clone().requires_grad_(not anchored)
    # rigid helpers (scale targets all exactly 0, rest scale 1) keep their scale fixed
    tgt = torch.arange(coef.shape[0], device=coef.device) % TARGETS_PER_HELPER >= 6
    rigid = bool((coef[tgt] == 0).all() and (intercept[tgt] == 0).all() and (module.helper_rest_scale == 1).all())
    frozen = tgt[:, None].expand_as(coef).clone() if rigid else torch.zeros_like(coef, dtype=torch.bool)
    learn_pattern = bool(cfg.learn_pattern)
    if not learn_pattern:  # the LASSO pattern kept, as the masked refine
        frozen |= module.mask == 0
    train_bind = bool(cfg.train_bind)
    d = float(bbox_diagonal)
    bind_t = torch.zeros(H, 3, dtype=dt, device=dev, requires_grad=train_bind)  # rest translation delta / bbox diagonal
    bind_r = torch.zeros(H, 3, dtype=dt, device=dev, requires_grad=train_bind)  # rest rotation delta, rotation vector
    bind_s = torch.zeros(H, 3, dtype=dt, device=dev, requires_grad=train_bind and not rigid)  # log rest-scale delta
    t0, q0, s0 = module.helper_rest_translation, module.helper_rest_rotation, module.helper_rest_scale

    def rest():
        return t0 + d * bind_t, quat_normalize(quat_multiply(q0, rotvec_to_quat(bind_r))), s0 * torch.exp(bind_s)

    def mse(path, y, lg, batch=None):
        yb = y if batch is None else y.index_select(0, batch)
        return ((path(torch.softmax(lg, dim=1), coef * ~frozen, intercept, rest(), batch) - yb) ** 2).sum(-1).mean()

    def val_mse(lg):
        with torch.no_grad():
            return float(mse(va_path, va_y, lg))

    def snapshot(lg):
        return (
            lg.detach().clone(),
            (coef * ~frozen).detach().clone(),
            intercept.detach().clone(),
            [x.detach().clone() for x in rest()],
        )

    with torch.no_grad():
        loss0 = max(float(mse(tr_path, tr_y, narrow)), 1e-30)
    best_val = start_val = val_mse(narrow)
    best = snapshot(narrow)
    l1 = float(cfg.l1)
    phases = max(1, int(cfg.phases))
    debias = bool(cfg.debias)
    per_phase = max(1, cfg.iterations // phases)
    Qt, bs = tr_y.shape[0], cfg.batch_poses
    gen = torch.Generator().manual_seed(0)
    on_cpu = tr_y.device.type == "cpu"
    it = 0
    for phase in range(phases):
        stages = (
            [("wide", per_phase // 2), ("narrow", per_phase - per_phase // 2)] if extra > 0 else [("narrow", per_phase)]
        )
        for stage, steps in stages:
            if stage == "wide":  # offer the new candidates; the current weights stay as they are (up to ~1e-3)
                lg = torch.where(valid & torch.isinf(narrow), torch.full_like(narrow, wide_init), narrow)
                lg = torch.where(valid, lg, torch.full_like(lg, -math.inf))
            else:
                lg = narrow
            lg = lg.detach().clone().requires_grad_(True)
            last = phase == phases - 1 and stage == "narrow"
            if last and debias:  # relaxed lasso: the learned pattern fixed, its coefficients re-fitted without L1
                with torch.no_grad():
                    frozen |= coef == 0
            params = [p for p in (lg, coef, intercept, bind_t, bind_r, bind_s) if p.requires_grad]
            opt = torch.optim.Adam(params, lr=cfg.lr)
            # the stage's minibatches, drawn up front (one host-to-device copy, the same draws on every device)
            batches = (
                torch.stack([torch.randperm(Qt, generator=gen)[:bs] for _ in range(steps)]).to(tr_y.device)
                if 0 < bs < Qt
                else None
            )
            flat = Patience(round(cfg.patience * steps), cfg.min_improvement, best_val)
            for s in range(1, steps + 1):
                it += 1
                for g in opt.param_groups:  # cosine schedule, restarted per stage
                    g["lr"] = cfg.lr * (
                        _MIN_LR_RATIO + (1 - _MIN_LR_RATIO) * 0.5 * (1 + math.cos(math.pi * (s - 1) / steps))
                    )
                opt.zero_grad()
                batch = batches[s - 1] if batches is not None else None
                loss = mse(tr_path, tr_y, lg, batch) / loss0
                evaluate = stage == "narrow" and (s % eval_every == 0 or s == steps)
                if (on_cpu or evaluate) and not torch.isfinite(loss):  # on a GPU only where it syncs anyway
                    log.warning("refine (joint): non-finite loss at iteration %d; keeping the best iterate", it)
                    break
                loss.backward()
                opt.step()
                if learn_pattern and not (last and debias):
                    adam_prox_l1_(coef, opt, l1)
                if evaluate:
                    v = val_mse(lg)
                    if tb is not None:
                        tb.add_scalar("refine/train_rmse_pct", 100 * (float(loss.detach()) * loss0) ** 0.5 / d, it)
                        tb.add_scalar("refine/val_rmse_pct", 100 * v**0.5 / d, it)
                    if v < best_val:
                        best_val, best = v, snapshot(lg)
                    if flat.stop(v, s):
                        log.info("refine (joint): held-back error flat for %d steps; stopped at step %d of %d",
                                 s - flat.ref_step, s, steps)  # fmt: skip
                        break
            with torch.no_grad():
                if stage == "wide":  # re-select: each vertex keeps its K largest candidates
                    keep = torch.topk(torch.softmax(lg, 1), K, dim=1).indices
                    narrow = torch.full_like(lg, -math.inf).scatter(1, keep, lg.gather(1, keep))
                else:
                    narrow = lg.detach().clone()
    log.info(
        "refine (joint): validation RMSE %.4g -> %.4g, controller non-zeros %d -> %d",
        start_val**0.5,
        best_val**0.5,
        int((module.effective_coef() != 0).sum()),
        int((best[1] != 0).sum()),
    )
    return _publish(full_rig, module, rows, cand, K, *best)


def _publish(full_rig, module, rows, cand, K, lg, coef, intercept, rest):
    """The refined rig (rows' supports and weights, helper binds) and controller (coef, mask, rest)."""
    w = torch.softmax(lg, dim=1)
    top = torch.topk(w, K, dim=1)  # exactly the K-sparse support (other slots are 0)
    order = torch.argsort(top.values, dim=1, descending=True)
    wv, slot = top.values.gather(1, order), top.indices.gather(1, order)
    bone = cand.gather(1, slot)
    bone = torch.where(wv > 0, bone, bone[:, :1])  # empty slots point at the main bone with weight 0
    idx, val = full_rig.weight_indices.clone(), full_rig.weight_values.clone()
    idx[rows], val[rows] = bone.to(idx), (wv / wv.sum(1, keepdim=True)).to(val)
    rt, rq, rs = rest
    c = coef.to(module.coef)
    module.set_trainable(False)
    with torch.no_grad():
        module.coef.copy_(c)
        module.mask.copy_((c != 0).to(module.mask))
        module.intercept.copy_(intercept.to(module.intercept))
        module.helper_rest_translation.copy_(rt)
        module.helper_rest_rotation.copy_(rq)
        module.helper_rest_scale.copy_(rs)
    dt = full_rig.helper_rest_translation.dtype
    rig = replace(
        full_rig,
        weight_indices=idx,
        weight_values=val,
        helper_rest_translation=rt.to(dt),
        helper_rest_rotation=rq.to(dt),
        helper_rest_scale=rs.to(dt),
    )
    return rig, module.to(torch.float32)
