"""Displacement and dependency measures of per-joint samples (between the two sampling steps).

Displacement and dependency measures (:func:`displacement_dependency`)
----------------------------------------------------------------------
For the per-joint samples ``q`` of joint ``j`` (all other joints at rest), with ``x_i`` the rest mesh:

- displacement ``d_ij = sqrt(mean_q |v_qi - x_i|^2)`` (RMS over joint ``j``'s samples);
- rigid displacement ``r_qi = T_q x_i - x_i`` with ``T_q = M_qj M_0j^-1`` the motion of joint ``j``'s
  skinning matrix from rest (``M = deformer.skin_transforms``);
- subtree dependency ``S_ij = sum_q <v_qi - x_i, r_qi> / sum_q |r_qi|^2``: the per-pose normalised inner
  product ``<delta, r> / |r|^2`` averaged with weights ``|r|^2``, i.e. the least-squares coefficient of
  the observed on the rigid displacement (0 where ``i`` does not move with ``j``, e.g. at its pivot).

Why it recovers LBS weights: rotating only joint ``j`` moves every joint ``k`` of its subtree ``D(j)`` by
the same rigid motion, ``M_qk = T_q M_0k``, and leaves the others at rest, so LBS gives
``v_qi - x_i = sum_(k in D(j)) w_ik (T_q - I) M_0k b_i = (sum_(k in D(j)) w_ik) r_qi`` (with ``M_0k b_i = x_i``,
exact when the rest pose is a rigid image of the bind pose). Hence ``S_ij = sum_(k in D(j)) w_ik``, the
*subtree* weight, and since ``D(j) = {j} + union of D(c)`` over the children ``c`` of ``j``, the per-joint
**dependency** ``dep_ij = clip(S_ij - sum_c S_ic, 0, 1) = w_ij`` for LBS (a child that was not sampled
counts as 0). For other rigs it is the share of the vertex's motion that follows ``j`` rigidly.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from torchrig.deformers.base import Deformer, pose_chunks
from torchrig.errors import InputError
from torchrig.rotations import transform_points

__all__ = ["displacement_dependency", "joint_interactions", "stable_argmax"]


def stable_argmax(x: Tensor, tol: float = 0.0) -> int:
    """Index of the largest entry of ``x (N,)``, ties within ``tol`` (absolute) broken by the lowest index.

    Every greedy choice (farthest point, max coverage, worst vertex) uses it: a plain ``argmax`` picks
    among near-equal values by float rounding, which differs between CPUs, BLAS builds and the source's
    dtype; with a tolerance above the rounding noise the choice is the same everywhere (up to values that
    straddle the tolerance itself).
    """
    if x.dim() != 1 or x.numel() == 0:
        raise InputError(f"stable_argmax: expected a non-empty (N,) tensor, got shape {tuple(x.shape)}")
    top = x.max()
    if tol <= 0 or not bool(torch.isfinite(top)):
        return int(torch.nonzero(x == top)[0, 0])
    return int(torch.nonzero(x >= top - tol)[0, 0])


def _check_poses(deformer: Deformer, poses: Tensor, joint_ids: Tensor) -> None:
    J = deformer.num_joints
    if poses.dim() != 3 or tuple(poses.shape[1:]) != (J, 4):
        raise InputError(f"poses: expected shape (Q, {J}, 4), got {tuple(poses.shape)}")
    if tuple(joint_ids.shape) != (poses.shape[0],):
        raise InputError(f"joint_ids: expected shape ({poses.shape[0]},), got {tuple(joint_ids.shape)}")
    if joint_ids.numel() and (int(joint_ids.min()) < 0 or int(joint_ids.max()) >= J):
        raise InputError(f"joint_ids: must lie in [0, {J}), got range [{int(joint_ids.min())}, {int(joint_ids.max())}]")


class _Measures:
    """Running sums over per-joint samples of ``|delta|^2``, ``<delta, r>`` and ``|r|^2``, per joint and vertex."""

    def __init__(self, deformer: Deformer) -> None:
        ref = deformer.bind_vertices
        rest_pose = deformer.skeleton.rest_pose(1).to(ref)
        self.rest = deformer.deform(rest_pose)[0]  # (V, 3)
        self.m0_inv = torch.linalg.inv(deformer.skin_transforms(rest_pose)[0].double())  # (J, 4, 4) float64
        J, V = deformer.num_joints, self.rest.shape[0]
        z = dict(dtype=torch.float64, device=ref.device)
        self.sq, self.num, self.den = (torch.zeros(J, V, **z) for _ in range(3))
        self.count = torch.zeros(J, **z)
        r64 = self.rest.double()
        self.diag = float(torch.linalg.norm(r64.max(0).values - r64.min(0).values))

    def add(self, m: Tensor, ids: Tensor, vertices: Tensor) -> None:
        """Add samples: skinning matrices ``m (Qc, J, 4, 4)``, rotated joints ``ids (Qc,)``, ``vertices (Qc, V, 3)``."""
        ids = ids.to(self.rest.device)
        m = m.double()
        t = m[torch.arange(ids.shape[0], device=ids.device), ids] @ self.m0_inv[ids]  # T_q = M_qj M_0j^-1
        rest = self.rest.double()  # float64 measures whatever the source's dtype (machine-independent sums)
        rigid = transform_points(t.double()[:, None], rest) - rest  # (Qc, V, 3)
        obs = vertices.double() - rest
        onehot = torch.nn.functional.one_hot(ids, self.count.shape[0]).T.double()  # (J, Qc): sums per joint
        self.sq += onehot @ (obs * obs).sum(-1)
        self.num += onehot @ (obs * rigid).sum(-1)
        self.den += onehot @ (rigid * rigid).sum(-1)
        self.count += onehot.sum(1)

    def finish(
        self, parents: Tensor, per_joint: bool = True, dtype: torch.dtype | None = None
    ) -> tuple[Tensor, Tensor]:
        """``displacement (V, J)`` and ``dependency (V, J)``, computed in float64, returned in ``dtype``
        (default: the source's)."""
        disp = torch.sqrt(self.sq / self.count.clamp(min=1)[:, None])
        # |r| below sqrt(float32 eps) of the bbox diagonal (RMS over the samples): i does not move with j;
        # the same threshold for every source dtype, so a float32 and a float64 source give the same measures
        tol = (math.sqrt(torch.finfo(torch.float32).eps) * self.diag) ** 2 * self.count[:, None]
        s = torch.where(self.den > tol, self.num / self.den.clamp(min=1e-300), torch.zeros_like(self.num))
        if per_joint:  # dep_j = S_j - sum over children S_c (module docstring)
            parents = parents.to(s.device)
            child = parents >= 0
            s = s - torch.zeros_like(s).index_add_(0, parents[child], s[child])
        dt = self.rest.dtype if dtype is None else dtype
        return disp.T.to(dt), s.clamp(0.0, 1.0).T.to(dt)


def displacement_dependency(
    deformer: Deformer, poses: Tensor, joint_ids: Tensor, *, per_joint: bool = True
) -> tuple[Tensor, Tensor]:
    """Displacement and dependency measures of per-joint samples (module docstring).

    Args:
        deformer: an evaluable source rig (J joints, V vertices).
        poses: ``(Q, J, 4)`` per-joint samples: pose ``q`` rotates joint ``joint_ids[q]`` only.
        joint_ids: ``(Q,)`` long.
        per_joint: return the per-joint dependency (the LBS weight); False gives the subtree one ``S``.

    Returns:
        ``displacement (V, J)`` (RMS over each joint's samples of ``|v - v_rest|``, 0 for a joint without
        samples) and ``dependency (V, J)`` in ``[0, 1]``.
    """
    _check_poses(deformer, poses, joint_ids)
    acc = _Measures(deformer)
    poses = poses.to(acc.rest)
    with torch.no_grad():
        for sl in pose_chunks(poses.shape[0], deformer.num_vertices):
            acc.add(deformer.skin_transforms(poses[sl]), joint_ids[sl], deformer.deform(poses[sl]))
    return acc.finish(deformer.skeleton.parents, per_joint)


def joint_interactions(dependency: Tensor, tau: float = 0.1, nonrigid: Tensor | None = None) -> Tensor:
    """Shared dependent vertices of every pair of joints: ``(J, J)`` long (diagonal: each joint's count).

    Vertex ``i`` depends on joint ``j`` when ``dependency[i, j] > tau`` or, with ``nonrigid (V, J)`` given
    (local non-rigid displacement per vertex and joint), when ``nonrigid[i, j] > tau max_i nonrigid[i, j]``.
    """
    if dependency.dim() != 2:
        raise InputError(f"dependency: expected shape (V, J), got {tuple(dependency.shape)}")
    dep = dependency > tau
    if nonrigid is not None:
        if nonrigid.shape != dependency.shape:
            raise InputError(f"nonrigid: expected shape {tuple(dependency.shape)}, got {tuple(nonrigid.shape)}")
        peak = nonrigid.max(0, keepdim=True).values
        dep = dep | ((nonrigid > tau * peak) & (peak > 0))
    d = dep.double()
    return (d.T @ d).round().long()
