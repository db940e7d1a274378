"""Tests of PSDDeformer: LBS + RBF-interpolated corrective blendshapes (Lewis et al. 2000)."""

from __future__ import annotations

import copy
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from torchrig import rotations as R
from torchrig.deformers import Corrective, LBSDeformer, PSDDeformer
from torchrig.deformers.psd import pose_distance_sq
from torchrig.demo_meshes import segment_weights, tube
from torchrig.skeleton import Skeleton
from torchrig.skinned_mesh import SkinnedMesh

Z = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
Y = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)


def _q(axis: torch.Tensor, deg: float) -> torch.Tensor:
    return R.axis_angle_to_quat(axis, torch.tensor(math.radians(deg), dtype=torch.float64))


def _arm():
    x = np.linspace(0.0, 2.0, 31)
    v, f = tube(np.stack([x, 0 * x, 0 * x], 1), 0.2, sections=12)
    starts = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    idx, val = segment_weights(v, starts, starts + np.array([1.0, 0, 0]), sigma=0.04)
    # the elbow's rest rotation is not the identity: keys are local rotations, deltas live in its frame
    rest = torch.stack([R.quat_identity(dtype=torch.float64), _q(Z, 30.0), _q(Z, -30.0)])
    t = torch.tensor([[0.0, 0, 0], [1, 0, 0], [1, 0, 0]], dtype=torch.float64)
    t[2] = R.quat_rotate(R.quat_conjugate(rest[1]), t[2])
    sk = Skeleton(["shoulder", "elbow", "wrist"], [-1, 0, 1], t, rest)
    # bind = rest: skin the straight tube into the rest pose's frame by construction
    mesh = SkinnedMesh(skeleton=sk, bind_vertices=v, faces=f, weight_indices=idx, weight_values=val)
    return mesh, LBSDeformer(mesh)


def _correctives(sk: Skeleton, V: int):
    g = torch.Generator().manual_seed(0)
    rest = sk.rest_rotations
    mk = lambda: 0.05 * torch.randn(V, 3, dtype=torch.float64, generator=g)  # noqa: E731
    return [
        Corrective(["elbow"], R.quat_multiply(rest[1], _q(Z, 90.0))[None], mk(), name="elbow90"),
        Corrective(["elbow"], R.quat_multiply(rest[1], _q(Z, 140.0))[None], mk(), name="elbow140"),
        Corrective(["elbow"], R.quat_multiply(rest[1], _q(Y, 60.0))[None], mk(), name="elbow_side"),
        # a two-driver corrective (its own RBF group), key given in a different driver order
        Corrective(
            ["wrist", "shoulder"],
            torch.stack([R.quat_multiply(rest[2], _q(Y, 45.0)), _q(Z, 50.0)]),
            mk(),
            frame="shoulder",
            name="combo",
        ),
    ]


def _psd(**kw):
    mesh, lbs = _arm()
    cor = _correctives(mesh.skeleton, mesh.num_vertices)
    return PSDDeformer(mesh, correctives=cor, **kw), cor, lbs


def _key_pose(sk: Skeleton, c: Corrective) -> torch.Tensor:
    pose = sk.rest_pose(1)
    for name, q in zip(c.drivers, c.key, strict=True):
        pose[0, sk.index(name)] = q
    return pose


def test_each_key_pose_reproduces_exactly_its_own_corrective():
    d, cor, lbs = _psd()
    sk = d.skeleton
    for k, c in enumerate(cor):
        pose = _key_pose(sk, c)
        w = d.corrective_weights(pose)[0]
        torch.testing.assert_close(w, torch.eye(len(cor), dtype=torch.float64)[k], atol=1e-10, rtol=0)
        # v = LBS(v_bind + delta_k), the delta taken from its joint's local bind frame into bind space
        frame = sk.index(c.frame or c.drivers[0])
        bind_rot = R.matrix_to_trs(torch.linalg.inv(d.inverse_bind[frame]))[1]
        shaped = LBSDeformer(replace(d.mesh, bind_vertices=d.bind_vertices + R.quat_rotate(bind_rot, c.delta)))
        torch.testing.assert_close(d.deform(pose), shaped.deform(pose), atol=1e-10, rtol=0)
        assert float((d.deform(pose) - lbs.deform(pose)).abs().max()) > 0.01


