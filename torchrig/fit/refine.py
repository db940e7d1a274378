"""Refine (beyond the paper): weights and controller optimised jointly, end to end, through the controller.

The SSDS fit optimises per-pose helper transforms, but the runtime uses the controller's
*predictions* of them. Refine minimises the vertex error of the rig driven by the controller,

    L(w, C, b) = mean_qi || y_qi - sum_k w_ik X_{q,idx_ik}(ctrl_{C,b}(pose_q)) v_i ||^2,

over the skin weights ``w`` (softmax of logits on each vertex's fixed support: the zero slots stay
exactly zero) and the controller's coefficients ``C`` and intercepts ``b`` (``C * mask``: the L1
sparsity pattern is kept). Adam, full batch. A share of the training poses is held out for
validation and the iterate with the lowest validation error is kept (the starting point included),
so refine never returns a rig worse than it received on those poses. With ``resolve`` (default ``"both"``) the
weights are also re-solved exactly against the controller's predictions before and after the optimisation
(:mod:`torchrig.fit.resolve_step`).
"""

from __future__ import annotations

import copy
import logging
from dataclasses import dataclass, replace
from typing import Literal

import torch
from torch import Tensor

from torchrig.configtools import check_fields, is_int, is_number
from torchrig.controller import ControllerModule
from torchrig.fit.resolve_step import resolve_through_controller
from torchrig.fit.steps import cpu_threads
from torchrig.helper_bones import helper_globals, helper_local_transforms
from torchrig.rig import ConvertedRig
from torchrig.rotations import transform_points
from torchrig.skinning import skinning_transforms

__all__ = ["RefineConfig", "refine"]

log = logging.getLogger("torchrig")


@dataclass
class RefineConfig:
    """Settings of :func:`refine` (the ``refine`` section of a run's config); every field has a default.

    enabled: run it in the pipeline (default True; :func:`refine` itself ignores it).
    iterations: optimiser steps (default 500; 0 returns the input).
    lr: Adam learning rate (default 1e-2).
    batch_poses: training poses per step, a seeded random minibatch (default 64; 0 = all poses).
    num_threads: torch CPU threads while refining (default 1, faster on small shared machines; 0 = torch's).
    method: ``"masked"`` (weights on the fixed supports, coefficients inside the LASSO pattern) or
        ``"joint"`` (:mod:`torchrig.fit.joint`: supports re-selected between phases, helper binds
        trained, and with ``learn_pattern`` every coefficient trained with an L1 proximal step) (default
        ``"joint"``: held-out RMSE 0.88-0.99x ``"masked"``'s on cylinder, psd_arm and muscle_leg,
        1.004x on big_arm, docs/benchmarks.md).
    l1: joint: L1 weight of the controller coefficients, relative to the starting training loss (default 1e-3).
    phases: joint: phases, each a wide stage (softmax over the candidates) then a top-K stage (default 1;
        3 was worse on cylinder: each phase restarts the learning-rate schedule).
    candidates_extra: joint: candidate bones per vertex beyond its K, from its mesh neighbours' supports
        (default 0: the supports stay fixed; 4 gained 0.7-2 % held-out RMSE on muscle_leg and cylinder but
        lost 11 % on the small RiggedSimple/DQS run, docs/benchmarks.md).
    candidate_rings: joint: mesh rings searched for those candidates (default 2).
    train_bind: joint: train the helpers' bind (rest) transforms (default True).
    learn_pattern: joint: learn the controller's sparsity pattern by the L1 proximal step (default False:
        keep the LASSO pattern and train the coefficients inside it; learning it over-fitted muscle_leg).
    debias: joint: the last stage re-fits the learned coefficient pattern without L1 (default True).
    resolve: re-solve every vertex's weights by top-K NNLS against the controller's predicted helper transforms
        on the training poses (:mod:`torchrig.fit.resolve_step`): ``"before"`` refine, ``"after"`` it, ``"both"``
        (default: held-out RMSE 0.1548 -> 0.1509 % on biped_dqs and 0.1864 -> 0.1833 % on quadruped_dqs, every
        clip as good or better, docs/benchmarks.md) or ``"none"`` (the previous behaviour).
    """

    enabled: bool = True
    iterations: int = 500
    lr: float = 1e-2
    batch_poses: int = 64
    num_threads: int = 1
    method: Literal["masked", "joint"] = "joint"
    l1: float = 1e-3
    phases: int = 1
    candidates_extra: int = 0
    candidate_rings: int = 2
    train_bind: bool = True
    learn_pattern: bool = False
    debias: bool = True
    resolve: Literal["none", "before", "after", "both"] = "both"

    def validate(self, key: str = "RefineConfig") -> None:
        """Raise :class:`~torchrig.configtools.ConfigError` naming ``<key>.<field>``, expected and actual value."""
        check_fields(key, self, [
            ("iterations", is_int(self.iterations, 0, 10_000_000), "an integer in [0, 1e7]"),
            ("lr", is_number(self.lr, 0, lo_open=True), "a finite number > 0"),
            ("batch_poses", is_int(self.batch_poses, 0), "an integer >= 0 (0: all poses)"),
            ("num_threads", is_int(self.num_threads, 0, 4096), "an integer in [0, 4096] (0: torch's setting)"),
            ("method", self.method in ("masked", "joint"), "'masked' or 'joint'"),
            ("l1", is_number(self.l1, 0), "a finite number >= 0"),
            ("phases", is_int(self.phases, 1, 100), "an integer in [1, 100]"),
            ("candidates_extra", is_int(self.candidates_extra, 0, 64), "an integer in [0, 64]"),
            ("candidate_rings", is_int(self.candidate_rings, 1, 16), "an integer in [1, 16]"),
            ("resolve", self.resolve in ("none", "before", "after", "both"), "'none', 'before', 'after' or 'both'"),
        ])  # fmt: skip


