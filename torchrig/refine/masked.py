"""``refine.method=masked``: the skin weights on their fixed supports and the controller inside its LASSO pattern.

The SSDS fit optimises per-pose helper transforms, but the runtime uses the controller's
*predictions* of them. Refine minimises the vertex error of the rig driven by the controller,

    L(w, C, b) = mean_qi || y_qi - sum_k w_ik X_{q,idx_ik}(ctrl_{C,b}(pose_q)) v_i ||^2,

over the skin weights ``w`` (softmax of logits on each vertex's fixed support: the zero slots stay
exactly zero) and the controller's coefficients ``C`` and intercepts ``b`` (``C * mask``: the L1
sparsity pattern is kept). Adam, full batch. A share of the training poses is held out for
validation and the iterate with the lowest validation error is kept (the starting point included),
so refine never returns a rig worse than it received on those poses. With ``resolve`` (default ``"both"``) the
weights are also re-solved exactly against the controller's predictions before and after the optimisation
(:mod:`torchrig.refine.resolve`).
"""

from __future__ import annotations

import copy
import logging
from dataclasses import replace

import torch
from torch import Tensor

from torchrig.controller import ControllerModule
from torchrig.helper_bones import helper_globals, helper_local_transforms
from torchrig.refine.common import Patience, fixed_joint_points, rig_rows, validation_split
from torchrig.rig import ConvertedRig
from torchrig.skinning import skinning_transforms

__all__ = ["masked_refine"]

log = logging.getLogger("torchrig")


class _Skinner:
    """Vertex predictions of ``rig`` for fixed poses, with the skeleton part precomputed.

    The poses do not change during refine, so each joint slot's transformed vertex
    ``P_qik = M_{q,idx_ik} v_i`` is computed once; only the helper slots (whose transforms come from
    the controller) are recomputed: ``pred_qi = sum_k w_ik P_qik`` split into joint and helper slots.
    """

    def __init__(self, rig: ConvertedRig, poses: Tensor) -> None:
        J = rig.skeleton.num_joints
        self.rig, self.poses, self.J = rig, poses, J
        idx = rig.weight_indices
        self.helper_slot = idx >= J  # (V, K)
        self.globals, self.mesh_inverse, self.fixed = fixed_joint_points(rig, poses, idx)
        self.pair_v, self.pair_k = torch.nonzero(self.helper_slot, as_tuple=True)  # helper (vertex, slot) pairs
        pair_h = idx[self.pair_v, self.pair_k] - J
        order = torch.argsort(pair_h, stable=True)  # pairs grouped by helper
        self.pair_v, self.pair_k, pair_h = self.pair_v[order], self.pair_k[order], pair_h[order]
        counts = torch.bincount(pair_h, minlength=rig.num_helpers).tolist()
        starts = [sum(counts[:h]) for h in range(len(counts))]
        self.by_helper = [self.pair_v[a : a + n] for a, n in zip(starts, counts, strict=True)]

    def __call__(self, module: ControllerModule, weights: Tensor, batch: Tensor | None = None) -> Tensor:
        """Predicted vertices ``(Q, V, 3)`` for weights ``(V, K)`` and the controller's helper TRS
        (only the poses ``batch`` ``(Q',)`` if given: ``(Q', V, 3)``)."""
        pick = (lambda x: x) if batch is None else (lambda x: x.index_select(0, batch))
        poses, globals_ = pick(self.poses), pick(self.globals)
        wj = weights * ~self.helper_slot  # joint slots' weights (V, K)
        pred = sum(wj[None, :, k, None] * pick(self.fixed[k]) for k in range(wj.shape[1]))  # (Q, V, 3)
        if self.pair_v.numel():
            rig = self.rig
            local = helper_local_transforms(*module(poses))  # (Q, H, 4, 4)
            hg = helper_globals(globals_, rig.helper_parents, local)
            mh = skinning_transforms(hg, rig.helper_inverse_bind(), self.mesh_inverse)
            parts = []  # per helper: its vertices transformed, (Q, n_h, 3); no (Q, n, 4, 4) gather
            for h, rows in enumerate(self.by_helper):
                m = mh[:, h]
                parts.append(torch.einsum("qij,nj->qni", m[:, :3, :3], rig.bind_vertices[rows]) + m[:, None, :3, 3])
            w = weights[self.pair_v, self.pair_k]
            pred = pred.index_add(1, self.pair_v, torch.cat(parts, dim=1) * w[None, :, None])
        return pred


