"""Tests of MuscleDeformer: LBS + volume-preserving virtual muscle bulges."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from torchrig import rotations as R
from torchrig.deformers import LBSDeformer, Muscle, MuscleDeformer
from torchrig.deformers.muscles import axial_profile, wendland_c2
from torchrig.demo_meshes import segment_weights, tube
from torchrig.skeleton import Skeleton
from torchrig.skinned_mesh import SkinnedMesh

Z = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)

#: a biceps on the +y side: from the upper arm to just past the elbow on the forearm
BICEPS = Muscle("shoulder", [0.25, 0.1, 0.0], "elbow", [0.25, 0.1, 0.0], radius=0.06, falloff=0.3, name="biceps")


def _arm(muscles=(BICEPS,), dtype=torch.float64):
    x = np.linspace(0.0, 2.0, 41)
    v, f = tube(np.stack([x, 0 * x, 0 * x], 1), 0.2, sections=16)
    starts = np.array([[0.0, 0, 0], [1, 0, 0]])
    idx, val = segment_weights(v, starts, starts + np.array([1.0, 0, 0]), sigma=0.04)
    sk = Skeleton(["shoulder", "elbow"], [-1, 0], torch.tensor([[0.0, 0, 0], [1, 0, 0]]), R.quat_identity(2))
    sk = sk.to(dtype)
    mesh = SkinnedMesh(skeleton=sk, bind_vertices=v, faces=f, weight_indices=idx, weight_values=val)
    return MuscleDeformer(mesh, muscles=muscles), LBSDeformer(mesh)


def _flex(sk: Skeleton, degrees) -> torch.Tensor:
    a = torch.as_tensor(degrees, dtype=sk.dtype)
    pose = sk.rest_pose(len(a))
    pose[:, 1] = R.axis_angle_to_quat(Z.to(sk.dtype), torch.deg2rad(a))
    return pose


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_zero_displacement_at_rest_exactly(dtype):
    d, lbs = _arm(dtype=dtype)
    for q in (1, 7, 300):  # whatever the batch (and the pose chunking)
        rest = d.skeleton.rest_pose(q)
        assert torch.equal(d.deform(rest), lbs.deform(rest))
    mixed = torch.cat([_flex(d.skeleton, [60.0]), d.skeleton.rest_pose(2)])
    out = d.deform(mixed)
    assert torch.equal(out[1:], lbs.deform(mixed)[1:])
    assert float((out[0] - lbs.deform(mixed)[0]).abs().max()) > 1e-3
    length, radius, rest_length = d.muscle_state(d.skeleton.rest_pose(3))
    assert torch.equal(length, rest_length.expand(3, -1)) and torch.equal(radius, d.muscle_radii.expand(3, -1))


def _outward(d: MuscleDeformer, lbs: LBSDeformer, pose: torch.Tensor) -> torch.Tensor:
    """Per vertex ``(Q, V)``: the muscle's displacement projected on the direction away from its axis."""
    o, ins = d._endpoints(d.skeleton.forward_kinematics(pose))
    p = lbs.deform(pose)
    axis = (ins - o)[:, 0, None]  # (Q, 1, 3)
    t = (((p - o[:, 0, None]) * axis).sum(-1) / (axis * axis).sum(-1)).clamp(0, 1)
    away = p - (o[:, 0, None] + t[..., None] * axis)
    return ((d.deform(pose) - p) * away).sum(-1) / away.norm(dim=-1)


def test_bulge_grows_monotonically_as_the_elbow_flexes():
    d, lbs = _arm()
    angles = torch.arange(0.0, 151.0, 10.0)
    pose = _flex(d.skeleton, angles)
    disp = (d.deform(pose) - lbs.deform(pose)).norm(dim=-1)  # (Q, V)
    total = disp.sum(1)
    assert float(total[0]) == 0.0
    assert bool((total[1:] > total[:-1]).all())  # the bulge grows at every step
    assert float(disp.max()) > 0.02
    length, radius, _ = d.muscle_state(pose)
    assert bool((length[1:, 0] < length[:-1, 0]).all()) and bool((radius[1:, 0] > radius[:-1, 0]).all())
    # every moved vertex moves away from the muscle's axis, by at most gain * (r - r0)
    out = _outward(d, lbs, pose)
    moved = disp > 1e-12
    assert bool((out[moved] > 0).all())
    torch.testing.assert_close(out.abs(), disp, atol=1e-12, rtol=0)
    assert bool((disp <= (radius - d.muscle_radii) + 1e-12).all())