@torch.no_grad()
def fixed_joint_points(rig: ConvertedRig, poses: Tensor, idx: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """What stays fixed while refining: joint globals ``(Q, J, 4, 4)``, ``inv(mesh)`` ``(4, 4)`` and each
    joint slot's transformed vertex ``M_{q,idx_ik} v_i`` as ``(K, Q, V, 3)`` (one contiguous ``(Q, V, 3)``
    block per slot, so the blend needs no copy) for slots ``idx (V, K)`` over ``J + H`` bones (helper slots
    hold joint 0's, to be masked out)."""
    globals_ = rig.skeleton.forward_kinematics(poses)
    mesh_inverse = torch.linalg.inv(rig.mesh_transform)
    m = skinning_transforms(globals_, rig.inverse_bind, mesh_inverse)  # joints' skin matrices
    joint_idx = torch.where(idx >= rig.skeleton.num_joints, torch.zeros_like(idx), idx)
    v = rig.bind_vertices
    fixed = torch.stack([transform_points(m.index_select(1, joint_idx[:, k]), v) for k in range(idx.shape[1])])
    return globals_, mesh_inverse, fixed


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


def refine(
    rig: ConvertedRig,
    module: ControllerModule,
    poses: Tensor,
    targets: Tensor,
    cfg,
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
        cfg: a :class:`RefineConfig` (validated here): ``method="masked"`` is the algorithm above; ``"joint"`` is
            :func:`torchrig.fit.joint.joint_refine` (supports re-selected, helper binds, L1 proximal controller).
        tb: optional SummaryWriter (``refine/train_rmse_pct``, ``refine/val_rmse_pct``: RMSE over the
            helper-influenced vertices, the only ones refine changes).
        validation_every: every n-th training pose is held out for selecting the best iterate.

    Returns:
        ``(refined rig, refined controller module)``; the inputs are left untouched.
    """
    if poses.shape[0] != targets.shape[0]:
        raise ValueError(f"refine: {poses.shape[0]} poses but {targets.shape[0]} target meshes")
    cfg.validate()
    with cpu_threads(cfg.num_threads, rig.bind_vertices.device):
        if cfg.iterations > 0 and cfg.resolve in ("before", "both"):
            rig = resolve_through_controller(rig, module, poses, targets)
        if cfg.method == "joint":  # supports re-selected, helper binds and a learned sparsity pattern
            from torchrig.fit.joint import joint_refine  # lazy: torchrig.fit.joint imports this module (a cycle)

            args = (cfg, tb, bbox_diagonal, validation_every, eval_every)
            rig, module = joint_refine(rig, module, poses, targets, *args)
        else:
            rig, module = _refine(rig, module, poses, targets, cfg, tb, bbox_diagonal, validation_every, eval_every)
        if cfg.iterations > 0 and cfg.resolve in ("after", "both"):
            rig = resolve_through_controller(rig, module, poses, targets)
        return rig, module


def rig_rows(rig: ConvertedRig, rows: Tensor) -> ConvertedRig:
    """``rig`` restricted to the vertices ``rows (R,)`` (no faces): what refine trains on."""
    return replace(
        rig,
        bind_vertices=rig.bind_vertices[rows],
        faces=rig.faces[:0],
        weight_indices=rig.weight_indices[rows],
        weight_values=rig.weight_values[rows],
    )


def validation_split(Q: int, every: int, device: torch.device | str | None = None) -> tuple[Tensor, Tensor]:
    """Boolean masks ``(train (Q,), val (Q,))``: every ``every``-th pose held back to select the best iterate;
    with too few poses to split, both are all poses (selection on the training poses themselves)."""
    val = torch.arange(Q, device=device) % every == every - 1
    if int(val.sum()) == 0 or int((~val).sum()) == 0:
        val = torch.ones_like(val)
    return (val if bool(val.all()) else ~val), val


def _refine(full_rig, module, poses, targets, cfg, tb, bbox_diagonal, validation_every, eval_every):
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
    log.info("refine: validation RMSE %.4g -> %.4g", start_val**0.5, best_val**0.5)
    best_logits, best_state = best
    module.set_trainable(False)
    module.load_state_dict(best_state)
    weights = full_rig.weight_values.clone()
    weights[rows] = torch.softmax(best_logits, dim=1).to(weights)
    return replace(full_rig, weight_values=weights), module.to(torch.float32)
