"""Tests of the LBS / DQS kernels (torchrig.skinning) and the LBS/DQS source rigs on a synthetic cylinder."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchrig import rotations as R
from torchrig.deformers import DQSDeformer, LBSDeformer
from torchrig.demo_meshes import closed_mesh_volume, segment_weights, tube
from torchrig.skeleton import Skeleton
from torchrig.skinned_mesh import SkinnedMesh
from torchrig.skinning import (
    check_sparse_weights,
    dqs,
    lbs,
    skinning_transforms,
    sparse_to_dense,
    top_k_weights,
)


def _two_bone_cylinder(dtype=torch.float64, sigma: float = 0.04):
    """A closed cylinder along +x (length 2, radius 0.2), joints at x = 0 and x = 1, smooth weights."""
    x = np.linspace(0.0, 2.0, 41)
    v, f = tube(np.stack([x, 0 * x, 0 * x], 1), 0.2, sections=16, caps=3)
    idx, val = segment_weights(v, np.array([[0.0, 0, 0], [1, 0, 0]]), np.array([[1.0, 0, 0], [2.0, 0, 0]]), sigma)
    sk = Skeleton(
        ["upper", "lower"],
        [-1, 0],
        torch.tensor([[0.0, 0, 0], [1, 0, 0]], dtype=dtype),
        R.quat_identity(2, dtype=dtype),
    )
    return (
        sk,
        torch.from_numpy(v).to(dtype),
        torch.from_numpy(f),
        torch.from_numpy(idx),
        torch.from_numpy(val).to(dtype),
    )


def _bend(sk: Skeleton, angle: float) -> torch.Tensor:
    pose = sk.rest_pose(1)
    pose[0, 1] = R.axis_angle_to_quat(torch.tensor([0.0, 0, 1], dtype=sk.dtype), torch.tensor(angle, dtype=sk.dtype))
    return pose


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_rest_pose_reproduces_the_rest_mesh(dtype):
    sk, v, f, idx, val = _two_bone_cylinder(dtype)
    m = skinning_transforms(sk.rest_globals(), torch.linalg.inv(sk.rest_globals()))
    tol = 1e-6 if dtype == torch.float32 else 1e-13
    for kernel in (lbs, dqs):
        out = kernel(v, m[None], idx, val)
        assert out.shape == (1, len(v), 3) and out.dtype == dtype
        torch.testing.assert_close(out[0], v, atol=tol, rtol=0)
    for cls in (LBSDeformer, DQSDeformer):
        d = cls(SkinnedMesh(skeleton=sk, bind_vertices=v, faces=f, weight_indices=idx, weight_values=val))
        torch.testing.assert_close(d.rest_vertices(), v, atol=tol, rtol=0)
        torch.testing.assert_close(d.deform(sk.rest_pose(3)), v.expand(3, -1, -1), atol=tol, rtol=0)


def test_rest_mesh_with_a_bind_pose_different_from_rest():
    # bind = the skeleton translated and rotated: the rest mesh is the bind mesh moved rigidly
    sk, v, f, idx, val = _two_bone_cylinder()
    bind = R.trs_to_matrix(
        torch.tensor([0.5, 0.0, 0.0]).double(),
        R.axis_angle_to_quat(torch.tensor([1.0, 0, 0]).double(), torch.tensor(0.4).double()),
    )
    ibm = torch.linalg.inv(bind @ sk.rest_globals())
    mesh = SkinnedMesh(skeleton=sk, bind_vertices=v, faces=f, inverse_bind=ibm, weight_indices=idx, weight_values=val)
    out = LBSDeformer(mesh).rest_vertices()
    torch.testing.assert_close(out, R.transform_points(torch.linalg.inv(bind), v))


def test_lbs_and_dqs_against_a_dense_reference():
    g = torch.Generator().manual_seed(0)
    V, B, K = 30, 5, 3
    v = torch.randn(V, 3, dtype=torch.float64, generator=g)
    m = R.trs_to_matrix(torch.randn(4, B, 3, generator=g).double(), R.random_quat(4, B, generator=g).double())
    idx = torch.randint(0, B, (V, K), generator=g)
    val = torch.rand(V, K, generator=g).double()
    val = val / val.sum(1, keepdim=True)
    dense = sparse_to_dense(idx, val, B)  # (V, B), duplicates summed
    ref = torch.einsum("vb,qbij,vj->qvi", dense, m[..., :3, :], torch.cat([v, torch.ones(V, 1).double()], 1))
    torch.testing.assert_close(lbs(v, m, idx, val), ref)
    # per-pose vertices (e.g. correctives before skinning) broadcast against the pose axis
    vq = v + 0.1 * torch.randn(4, V, 3, dtype=torch.float64, generator=g)
    ref_q = torch.stack([lbs(vq[i], m[i : i + 1], idx, val)[0] for i in range(4)])
    torch.testing.assert_close(lbs(vq, m, idx, val), ref_q)
    # DQS of one rigid transform (all weights on bone 0) is that transform
    one = torch.zeros(V, K, dtype=torch.long)
    torch.testing.assert_close(dqs(v, m, one, val), R.transform_points(m[:, None, 0], v))


def test_dqs_equals_lbs_where_a_vertex_has_one_influence():
    sk, v, f, idx, val = _two_bone_cylinder()
    pose = torch.cat([_bend(sk, 1.2), R.random_quat(4, 2, generator=torch.Generator().manual_seed(1)).double()])
    mesh = SkinnedMesh(skeleton=sk, bind_vertices=v, faces=f, weight_indices=idx, weight_values=val)
    lb = LBSDeformer(mesh).deform(pose)
    dq = DQSDeformer(mesh).deform(pose)
    single = (val > 0).sum(1) == 1
    assert 0 < int(single.sum()) < len(v)
    torch.testing.assert_close(dq[:, single], lb[:, single], atol=1e-10, rtol=0)
    assert float((dq[:, ~single] - lb[:, ~single]).norm(dim=-1).max()) > 1e-2  # they do differ at the joint


def test_dqs_keeps_volume_at_a_90_degree_bend_where_lbs_collapses():
    sk, v, f, idx, val = _two_bone_cylinder()
    pose = _bend(sk, math.pi / 2)
    vol0 = float(closed_mesh_volume(v, f))
    mesh = SkinnedMesh(skeleton=sk, bind_vertices=v, faces=f, weight_indices=idx, weight_values=val)
    lb = LBSDeformer(mesh).deform(pose)[0]
    dq = DQSDeformer(mesh).deform(pose)[0]
    loss_lbs = 1 - float(closed_mesh_volume(lb, f)) / vol0
    loss_dqs = 1 - float(closed_mesh_volume(dq, f)) / vol0
    assert loss_lbs > 0.01  # LBS loses volume at the bend ...
    assert abs(loss_dqs) < 0.25 * loss_lbs  # ... DQS keeps most of it
    # the collapse itself: the joint's cross-section shrinks under LBS, not under DQS
    near = (v[:, 0] - 1.0).abs() < 0.03
    joint = torch.tensor([1.0, 0, 0], dtype=torch.float64)
    r_lbs = float((lb[near] - joint).norm(dim=1).min())
    r_dqs = float((dq[near] - joint).norm(dim=1).min())
    assert r_lbs < 0.85 * 0.2 and r_dqs > 0.95 * 0.2


def test_gradients_flow_to_transforms_weights_and_vertices():
    g = torch.Generator().manual_seed(2)
    V, B, K = 6, 3, 2
    v = torch.randn(V, 3, dtype=torch.float64, generator=g).requires_grad_(True)
    m = R.trs_to_matrix(torch.randn(2, B, 3, generator=g).double(), R.random_quat(2, B, generator=g).double())
    m = m.requires_grad_(True)
    idx = torch.stack([torch.arange(V) % B, (torch.arange(V) + 1) % B], 1)
    w = torch.rand(V, K, generator=g).double()
    w = (w / w.sum(1, keepdim=True)).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b, c: lbs(a, b, idx, c), (v, m, w))
    assert torch.autograd.gradcheck(lambda a, b, c: dqs(a, b, idx, c), (v, m, w))
    # through the whole rig: pose -> FK -> skinning -> vertices
    sk, cv, f, ci, cw = _two_bone_cylinder()
    pose = _bend(sk, 0.7).requires_grad_(True)
    for cls in (LBSDeformer, DQSDeformer):
        out = cls(SkinnedMesh(skeleton=sk, bind_vertices=cv, faces=f, weight_indices=ci, weight_values=cw)).deform(pose)
        (grad,) = torch.autograd.grad(out[..., 1].sum(), pose)
        assert torch.isfinite(grad).all() and float(grad[0, 1].abs().sum()) > 0


def test_float32_matches_float64():
    sk, v, f, idx, val = _two_bone_cylinder(torch.float64)
    pose = R.random_quat(3, 2, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    for cls in (LBSDeformer, DQSDeformer):
        d = cls(SkinnedMesh(skeleton=sk, bind_vertices=v, faces=f, weight_indices=idx, weight_values=val))
        ref = d.deform(pose)
        out = d.float().deform(pose.float())
        assert out.dtype == torch.float32
        torch.testing.assert_close(out.double(), ref, atol=1e-5, rtol=0)


def test_weight_helpers():
    dense = torch.tensor([[0.1, 0.5, 0.2, 0.2], [0.0, 0.0, 0.0, 0.0], [0.7, 0.0, 0.3, 0.0]], dtype=torch.float64)
    idx, val = top_k_weights(dense, 2)
    assert idx.shape == (3, 2)
    torch.testing.assert_close(val.sum(1), torch.ones(3, dtype=torch.float64))
    assert idx[0, 0] == 1 and abs(float(val[0, 0]) - 0.5 / 0.7) < 1e-12
    assert float(val[1, 0]) == 1.0  # an all-zero row falls back to its largest entry
    torch.testing.assert_close(sparse_to_dense(idx, val, 4)[2], torch.tensor([0.7, 0, 0.3, 0]).double())
    v = torch.zeros(3, 3)
    with pytest.raises(ValueError, match=r"\[0, 4\).*\[0, 7\]"):
        check_sparse_weights(v, torch.tensor([[0], [7], [1]]), torch.ones(3, 1), 4)
    with pytest.raises(ValueError, match=r"\(V=3, K\)"):
        check_sparse_weights(v, torch.zeros(2, 1, dtype=torch.long), torch.ones(2, 1), 4)
    with pytest.raises(ValueError, match=r"\(\.\.\., B, 4, 4\)"):
        lbs(v, torch.zeros(4, 3, 3), torch.zeros(3, 1, dtype=torch.long), torch.ones(3, 1))
    with pytest.raises(ValueError, match=r"inverse_bind must have shape \(2, 4, 4\)"):
        skinning_transforms(torch.zeros(5, 2, 4, 4), torch.zeros(3, 4, 4))


def _random_skin(V: int, B: int, K: int, Q: int, dtype, seed: int = 0):
    """Random bind vertices, skinning matrices with scale/shear, and top-K weights with padding slots."""
    g = torch.Generator().manual_seed(seed)
    v = torch.randn(V, 3, generator=g, dtype=torch.float64)
    M = torch.randn(Q, B, 4, 4, generator=g, dtype=torch.float64)
    M[..., 3, :] = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64)
    dense = torch.rand(V, B, generator=g, dtype=torch.float64) ** 4
    idx, val = top_k_weights(dense, K)
    if K > 1:
        val[::3, -1] = 0.0  # padding slots (weight 0) on a third of the vertices
        val = val / val.sum(1, keepdim=True)
    return v.to(dtype), M.to(dtype), idx, val.to(dtype)


@pytest.mark.parametrize("K", range(1, 9))
def test_gemm_lbs_equals_the_gather_kernel(K):
    """LBS as one GEMM gives the gather kernel's vertices: float64 to round-off, float32 to 1e-6 relative."""
    from torchrig.skinning import lbs_gather, lbs_gemm

    for dtype, tol in [(torch.float64, 1e-13), (torch.float32, 1e-6)]:
        v, M, idx, val = _random_skin(V=97, B=11, K=K, Q=5, dtype=dtype, seed=K)
        ref = lbs_gather(v, M, idx, val)
        out = lbs_gemm(v, M, idx, val)
        assert out.shape == ref.shape == (5, 97, 3) and out.dtype == dtype and out.is_contiguous()
        scale = float(ref.abs().max())
        torch.testing.assert_close(out, ref, atol=tol * scale, rtol=0)
        torch.testing.assert_close(lbs(v, M, idx, val), ref, atol=tol * scale, rtol=0)  # dispatches to the GEMM
        # leading dimensions and a single pose (the gather path)
        lead = lbs_gemm(v, M.reshape(5, 1, 11, 4, 4), idx, val)[:, 0]
        torch.testing.assert_close(lead, ref, atol=tol * scale, rtol=0)
        torch.testing.assert_close(lbs(v, M[:1], idx, val), ref[:1], atol=tol * scale, rtol=0)