def test_rest_pose_gives_nothing_exactly():
    d, cor, lbs = _psd()
    rest = d.skeleton.rest_pose(5)
    assert torch.equal(d.corrective_weights(rest), torch.zeros(5, len(cor), dtype=torch.float64))
    assert torch.equal(d.deform(rest), lbs.deform(rest))
    d32 = copy.deepcopy(d).float()
    lbs32 = copy.deepcopy(lbs).float()
    assert torch.equal(d32.deform(d32.skeleton.rest_pose(3)), lbs32.deform(lbs32.skeleton.rest_pose(3)))
    # away from the keys and the rest pose the correctives blend smoothly, and fade far away
    far = d.skeleton.rest_pose(1)
    far[0, 1] = R.quat_multiply(d.skeleton.rest_rotations[1], _q(Y, -170.0))
    assert float(d.corrective_weights(far).abs().max()) < 0.05


def test_weights_are_smooth_and_differentiable():
    d, cor, _ = _psd()
    sk = d.skeleton
    angles = torch.linspace(0.0, 150.0, 61, dtype=torch.float64)
    pose = sk.rest_pose(len(angles))
    pose[:, 1] = R.quat_multiply(sk.rest_rotations[1], R.axis_angle_to_quat(Z, torch.deg2rad(angles)))
    w = d.corrective_weights(pose)
    assert float(w[36, 0]) == pytest.approx(1.0, abs=1e-9) and float(w[56, 1]) == pytest.approx(1.0, abs=1e-9)
    assert float(w.abs().max()) < 1.5  # Gaussian RBFs may overshoot a little between keys, not wildly
    assert float((w[1:] - w[:-1]).abs().max()) < 0.2  # no jumps between 2.5-degree steps
    for p in (sk.rest_pose(1), _key_pose(sk, cor[0]), pose[10:11]):
        p = p.clone().requires_grad_(True)
        (grad,) = torch.autograd.grad(d.deform(p).square().sum(), p)
        assert torch.isfinite(grad).all()
    small = pose[20:22].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(d.corrective_weights, (small,))


def test_sigma_option_and_float32():
    d, cor, _ = _psd(sigma=0.5)
    pose = _key_pose(d.skeleton, cor[1])
    torch.testing.assert_close(d.corrective_weights(pose)[0], torch.eye(4, dtype=torch.float64)[1], atol=1e-9, rtol=0)
    ref = d.deform(pose)
    d32 = copy.deepcopy(d).float()
    out = d32.deform(pose.float())
    assert out.dtype == torch.float32
    torch.testing.assert_close(out.double(), ref, atol=1e-4, rtol=0)


def test_pose_distance_is_the_sum_of_squared_angles():
    a = R.random_quat(5, 2, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    keys = R.random_quat(3, 2, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    d2 = pose_distance_sq(a, keys)
    assert d2.shape == (5, 3)
    ref = (R.quat_angle(keys[None], a[:, None]) ** 2).sum(-1)
    torch.testing.assert_close(d2, ref, atol=1e-10, rtol=0)
    torch.testing.assert_close(pose_distance_sq(-a, keys), d2)  # sign-invariant


def test_bad_correctives_are_refused():
    mesh, _ = _arm()
    V = mesh.num_vertices
    key = mesh.skeleton.rest_rotations[1:2]
    delta = torch.zeros(V, 3, dtype=torch.float64)
    with pytest.raises(ValueError, match="coincide"):
        PSDDeformer(mesh, correctives=[Corrective(["elbow"], key, delta)])
    good = R.quat_multiply(key, _q(Z, 40.0)[None])
    with pytest.raises(ValueError, match=rf"delta must have shape \({V}, 3\)"):
        PSDDeformer(mesh, correctives=[Corrective(["elbow"], good, delta[:5])])
    with pytest.raises(ValueError, match=r"key must have shape \(1, 4\)"):
        PSDDeformer(mesh, correctives=[Corrective(["elbow"], good[0], delta)])
    with pytest.raises(KeyError, match="no joint named 'knee'"):
        PSDDeformer(mesh, correctives=[Corrective(["knee"], good, delta)])
    with pytest.raises(ValueError, match="required"):
        PSDDeformer(mesh.with_weights(None, None), correctives=[])