def test_volume_is_kept_r2_l_constant():
    d, _ = _arm()
    pose = torch.cat([_flex(d.skeleton, [-40.0, 0.0, 30.0, 90.0, 140.0]), R.random_quat(3, 2).double()])
    length, radius, rest_length = d.muscle_state(pose)
    torch.testing.assert_close(radius**2 * length, (d.muscle_radii**2 * rest_length).expand_as(length))
    # a stretched muscle (the elbow bent the other way) thins: the skin moves towards its axis
    ext = _flex(d.skeleton, [-40.0])
    assert float(length[0, 0]) > float(rest_length[0])
    _, lbs = _arm()
    out = _outward(d, lbs, ext)
    assert float(out.min()) < -5e-5 and float(out.max()) <= 0.0


def test_compact_support_and_kernels():
    d, lbs = _arm()
    pose = _flex(d.skeleton, [120.0])
    o, ins = d._endpoints(d.skeleton.forward_kinematics(pose))
    p = lbs.deform(pose)[0]
    axis = ins[0, 0] - o[0, 0]
    t = ((p - o[0, 0]) @ axis / (axis @ axis)).clamp(0, 1)
    dist = (p - (o[0, 0] + t[:, None] * axis)).norm(dim=-1)
    outside = (dist > BICEPS.falloff) | (t <= 0) | (t >= 1)
    assert 0 < int(outside.sum()) < len(p)
    assert torch.equal(d.deform(pose)[0][outside], p[outside])
    x = torch.tensor([0.0, 0.5, 1.0, 1.5], dtype=torch.float64, requires_grad=True)
    w = wendland_c2(x)
    torch.testing.assert_close(w.detach(), torch.tensor([1.0, 3 / 16, 0.0, 0.0], dtype=torch.float64))
    (gw,) = torch.autograd.grad(w.sum(), x)
    assert float(gw[0]) == 0.0 and float(gw[2]) == 0.0  # C1 at the centre and at the support's edge
    t = torch.tensor([0.0, 0.5, 1.0], dtype=torch.float64, requires_grad=True)
    a = axial_profile(t)
    (ga,) = torch.autograd.grad(a.sum(), t)
    torch.testing.assert_close(a.detach(), torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
    torch.testing.assert_close(ga, torch.zeros(3, dtype=torch.float64))


def test_gain_scales_the_push_and_muscles_add_up():
    pose = _flex(_arm()[0].skeleton, [100.0])
    d1, lbs = _arm()
    d3, _ = _arm([Muscle(**{**BICEPS.__dict__, "gain": 3.0})])
    base = lbs.deform(pose)
    torch.testing.assert_close(d3.deform(pose) - base, 3.0 * (d1.deform(pose) - base))
    other = Muscle("shoulder", [0.25, -0.1, 0.0], "elbow", [0.25, -0.1, 0.0], radius=0.05, falloff=0.3)
    d2, _ = _arm([BICEPS, other])
    dother, _ = _arm([other])
    torch.testing.assert_close(d2.deform(pose) - base, (d1.deform(pose) - base) + (dother.deform(pose) - base))


def test_gradients_and_float32():
    d, _ = _arm()
    pose = torch.cat(
        [_flex(d.skeleton, [70.0]), R.random_quat(2, 2, generator=torch.Generator().manual_seed(0)).double()]
    )
    ref = d.deform(pose)
    out = copy.deepcopy(d).float().deform(pose.float())
    assert out.dtype == torch.float32
    torch.testing.assert_close(out.double(), ref, atol=1e-5, rtol=0)
    for p in (pose, d.skeleton.rest_pose(1)):
        p = p.clone().requires_grad_(True)
        (grad,) = torch.autograd.grad(d.deform(p).square().sum(), p)
        assert torch.isfinite(grad).all() and float(grad.abs().sum()) > 0
    small, _ = _arm()
    p = pose[:1].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda q: small.muscle_state(q)[1], (p,))


def test_bad_muscles_are_refused():
    with pytest.raises(ValueError, match="must differ"):
        _arm([Muscle("elbow", [0, 0, 0], "elbow", [1, 0, 0], radius=0.1)])
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        _arm([Muscle("shoulder", [0, 0], "elbow", [1, 0, 0], radius=0.1)])
    with pytest.raises(ValueError, match="> 0"):
        _arm([Muscle("shoulder", [0, 0, 0], "elbow", [1, 0, 0], radius=0.0)])
    with pytest.raises(KeyError, match="no joint named 'knee'"):
        _arm([Muscle("shoulder", [0, 0, 0], "knee", [1, 0, 0], radius=0.1)])
