"""Dem Bones baseline: rigid helper bones fitted by Dem Bones with the skeleton's bones locked.

Dem Bones (Le & Deng, SIGGRAPH 2012 / 2014; the Electronic Arts library, through the optional
``py-dem-bones`` package: ``pip install torchrig[bench]``) minimises the same objective as torchrig's
SSDS fit, ``sum_qi |v~_qi - sum_b w_ib D_qb v_i|^2`` with convex weights of at most ``K`` non-zeros,
but its bones are **rigid** (rotation + translation, no scale). Here the ``J`` skeleton bones keep
their known skinning matrices ``D_qj = M_qj`` (locked) and ``H`` helper bones are free.

Native API used (``py_dem_bones.DemBonesExt``, double precision; checked against the installed
0.13.1, Dem Bones 1.2.1). Layouts are Dem Bones' own: column vectors, poses are its "frames".

- sizes ``nV = V``, ``nF = Q``, ``nS = 1`` (one subject), ``nB = J + H``;
  ``fStart = [0, Q]`` and ``subjectID = zeros(Q)`` (int32);
- ``u`` ``(3, V)``: bind vertices (the rest shape of subject 0); ``v`` ``(3 Q, V)``: targets, rows
  ``3q .. 3q+2`` are pose ``q``; ``fv``: faces as a list of vertex-index lists (Laplacian smoothing);
- ``m`` ``(4 Q, 4 B)``: bone ``b`` in pose ``q`` is the block ``m[4q:4q+4, 4b:4b+4]``, the matrix that
  maps bind vertices to posed ones (exactly torchrig's skinning matrix);
- ``lockM`` ``(B,)`` int32: ``1`` for the ``J`` joints, ``0`` for helpers. ``computeTranformations``
  skips locked bones (``if (lockM(j)==0)``), so their blocks stay **bit-identical**; this module
  checks that after every solve and raises otherwise;
- ``set_weights((B, V))`` / ``get_weights() -> (B, V)``: dense weights (Dem Bones stores them sparse);
- ``nnz = K``, ``nIters``, ``nTransIters``, ``nWeightsIters``, ``weightsSmooth``, ``weightsSmoothStep``,
  ``transAffine``, ``transAffineNorm``; ``compute()`` runs ``nIters`` x (transformations, weights);
  ``rmse()`` is ``sqrt(sum_qi |err|^2 / (Q V))``.
  ``computeRTB`` is not used: it derives Dem Bones' own bind / local frames (Dem Bones' ``computeBind``
  resets ``lockM`` when ``bind`` is empty); :func:`to_converted_rig` builds torchrig's convention instead.

Initial weights are always supplied. With ``m`` set but no weights, ``DemBones::init`` labels each
vertex with its best bone (``initWeights`` + ``computeLabel``); that code races under OpenMP (the
same input gave RMSE 0.66, 0.35 or 0.20 between runs and thread counts). Supplying the weights skips
it: round 0 labels each vertex, deterministically, with the locked joint whose motion fits it best.

Helper insertion is **one at a time**, like torchrig's own: Dem Bones' weights step only considers,
per vertex, bones that the (Laplacian-smoothed) current weights already give influence, so a helper
left without weight never receives any, and seeding all helpers at once from the skeleton-only
residual would put every seed in the same worst region. After each solve, the worst vertex
(largest ``sum_q |err_qi|^2``) and its ``seed_rings``-ring neighbourhood seed the new helper: its
per-pose transform is the rigid Kabsch fit of those bind vertices to their targets
(:func:`torchrig.rotations.umeyama` without scale: Dem Bones bones are rigid) and its weight on them
is set to one; then Dem Bones re-solves every free transform and all weights (``iterations`` global
iterations per round, so the fit runs ``H + 1`` rounds).

``fit_dembones`` takes no seed: nothing here is random. Dem Bones' OpenMP reductions make reruns
differ only at the round-off level (~1e-16 relative).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from torchrig.deformers.base import pose_chunks
from torchrig.errors import InputError
from torchrig.helper_bones import helper_inverse_bind
from torchrig.refine.weight_solve import vertex_adjacency
from torchrig.rig import ConvertedRig
from torchrig.rotations import matrix_to_trs, quat_identity, transform_points, trs_to_matrix, umeyama
from torchrig.skinned_mesh import SkinnedMesh
from torchrig.skinning import lbs, skinning_transforms, top_k_weights

__all__ = ["DemBonesResult", "fit_dembones", "to_converted_rig", "import_dem_bones"]

_EXTRA = "pip install torchrig[bench]  (or `pip install .[bench]` in a torchrig checkout)"


def import_dem_bones():
    """The native ``py_dem_bones.DemBonesExt`` class; a clear ImportError naming the extra when missing."""
    try:
        import py_dem_bones  # lazy: an optional extra (torchrig[bench]); its absence is this clear error
    except ImportError as exc:
        raise ImportError(
            "torchrig.baselines.dembones needs the optional package 'py-dem-bones' (the Dem Bones "
            f"benchmark baseline); install the benchmark extra: {_EXTRA}"
        ) from exc
    return py_dem_bones.DemBonesExt


@dataclass
class DemBonesResult:
    """What :func:`fit_dembones` returns (tensors in the dtype of the fit's ``vertices``).

    Attributes:
        bind_vertices: ``(V, 3)`` the fit's bind vertices.
        joint_transforms: ``(Q, J, 4, 4)`` the skeleton's skinning matrices, as Dem Bones returned them
            (bit-identical to the input: locked).
        helper_transforms: ``(Q, H, 4, 4)`` rigid helper skinning matrices (bind -> posed mesh space).
        weight_indices, weight_values: ``(V, K)`` sparse weights over the ``J + H`` bones (joints first).
        seed_vertices: ``H`` long tensors, the vertices each helper was seeded on.
        fit_seconds: wall time of the whole fit (seeding included); solver_seconds: Dem Bones' ``compute``.
        train_rmse: RMSE over all training poses and vertices of :meth:`reconstruction`.
        native_rmse: Dem Bones' own ``rmse()`` after the last solve (equals ``train_rmse`` up to round-off).
        rmse_history: training RMSE after each round: ``[H=0, H=1, ..., H]``.
    """

    bind_vertices: Tensor
    joint_transforms: Tensor
    helper_transforms: Tensor
    weight_indices: Tensor
    weight_values: Tensor
    seed_vertices: list[Tensor] = field(default_factory=list)
    fit_seconds: float = 0.0
    solver_seconds: float = 0.0
    train_rmse: float = float("nan")
    native_rmse: float = float("nan")
    rmse_history: list[float] = field(default_factory=list)

    @property
    def num_joints(self) -> int:
        return int(self.joint_transforms.shape[1])

    @property
    def num_helpers(self) -> int:
        return int(self.helper_transforms.shape[1])

    @property
    def num_poses(self) -> int:
        return int(self.joint_transforms.shape[0])

    @property
    def max_influences(self) -> int:
        return int(self.weight_indices.shape[1])

    def bone_transforms(self) -> Tensor:
        """All skinning matrices, joints then helpers: ``(Q, J + H, 4, 4)``."""
        return torch.cat([self.joint_transforms, self.helper_transforms], dim=1)

    def reconstruction(self) -> Tensor:
        """Dem Bones' LBS reconstruction of the training poses: ``(Q, V, 3)``."""
        return lbs(self.bind_vertices, self.bone_transforms(), self.weight_indices, self.weight_values)


# --------------------------------------------------------------------------------------------- checks


def _check_shape(x: Tensor, shape: tuple, name: str) -> None:
    if x.dim() != len(shape) or any(s is not None and x.shape[i] != s for i, s in enumerate(shape)):
        want = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
        raise InputError(f"fit_dembones: {name} must have shape {want}, got {tuple(x.shape)}")
    if x.is_floating_point() and not torch.isfinite(x).all():
        raise InputError(f"fit_dembones: {name} contains non-finite values")


def _pack(m: Tensor) -> np.ndarray:
    """``(Q, B, 4, 4)`` -> Dem Bones' ``m`` ``(4 Q, 4 B)`` (block ``(q, b)`` at rows ``4q``, cols ``4b``)."""
    Q, B = m.shape[:2]
    return np.ascontiguousarray(m.permute(0, 2, 1, 3).reshape(4 * Q, 4 * B).numpy())


def _unpack(m: np.ndarray, Q: int, B: int) -> Tensor:
    """Inverse of :func:`_pack`: ``(4 Q, 4 B)`` -> ``(Q, B, 4, 4)``."""
    if m.shape != (4 * Q, 4 * B):
        raise RuntimeError(f"Dem Bones returned m of shape {m.shape}, expected {(4 * Q, 4 * B)}")
    return torch.from_numpy(np.array(m)).reshape(Q, 4, B, 4).permute(0, 2, 1, 3).contiguous()


# ------------------------------------------------------------------------------------------- kernels


def _sparse_weights(dense: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """``(V, B)`` Dem Bones weights -> ``(V, k)`` indices / values (padding: bone 0, weight 0)."""
    idx, val = top_k_weights(dense, k)
    pos = dense.clamp(min=0)
    lost = float((pos.sum(1) - pos.gather(1, idx).sum(1)).max())
    if lost > 1e-6:
        warnings.warn(
            f"fit_dembones: Dem Bones gave more than K={k} influences; {lost:.2e} weight dropped", stacklevel=3
        )
    if idx.shape[1] < k:  # fewer bones than K
        pad = k - idx.shape[1]
        idx = torch.cat([idx, idx.new_zeros(idx.shape[0], pad)], 1)
        val = torch.cat([val, val.new_zeros(val.shape[0], pad)], 1)
    return idx, val


def _vertex_errors(u: Tensor, m: Tensor, idx: Tensor, val: Tensor, targets: Tensor) -> Tensor:
    """``sum_q |LBS(u)_qi - targets_qi|^2``: ``(V,)`` (chunked over poses)."""
    err = torch.zeros(u.shape[0], dtype=u.dtype)
    for c in pose_chunks(m.shape[0], u.shape[0]):
        err += ((lbs(u, m[c], idx, val) - targets[c]) ** 2).sum(-1).sum(0)
    return err


def _best_joint_labels(u: Tensor, joints: Tensor, targets: Tensor) -> Tensor:
    """Per vertex, the joint whose rigid motion alone fits it best (Dem Bones' ``initWeights``): ``(V,)``."""
    one_idx = torch.zeros(u.shape[0], 1, dtype=torch.long)
    one_val = torch.ones(u.shape[0], 1, dtype=u.dtype)
    errors = [_vertex_errors(u, joints[:, j : j + 1], one_idx, one_val, targets) for j in range(joints.shape[1])]
    return torch.stack(errors, 1).argmin(1)


def _neighbourhood(adj, i: int, rings: int, min_vertices: int = 4) -> Tensor:
    """Vertex ``i`` and its ``rings``-ring (grown further until ``min_vertices``, if it can): long ``(N,)``."""
    mask = np.zeros(adj.shape[0], dtype=bool)
    mask[i] = True
    r = 0
    while r < rings or mask.sum() < min_vertices:
        grown = (adj @ mask.astype(np.float64)) > 0
        if grown.sum() == mask.sum():
            break
        mask, r = grown, r + 1
    return torch.from_numpy(np.nonzero(mask)[0])


# ----------------------------------------------------------------------------------------------- fit


def fit_dembones(
    bind_vertices: Tensor,
    faces: Tensor,
    joint_skin_transforms: Tensor,
    vertices: Tensor,
    num_helpers: int,
    max_influences: int = 4,
    iterations: int = 30,
    transformation_iterations: int = 5,
    weight_iterations: int = 3,
    weights_smooth: float = 1e-4,
    weights_smooth_step: float = 1.0,
    translation_affinity: float = 10.0,
    translation_affinity_norm: float = 4.0,
    seed_rings: int = 1,
) -> DemBonesResult:
    """Fit ``num_helpers`` rigid helper bones and all weights with Dem Bones, the skeleton locked.

    Args:
        bind_vertices: ``(V, 3)`` mesh in the bind pose (the space the skinning matrices act on).
        faces: ``(F, 3)`` triangles (Dem Bones' weight smoothing and the seed neighbourhoods).
        joint_skin_transforms: ``(Q, J, 4, 4)`` the skeleton's skinning matrices ``M_qj`` of the
            training poses (bind -> posed mesh space); kept exactly (locked).
        vertices: ``(Q, V, 3)`` training targets.
        num_helpers: ``H >= 0`` helpers, inserted one at a time (module docstring).
        max_influences: ``K``, non-zero weights per vertex (Dem Bones' ``nnz``).
        iterations: Dem Bones global iterations (``nIters``) per round; there are ``H + 1`` rounds.
        transformation_iterations, weight_iterations: ``nTransIters``, ``nWeightsIters``.
        weights_smooth, weights_smooth_step: ``weightsSmooth``, ``weightsSmoothStep``.
        translation_affinity, translation_affinity_norm: ``transAffine``, ``transAffineNorm``.
        seed_rings: size of a helper's seed neighbourhood, in rings around the worst vertex.

    Returns:
        A :class:`DemBonesResult` (tensors in ``vertices``' dtype).
    """
    t_start = time.perf_counter()
    DemBonesExt = import_dem_bones()
    vertices = torch.as_tensor(vertices)
    dtype = vertices.dtype if vertices.is_floating_point() else torch.get_default_dtype()
    u = torch.as_tensor(bind_vertices).detach().to(torch.float64).cpu()
    faces = torch.as_tensor(faces).detach().long().cpu()
    joints = torch.as_tensor(joint_skin_transforms).detach().to(torch.float64).cpu()
    targets = vertices.detach().to(torch.float64).cpu()
    _check_shape(u, (None, 3), "bind_vertices")
    V = u.shape[0]
    _check_shape(faces, (None, 3), "faces")
    if faces.numel() == 0 or int(faces.min()) < 0 or int(faces.max()) >= V:
        raise InputError(f"fit_dembones: faces must be non-empty with vertex indices in [0, {V})")
    _check_shape(joints, (None, None, 4, 4), "joint_skin_transforms")
    Q, J = joints.shape[:2]
    _check_shape(targets, (Q, V, 3), "vertices")
    if not torch.equal(joints[..., 3, :], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64).expand(Q, J, 4)):
        raise InputError("fit_dembones: joint_skin_transforms must be affine (last row exactly 0 0 0 1)")
    for name, value, low in [("num_helpers", num_helpers, 0), ("max_influences", max_influences, 1),
                             ("iterations", iterations, 0), ("seed_rings", seed_rings, 0)]:  # fmt: skip
        if int(value) != value or value < low:
            raise InputError(f"fit_dembones: {name} must be an integer >= {low}, got {value!r}")

    u_np = np.ascontiguousarray(u.T.numpy())  # (3, V)
    v_np = np.ascontiguousarray(targets.permute(0, 2, 1).reshape(3 * Q, V).numpy())  # (3Q, V)
    fv = faces.tolist()
    packed_joints = _pack(joints)
    solver_seconds = 0.0

    def solve(m: Tensor, w: Tensor) -> tuple[Tensor, Tensor, float]:
        """One Dem Bones run from transforms ``(Q, B, 4, 4)`` and dense weights ``(V, B)``."""
        nonlocal solver_seconds
        B = m.shape[1]
        s = DemBonesExt()
        s.nV, s.nF, s.nS, s.nB = V, Q, 1, B
        s.fStart = np.array([0, Q], dtype=np.int32)
        s.subjectID = np.zeros(Q, dtype=np.int32)
        s.u, s.v, s.fv = u_np, v_np, fv
        s.m = _pack(m)
        s.lockM = np.array([1] * J + [0] * (B - J), dtype=np.int32)
        s.nnz, s.nIters = int(max_influences), int(iterations)
        s.nTransIters, s.nWeightsIters = int(transformation_iterations), int(weight_iterations)
        s.weightsSmooth, s.weightsSmoothStep = float(weights_smooth), float(weights_smooth_step)
        s.transAffine, s.transAffineNorm = float(translation_affinity), float(translation_affinity_norm)
        s.set_weights(np.ascontiguousarray(w.T.numpy()))
        t0 = time.perf_counter()
        s.compute()
        solver_seconds += time.perf_counter() - t0
        m_out = np.asarray(s.m)
        if m_out.shape != packed_joints.shape[:1] + (4 * B,) or not np.array_equal(m_out[:, : 4 * J], packed_joints):
            raise RuntimeError("fit_dembones: Dem Bones changed the locked skeleton transforms (lockM not honoured)")
        w_out = np.asarray(s.get_weights())
        if w_out.shape != (B, V) or not np.isfinite(w_out).all() or not np.isfinite(m_out).all():
            raise RuntimeError(f"fit_dembones: Dem Bones returned invalid weights {w_out.shape} or transforms")
        return _unpack(m_out, Q, B), torch.from_numpy(np.array(w_out.T)), float(s.rmse())

    # round 0: skeleton only, from rigid labels
    w = torch.zeros(V, J, dtype=torch.float64)
    w[torch.arange(V), _best_joint_labels(u, joints, targets)] = 1.0
    m, w, native = solve(joints, w)
    history, seeds = [], []
    idx, val = _sparse_weights(w, max_influences)
    err = _vertex_errors(u, m, idx, val, targets)
    history.append(float(torch.sqrt(err.sum() / (Q * V))))
    adj = vertex_adjacency(faces, V) if num_helpers else None
    used = torch.zeros(V, dtype=torch.bool)  # worst vertices already seeded on: never seed twice there
    for h in range(num_helpers):
        worst = int(torch.where(used, torch.full_like(err, -1.0), err).argmax())
        used[worst] = True
        region = _neighbourhood(adj, worst, seed_rings)
        seeds.append(region)
        seed = umeyama(u[region], targets[:, region], with_scale=False)  # (Q, 4, 4) rigid fit per pose
        m = torch.cat([m, seed[:, None]], dim=1)
        w = torch.cat([w, w.new_zeros(V, 1)], dim=1)
        w[region] = 0.0
        w[region, J + h] = 1.0
        m, w, native = solve(m, w)
        idx, val = _sparse_weights(w, max_influences)
        err = _vertex_errors(u, m, idx, val, targets)
        history.append(float(torch.sqrt(err.sum() / (Q * V))))

    return DemBonesResult(
        bind_vertices=u.to(dtype),
        joint_transforms=m[:, :J].to(dtype),
        helper_transforms=m[:, J:].to(dtype),
        weight_indices=idx,
        weight_values=val.to(dtype),
        seed_vertices=seeds,
        fit_seconds=time.perf_counter() - t_start,
        solver_seconds=solver_seconds,
        train_rmse=history[-1],
        native_rmse=native,
        rmse_history=history,
    )


# ----------------------------------------------------------------------------------------- converter


def _helper_moments(result: DemBonesResult) -> Tensor:
    """``C_h = sum_i w_ih [u_i; 1][u_i; 1]^T`` over the vertices each helper weights: ``(H, 4, 4)`` float64.

    A helper that ended with no weight uses its seed vertices (unit weights).
    """
    J, H = result.num_joints, result.num_helpers
    uh = torch.cat([result.bind_vertices, torch.ones_like(result.bind_vertices[:, :1])], 1).double()
    outer = uh[:, :, None] * uh[:, None, :]  # (V, 4, 4)
    c = torch.zeros(H, 4, 4, dtype=torch.float64)
    for k in range(result.max_influences):
        bone, wk = result.weight_indices[:, k], result.weight_values[:, k].double()
        on = (bone >= J) & (wk > 0)
        c.index_add_(0, bone[on] - J, wk[on, None, None] * outer[on])
    for h in range(H):
        if c[h, 3, 3] <= 0 and h < len(result.seed_vertices):
            c[h] = outer[result.seed_vertices[h]].sum(0)
    return c


def _choose_parents(result: DemBonesResult, moments: Tensor) -> Tensor:
    """Per helper, the joint whose rigid motion best explains the helper's on its vertices: ``(H,)``.

    ``cost_hj = sum_q sum_i w_ih |(D_qh - M_qj) [u_i; 1]|^2 = sum_q tr(Delta C_h Delta^T)``
    (``Delta = (D_qh - M_qj)[:3]``): the joint those vertices depend on most, and the parent that
    keeps the helper's local transforms closest to its rest.
    """
    d = result.helper_transforms.double()[:, :, None, :3] - result.joint_transforms.double()[:, None, :, :3]
    cost = torch.einsum("qhjra,hab,qhjrb->hj", d, moments, d)
    return cost.argmin(1)


def to_converted_rig(
    result: DemBonesResult,
    source: SkinnedMesh,
    poses: Tensor,
    helper_parents: Tensor | None = None,
    helper_names: list[str] | None = None,
) -> tuple[ConvertedRig, Tensor, Tensor, Tensor]:
    """Express Dem Bones' helpers in torchrig's convention: a child of a joint, rest TRS, per-pose local TRS.

    Helper ``h`` gets parent ``p`` (the joint its weighted vertices depend on most, see
    :func:`_choose_parents`, unless ``helper_parents`` is given) and the rest local TRS ``R0_h``
    = translation to the weighted centroid ``c_h`` of its vertices in ``p``'s bind frame
    (``t0 = IBM_p c_h``), identity rotation, unit scale. Its local transform in pose ``q`` solves
    ``inv(mesh) G_qp L_qh IBM_h = D_qh`` with ``IBM_h = inv(R0_h) IBM_p``:
    ``L_qh = inv(G_qp) mesh D_qh inv(IBM_h)``, split by :func:`torchrig.rotations.matrix_to_trs`
    (scale is 1: Dem Bones bones are rigid; a warning if a non-similarity bind frame makes ``L`` non-TRS).

    Args:
        result: a :func:`fit_dembones` result whose ``joint_transforms`` are this skeleton's in ``poses``.
        source: the source's skinned mesh: its ``J``-joint skeleton, inverse_bind ``(J, 4, 4)``, mesh_transform
            ``(4, 4)``, bind_vertices ``(V, 3)`` and faces ``(F, 3)`` (its weights are not read).
        poses: ``(Q, J, 4)`` the training poses (local joint rotations).
        helper_parents: optional ``(H,)`` parent joints to use instead of the automatic choice.
        helper_names: optional ``H`` names.

    Returns:
        ``(rig, helper_translation (Q, H, 3), helper_rotation (Q, H, 4), helper_scale (Q, H, 3))`` such
        that ``rig.deform(poses, t, q, s)`` reproduces ``result.reconstruction()``.
    """
    dtype = result.helper_transforms.dtype
    J, H, Q = result.num_joints, result.num_helpers, result.num_poses
    sk = source.skeleton.to(torch.float64)
    ibm = source.inverse_bind.to(torch.float64)
    mesh = source.mesh_transform.to(torch.float64)
    poses64 = torch.as_tensor(poses).to(torch.float64)
    if sk.num_joints != J:
        raise InputError(f"to_converted_rig: the skeleton has {sk.num_joints} joints, the result {J}")
    if ibm.shape != (J, 4, 4) or mesh.shape != (4, 4):
        raise InputError(
            f"to_converted_rig: inverse_bind must be ({J}, 4, 4) and mesh_transform (4, 4), "
            f"got {tuple(ibm.shape)} and {tuple(mesh.shape)}"
        )
    if poses64.shape != (Q, J, 4):
        raise InputError(f"to_converted_rig: poses must have shape ({Q}, {J}, 4), got {tuple(poses64.shape)}")
    bind = source.bind_vertices
    if bind.shape != result.bind_vertices.shape or not torch.allclose(
        bind.double(), result.bind_vertices.double(), atol=1e-6
    ):
        raise InputError("to_converted_rig: bind_vertices differ from the vertices the result was fitted on")
    g = sk.forward_kinematics(poses64)  # (Q, J, 4, 4)
    fk = skinning_transforms(g, ibm, torch.linalg.inv(mesh))
    mismatch = float((fk - result.joint_transforms.double()).abs().max()) if Q and J else 0.0
    if mismatch > 1e-4 * max(1.0, float(fk.abs().max())):
        raise InputError(
            f"to_converted_rig: the skeleton, inverse_bind, mesh_transform and poses do not give the result's "
            f"joint transforms (max difference {mismatch:.3g}); pass the poses the fit used, in order"
        )

    moments = _helper_moments(result)
    if helper_parents is None:
        parents = _choose_parents(result, moments) if H else torch.zeros(0, dtype=torch.long)
    else:
        parents = torch.as_tensor(helper_parents, dtype=torch.long)
        if parents.shape != (H,):
            raise InputError(f"to_converted_rig: helper_parents must have shape ({H},), got {tuple(parents.shape)}")
    centroid = moments[:, :3, 3] / moments[:, 3:, 3].clamp(min=1e-30)  # (H, 3) bind space
    rest_t = transform_points(ibm[parents], centroid)  # t0 = IBM_p c_h
    rest_q = quat_identity(H, dtype=torch.float64)
    rest_s = torch.ones(H, 3, dtype=torch.float64)
    ibm_h = helper_inverse_bind(ibm, parents, trs_to_matrix(rest_t, rest_q, rest_s))
    local = torch.linalg.inv(g[:, parents]) @ mesh @ result.helper_transforms.double() @ torch.linalg.inv(ibm_h)
    t, q, _ = matrix_to_trs(local)
    s = torch.ones(Q, H, 3, dtype=torch.float64)
    if H:
        off = float((trs_to_matrix(t, q, s) - local).abs().max())
        if off > 1e-6 * max(1.0, float(local.abs().max())):
            warnings.warn(
                f"to_converted_rig: helper local transforms are not rigid TRS (max deviation {off:.3g}); "
                "the bind frames (inverse_bind / mesh_transform) likely carry a non-uniform scale",
                stacklevel=2,
            )
    rig = ConvertedRig(
        SkinnedMesh(source.skeleton.to(dtype), bind.to(dtype), source.faces, ibm.to(dtype), mesh.to(dtype)),
        weight_indices=result.weight_indices.clone(),
        weight_values=result.weight_values.clone(),
        helper_parents=parents,
        helper_rest_translation=rest_t.to(dtype),
        helper_rest_rotation=rest_q.to(dtype),
        helper_rest_scale=rest_s.to(dtype),
        helper_names=list(helper_names) if helper_names else [],
    )
    return rig, t.to(dtype), q.to(dtype), s.to(dtype)