def _loss(
    skin: _Skinner, module: ControllerModule, logits: Tensor, targets: Tensor, batch: Tensor | None = None
) -> Tensor:
    """Mean squared vertex error ``mean_qi |pred_qi - y_qi|^2`` of softmax(logits) weights through ``module``
    (over the poses ``batch`` if given; ``targets`` are then those poses' ``(Q', V, 3)``)."""
    weights = torch.softmax(logits, dim=1)  # (V, K); -inf logits (padding) give exactly 0
    return ((skin(module, weights, batch) - targets) ** 2).sum(-1).mean()


def masked_refine(full_rig, module, poses, targets, cfg, tb, bbox_diagonal, validation_every, eval_every):
    # Only vertices with a helper slot see the controller: the others' weights are already the exact
    # optimum of the weights step for the same poses, so refine works on the helper-influenced rows alone.
    J = full_rig.skeleton.num_joints
    rows = torch.nonzero((full_rig.weight_indices >= J).any(1))[:, 0]
    if rows.numel() == 0:
        return full_rig, copy.deepcopy(module).to(torch.float32)
    rig = rig_rows(full_rig, rows)
    targets = targets[:, rows]
    dt = rig.bind_vertices.dtype
    module = copy.deepcopy(module).to(dt).set_trainable(True)
    train, val = validation_split(poses.shape[0], validation_every, poses.device)
    train_skin, val_skin = _Skinner(rig, poses[train]), _Skinner(rig, poses[val])
    train_y, val_y = targets[train], targets[val]
    logits = torch.where(rig.weight_values > 0, rig.weight_values.clamp(min=1e-12).log(), float("-inf"))
    logits = logits.clone().requires_grad_(True)
    params = [logits, module.coef]
    if module.info.get("fit_intercept", True):
        params.append(module.intercept)
    else:  # an anchored controller (features 0 at rest -> rest TRS) stays exact at the rest pose
        module.intercept.requires_grad_(False)
    opt = torch.optim.Adam(params, lr=cfg.lr)

    def snapshot():
        return logits.detach().clone(), copy.deepcopy(module.state_dict())

    with torch.no_grad():
        best_val = float(_loss(val_skin, module, logits, val_y))
    start_val = best_val
    best = snapshot()
    gen = torch.Generator().manual_seed(0)
    Qt, bs = train_y.shape[0], cfg.batch_poses
    flat = Patience(round(cfg.patience * cfg.iterations), cfg.min_improvement, best_val)
    for it in range(1, cfg.iterations + 1):
        opt.zero_grad()
        if 0 < bs < Qt:  # a seeded random minibatch of training poses per step
            batch = torch.randperm(Qt, generator=gen)[:bs].to(train_y.device)
            loss = _loss(train_skin, module, logits, train_y.index_select(0, batch), batch)
        else:
            loss = _loss(train_skin, module, logits, train_y)
        if not torch.isfinite(loss):
            log.warning("refine: non-finite loss at iteration %d; keeping the best iterate so far", it)
            break
        loss.backward()
        opt.step()
        if it % eval_every == 0 or it == cfg.iterations:
            with torch.no_grad():
                v = float(_loss(val_skin, module, logits, val_y))
            if tb is not None:
                tb.add_scalar("refine/train_rmse_pct", 100 * float(loss.detach()) ** 0.5 / bbox_diagonal, it)
                tb.add_scalar("refine/val_rmse_pct", 100 * v**0.5 / bbox_diagonal, it)
            if v < best_val:
                best_val, best = v, snapshot()
            if flat.stop(v, it):
                log.info("refine: held-back error flat for %d steps; stopped at step %d", it - flat.ref_step, it)
                break
    log.info("refine: validation RMSE %.4g -> %.4g", start_val**0.5, best_val**0.5)
    best_logits, best_state = best
    module.set_trainable(False)
    module.load_state_dict(best_state)
    weights = full_rig.weight_values.clone()
    weights[rows] = torch.softmax(best_logits, dim=1).to(weights)
    return replace(full_rig, weight_values=weights), module.to(torch.float32)