def test_gemm_lbs_gradients_match_the_gather_kernel():
    from torchrig.skinning import lbs_gather, lbs_gemm

    v, M, idx, val = _random_skin(V=40, B=6, K=3, Q=4, dtype=torch.float64)
    grads = []
    for kernel in (lbs_gather, lbs_gemm):
        Mg, wg = M.clone().requires_grad_(True), val.clone().requires_grad_(True)
        (kernel(v, Mg, idx, wg) ** 2).sum().backward()
        grads.append((Mg.grad, wg.grad))
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-10)


def test_converted_rig_deform_uses_the_gemm_with_helpers():
    """ConvertedRig.deform (the evaluation path: J joints + H helpers, many poses) equals the gather LBS."""
    from torchrig.rig import ConvertedRig
    from torchrig.skinning import lbs_gather

    sk, v, f, _, _ = _two_bone_cylinder()
    g = torch.Generator().manual_seed(3)
    dense = torch.rand(len(v), 4, generator=g, dtype=torch.float64) ** 3  # 2 joints + 2 helpers
    idx, val = top_k_weights(dense, 4)
    rig = ConvertedRig(
        skeleton=sk, bind_vertices=v, faces=f, inverse_bind=torch.linalg.inv(sk.rest_globals()),
        mesh_transform=torch.eye(4, dtype=torch.float64), weight_indices=idx, weight_values=val,
        helper_parents=torch.tensor([0, 1]),
        helper_rest_translation=torch.tensor([[0.5, 0.1, 0], [0.5, 0, 0.1]], dtype=torch.float64),
        helper_rest_rotation=R.quat_identity(2, dtype=torch.float64), helper_rest_scale=torch.ones(2, 3).double(),
    )  # fmt: skip
    Q = 12
    poses = torch.cat([_bend(sk, a) for a in torch.linspace(-1.0, 1.0, Q).tolist()])
    ht = rig.helper_rest_translation + 0.05 * torch.randn(Q, 2, 3, generator=g, dtype=torch.float64)
    hs = torch.exp(0.2 * torch.randn(Q, 2, 3, generator=g, dtype=torch.float64))
    hq = R.random_quat(Q, 2, generator=g, dtype=torch.float64)
    out = rig.deform(poses, ht, hq, hs)
    ref = lbs_gather(v, rig.bone_transforms(poses, ht, hq, hs), idx, val)
    torch.testing.assert_close(out, ref, atol=1e-12, rtol=0)
