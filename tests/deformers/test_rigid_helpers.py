"""Tests of RigidHelperDeformer: procedural twist / half-rotation helpers on top of LBS."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch

from torchrig import rotations as R
from torchrig.deformers import HelperBone, LBSDeformer, RigidHelperDeformer
from torchrig.deformers.rigid_helpers import blend_helper_weights, fold_helper_weights
from torchrig.demo_meshes import closed_mesh_volume, segment_weights, tube
from torchrig.skeleton import Skeleton
from torchrig.skinned_mesh import SkinnedMesh

X = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)


def _arm(rest_rotations: torch.Tensor | None = None):
    """A closed tube along +x (length 3, radius 0.2) on a 3-joint chain at x = 0, 1, 2; smooth weights."""
    x = np.linspace(0.0, 3.0, 61)
    v, f = tube(np.stack([x, 0 * x, 0 * x], 1), 0.2, sections=16)
    starts = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    idx, val = segment_weights(v, starts, starts + np.array([1.0, 0, 0]), sigma=0.04)
    rest = R.quat_identity(3, dtype=torch.float64) if rest_rotations is None else rest_rotations
    # translations such that the joints sit at x = 0, 1, 2 whatever the rest rotations
    g0 = R.quat_to_matrix(rest[0])
    g1 = g0 @ R.quat_to_matrix(rest[1])
    t = torch.stack([torch.zeros(3).double(), g0.T @ X, g1.T @ X])
    sk = Skeleton(["shoulder", "elbow", "wrist"], [-1, 0, 1], t, rest)
    return sk, torch.from_numpy(v), torch.from_numpy(f), torch.from_numpy(idx), torch.from_numpy(val)


def _mesh(sk, v, f, idx=None, val=None, **kw) -> SkinnedMesh:
    return SkinnedMesh(skeleton=sk, bind_vertices=v, faces=f, weight_indices=idx, weight_values=val, **kw)


def _rig(kind: str = "twist", joint: str = "wrist", fraction: float = 0.5, slide: float = 0.0, rest=None):
    sk, v, f, idx, val = _arm(rest)
    c = sk.index(joint)
    p = int(sk.parents[c])
    si, sv = blend_helper_weights(idx, val, 4, [(p, c, 3)])
    helper = HelperBone("helper", kind, joint, fraction=fraction, slide=slide)
    return RigidHelperDeformer(_mesh(sk, v, f), helpers=[helper], skin_indices=si, skin_values=sv), (sk, v, f, idx, val)


def _twist_pose(sk: Skeleton, joint: int, angle: float) -> torch.Tensor:
    pose = sk.rest_pose(1)
    axis_world = R.quat_to_matrix(sk.rest_rotations[joint]) @ sk.limits.twist_axis[joint]  # in the parent frame
    pose[0, joint] = R.quat_multiply(R.axis_angle_to_quat(axis_world, torch.tensor(angle).double()), pose[0, joint])
    return pose


def test_twist_helper_takes_exactly_the_fraction_of_the_twist():
    rest = torch.stack(
        [
            R.quat_identity(dtype=torch.float64),
            R.axis_angle_to_quat(X, torch.tensor(0.3)).double(),
            R.axis_angle_to_quat(torch.tensor([0.0, 0, 1]).double(), torch.tensor(0.4).double()),
        ]
    )
    d, (sk, *_) = _rig("twist", "wrist", 0.5, rest=rest)
    pose = R.random_quat(20, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    q_h = d.helper_rotations(pose)[:, 0]
    c = sk.index("wrist")
    axis = sk.limits.twist_axis[c]
    rel_c = R.quat_multiply(R.quat_conjugate(sk.rest_rotations[c]), pose[:, c])
    rel_h = R.quat_multiply(R.quat_conjugate(sk.rest_rotations[c]), q_h)
    _, twist_c = R.swing_twist(rel_c, axis)
    swing_h, twist_h = R.swing_twist(rel_h, axis)
    torch.testing.assert_close(twist_h, 0.5 * twist_c, atol=1e-12, rtol=0)
    assert float(swing_h.abs().max()) < 1e-7  # a pure twist
    torch.testing.assert_close(rel_h, R.axis_angle_to_quat(axis, 0.5 * twist_c), atol=1e-12, rtol=0)
    # other fractions
    d3, _ = _rig("twist", "wrist", 0.25, rest=rest)
    rel3 = R.quat_multiply(R.quat_conjugate(sk.rest_rotations[c]), d3.helper_rotations(pose)[:, 0])
    torch.testing.assert_close(R.swing_twist(rel3, axis)[1], 0.25 * twist_c, atol=1e-12, rtol=0)


def test_half_helper_is_the_slerp_half_way():
    d, (sk, *_) = _rig("half", "elbow", 0.5)
    pose = R.random_quat(20, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    c = sk.index("elbow")
    rel_c = R.quat_multiply(R.quat_conjugate(sk.rest_rotations[c]), pose[:, c])
    rel_h = R.quat_multiply(R.quat_conjugate(sk.rest_rotations[c]), d.helper_rotations(pose)[:, 0])
    # same axis, half the angle: rel_h^2 == rel_c
    sq = R.quat_multiply(rel_h, rel_h)
    d2 = torch.minimum((sq - rel_c).abs().amax(-1), (sq + rel_c).abs().amax(-1))
    assert float(d2.max()) < 1e-10
    torch.testing.assert_close(R.quat_angle(rel_h), 0.5 * R.quat_angle(rel_c), atol=1e-12, rtol=0)


@pytest.mark.parametrize("kind,joint", [("twist", "wrist"), ("half", "elbow")])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_rest_pose_gives_the_rest_mesh(kind, joint, dtype):
    d64, (sk, v, f, idx, val) = _rig(kind, joint, slide=-0.1)
    d = copy.deepcopy(d64).to(dtype)
    tol = 1e-6 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(d.rest_vertices(), v.to(dtype), atol=tol, rtol=0)
    torch.testing.assert_close(d.deform(d.skeleton.rest_pose(4)), v.to(dtype).expand(4, -1, -1), atol=tol, rtol=0)
    # with a bind pose that differs from the rest pose (the rest mesh is the bind mesh moved rigidly)
    bind = R.trs_to_matrix(torch.tensor([0.3, -0.2, 0.1]).double(), R.axis_angle_to_quat(X, torch.tensor(0.5).double()))
    ibm = torch.linalg.inv(bind @ sk.rest_globals())
    si, sv = d64.skin_indices, d64.skin_values
    d2 = RigidHelperDeformer(_mesh(sk, v, f, inverse_bind=ibm), helpers=d64.helpers, skin_indices=si, skin_values=sv)
    torch.testing.assert_close(d2.rest_vertices(), R.transform_points(torch.linalg.inv(bind), v), atol=1e-12, rtol=0)


def test_public_skeleton_excludes_the_helpers():
    d, (sk, v, *_) = _rig("twist", "wrist")
    assert d.skeleton.num_joints == 3 and d.skeleton.names == sk.names
    assert d.extended_skeleton.num_joints == 4 and d.extended_skeleton.names[3] == "helper"
    assert d.helper_names == ["helper"]
    assert d.deform(sk.rest_pose(2)).shape == (2, len(v), 3)
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 4\)"):
        d.deform(torch.zeros(2, 4, 4))
    # the plain-LBS weights live on the 3 real joints and undo the helper blend exactly (f = 0.5)
    assert int(d.weight_indices.max()) < 3 and int(d.skin_indices.max()) == 3
    dense = torch.zeros(len(v), 3, dtype=torch.float64)
    dense.scatter_add_(1, d.weight_indices, d.weight_values)
    ref = torch.zeros(len(v), 3, dtype=torch.float64).scatter_add_(1, _arm()[3], _arm()[4])
    torch.testing.assert_close(dense, ref, atol=1e-12, rtol=0)


def test_twist_helper_reduces_candy_wrapper_volume_loss():
    d, (sk, v, f, idx, val) = _rig("twist", "wrist", 0.5)
    plain = LBSDeformer(d.mesh)  # the folded weights over the real joints
    pose = _twist_pose(sk, sk.index("wrist"), math.radians(120))
    vol0 = float(closed_mesh_volume(v, f))
    loss_lbs = 1 - float(closed_mesh_volume(plain.deform(pose)[0], f)) / vol0
    loss_helper = 1 - float(closed_mesh_volume(d.deform(pose)[0], f)) / vol0
    assert loss_lbs > 0.05  # the candy wrapper
    assert loss_helper < 0.75 * loss_lbs
    # the wrist's cross-section: plain LBS pinches it to |cos 60 deg| = 0.5 of the radius
    ring = (v[:, 0] - 2.0).abs() < 1e-9
    r_lbs = float(plain.deform(pose)[0][ring][:, 1:].norm(dim=1).mean())
    r_helper = float(d.deform(pose)[0][ring][:, 1:].norm(dim=1).mean())
    assert abs(r_lbs - 0.1) < 0.01 and r_helper > 0.14


def test_sliding_helper_moves_with_the_bend_only():
    d0, (sk, v, *_) = _rig("half", "elbow", slide=0.0)
    d1, _ = _rig("half", "elbow", slide=-0.2)
    c = sk.index("elbow")
    bend = sk.rest_pose(1)
    bend[0, c] = R.axis_angle_to_quat(torch.tensor([0.0, 0, 1]).double(), torch.tensor(math.pi / 2).double())
    g0, g1 = d0._extended_globals(bend)[0], d1._extended_globals(bend)[0]
    # the helper's origin moved by slide * (q_c a - a) in the parent's frame: here a = +x, q_c a = +y
    parent_rot = g0[0, :3, :3]
    torch.testing.assert_close(g1[3, :3, 3] - g0[3, :3, 3], parent_rot @ (-0.2 * torch.tensor([-1.0, 1, 0]).double()))
    torch.testing.assert_close(g1[:3], g0[:3])  # the real joints do not move
    out0, out1 = d0.deform(bend)[0], d1.deform(bend)[0]
    moved = (out1 - out0).norm(dim=-1)
    assert float(moved.max()) > 0.05
    assert float(moved[(v[:, 0] - 1.0).abs() > 0.5].max()) < 1e-12  # only the skin around the elbow


def test_gradients_and_float32():
    d, (sk, *_) = _rig("twist", "wrist", slide=0.1)
    pose = R.random_quat(3, 3, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    ref = d.deform(pose)
    out = d.float().deform(pose.float())
    assert out.dtype == torch.float32
    torch.testing.assert_close(out.double(), ref, atol=1e-5, rtol=0)
    d = d.double()
    for p in (pose, sk.rest_pose(1)):  # a generic pose and the rest pose (identity relative rotations)
        p = p.clone().requires_grad_(True)
        (grad,) = torch.autograd.grad(d.deform(p).sum(), p)
        assert torch.isfinite(grad).all() and float(grad.abs().sum()) > 0
    small = pose[:1].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda q: d.helper_rotations(q), (small,))


def test_fold_and_blend_helper_weights():
    idx = torch.tensor([[0, 1], [1, 2], [0, 2]])
    val = torch.tensor([[0.5, 0.5], [0.8, 0.2], [0.3, 0.7]], dtype=torch.float64)
    bi, bv = blend_helper_weights(idx, val, 4, [(0, 1, 3)], max_influences=3)
    dense = torch.zeros(3, 4, dtype=torch.float64).scatter_add_(1, bi, bv)
    torch.testing.assert_close(dense[0], torch.tensor([0.25, 0.25, 0.0, 0.5], dtype=torch.float64))
    torch.testing.assert_close(dense.sum(1), torch.ones(3, dtype=torch.float64))
    fi, fv = fold_helper_weights(bi, bv, [0], [1], [0.5], 3)
    back = torch.zeros(3, 3, dtype=torch.float64).scatter_add_(1, fi, fv)
    torch.testing.assert_close(back, torch.zeros(3, 3, dtype=torch.float64).scatter_add_(1, idx, val))


def test_bad_helpers_are_refused():
    sk, v, f, idx, val = _arm()
    weighted = _mesh(sk, v, f, idx, val)
    with pytest.raises(ValueError, match="root"):
        RigidHelperDeformer(weighted, helpers=[HelperBone("h", "half", "shoulder")])
    with pytest.raises(ValueError, match="kind must be one of"):
        RigidHelperDeformer(weighted, helpers=[HelperBone("h", "bulge", "elbow")])
    with pytest.raises(ValueError, match="unique"):
        RigidHelperDeformer(weighted, helpers=[HelperBone("elbow", "half", "elbow")])
    with pytest.raises(KeyError, match="no joint named 'knee'"):
        RigidHelperDeformer(weighted, helpers=[HelperBone("h", "half", "knee")])
    with pytest.raises(ValueError, match=r"\[0, 3\)"):  # skin weights address J + H = 3 bones here
        RigidHelperDeformer(_mesh(sk, v, f), skin_indices=idx + 1, skin_values=val)
    with pytest.raises(ValueError, match="required"):
        RigidHelperDeformer(_mesh(sk, v, f))
