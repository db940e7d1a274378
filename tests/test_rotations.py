"""Tests of torchrig.rotations: round trips, scipy agreement, gradients, batching, dtypes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from torchrig import rotations as R

DTYPES = [torch.float32, torch.float64]
TOL = {torch.float32: 1e-5, torch.float64: 1e-11}


def _rand_quats(*shape: int, dtype=torch.float64, seed: int = 0) -> torch.Tensor:
    return R.random_quat(*shape, generator=torch.Generator().manual_seed(seed), dtype=dtype)


def _same_rotation(a: torch.Tensor, b: torch.Tensor, tol: float) -> None:
    """q and -q are the same rotation."""
    d = torch.minimum((a - b).abs().amax(-1), (a + b).abs().amax(-1))
    assert float(d.max()) < tol


# ---------------------------------------------------------------- round trips, batched, both dtypes
@pytest.mark.parametrize("dtype", DTYPES)
def test_quat_matrix_round_trip_batched(dtype):
    q = _rand_quats(3, 4, 5, dtype=dtype)
    m = R.quat_to_matrix(q)
    assert m.shape == (3, 4, 5, 3, 3) and m.dtype == dtype
    eye = torch.eye(3, dtype=dtype).expand_as(m)
    torch.testing.assert_close(m @ m.transpose(-1, -2), eye, atol=TOL[dtype] * 10, rtol=0)
    assert torch.allclose(torch.linalg.det(m), torch.ones((), dtype=dtype), atol=TOL[dtype] * 10)
    q2 = R.matrix_to_quat(m)
    assert q2.shape == q.shape and bool((q2[..., 3] >= 0).all())
    _same_rotation(q2, q, TOL[dtype] * 10)


@pytest.mark.parametrize("dtype", DTYPES)
def test_quat_rotvec_round_trip_batched(dtype):
    q = R.quat_standardize(_rand_quats(2, 3, 7, dtype=dtype, seed=1))
    v = R.quat_to_rotvec(q)
    assert v.shape == (2, 3, 7, 3)
    assert float(torch.linalg.norm(v, dim=-1).max()) <= math.pi + 1e-6
    torch.testing.assert_close(R.rotvec_to_quat(v), q, atol=TOL[dtype] * 10, rtol=0)
    # rotvec -> quat -> rotvec, including tiny angles (Taylor branches)
    v = torch.nn.functional.normalize(
        torch.randn(4, 6, 3, dtype=dtype, generator=torch.Generator().manual_seed(2)), dim=-1
    )
    v = v * torch.tensor([1e-6, 1e-3, 0.5, 2.0, 3.0, 3.1], dtype=dtype)[None, :, None]
    torch.testing.assert_close(R.quat_to_rotvec(R.rotvec_to_quat(v)), v, atol=TOL[dtype] * 10, rtol=0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_matrix_rotvec_round_trip(dtype):
    q = _rand_quats(50, dtype=dtype, seed=3)
    v = R.quat_to_rotvec(R.matrix_to_quat(R.quat_to_matrix(q)))
    _same_rotation(R.rotvec_to_quat(v), q, TOL[dtype] * 10)


def test_matrix_to_quat_at_180_degrees_every_axis():
    for axis in torch.eye(3, dtype=torch.float64):
        q = R.axis_angle_to_quat(axis, torch.tensor(math.pi, dtype=torch.float64))
        _same_rotation(R.matrix_to_quat(R.quat_to_matrix(q)), q, 1e-12)


# ---------------------------------------------------------------- agreement with scipy
def test_agrees_with_scipy():
    q = _rand_quats(64, seed=4)
    rot = Rotation.from_quat(q.numpy())  # scipy is scalar-last (x, y, z, w), like torchrig
    np.testing.assert_allclose(R.quat_to_matrix(q).numpy(), rot.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(R.quat_to_rotvec(q).numpy(), rot.as_rotvec(), atol=1e-10)
    m = torch.from_numpy(rot.as_matrix())
    _same_rotation(R.matrix_to_quat(m), torch.from_numpy(rot.as_quat()), 1e-12)
    v = torch.from_numpy(rot.as_rotvec())
    _same_rotation(R.rotvec_to_quat(v), torch.from_numpy(Rotation.from_rotvec(v.numpy()).as_quat()), 1e-12)
    # composition: quat_multiply(a, b) is "rotate by b, then a" == scipy's a * b
    b = _rand_quats(64, seed=5)
    ab = (rot * Rotation.from_quat(b.numpy())).as_quat()
    _same_rotation(R.quat_multiply(q, b), torch.from_numpy(ab), 1e-12)
    p = torch.randn(64, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(6))
    np.testing.assert_allclose(R.quat_rotate(q, p).numpy(), rot.apply(p.numpy()), atol=1e-12)
    # angle between rotations
    np.testing.assert_allclose(
        R.quat_angle(q, b).numpy(), (rot.inv() * Rotation.from_quat(b.numpy())).magnitude(), atol=1e-9
    )
    # slerp against scipy's Slerp
    from scipy.spatial.transform import Slerp

    for i in range(5):
        key = Rotation.from_quat(np.stack([q[i].numpy(), b[i].numpy()]))
        ref = Slerp([0.0, 1.0], key)([0.3]).as_quat()[0]
        got = R.quat_slerp(q[i], b[i], 0.3)
        _same_rotation(got, torch.from_numpy(ref), 1e-10)


def test_axis_angle_and_conjugate_and_identity():
    axis = torch.tensor([[0.0, 0.0, 2.0]], dtype=torch.float64)  # normalised inside
    q = R.axis_angle_to_quat(axis, torch.tensor([math.pi / 2], dtype=torch.float64))
    p = R.quat_rotate(q, torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64))
    torch.testing.assert_close(p, torch.tensor([[0.0, 1.0, 0.0]], dtype=torch.float64))
    qq = R.quat_multiply(q, R.quat_conjugate(q))
    torch.testing.assert_close(qq, R.quat_identity(1, dtype=torch.float64))
    assert R.quat_identity(2, 3).shape == (2, 3, 4)
    torch.testing.assert_close(
        R.quat_standardize(torch.tensor([0.0, 0.0, 0.6, -0.8])), torch.tensor([-0.0, -0.0, -0.6, 0.8])
    )


def test_random_quat_is_deterministic_unit_and_uniform():
    a = R.random_quat(20000, generator=torch.Generator().manual_seed(7), dtype=torch.float64)
    b = R.random_quat(20000, generator=torch.Generator().manual_seed(7), dtype=torch.float64)
    assert torch.equal(a, b)
    torch.testing.assert_close(torch.linalg.norm(a, dim=-1), torch.ones(20000, dtype=torch.float64))
    # Haar measure: the rotation angle has density (1 - cos t) / pi, mean pi/2 + 2/pi
    mean = float(R.quat_angle(a).mean())
    assert abs(mean - (math.pi / 2 + 2 / math.pi)) < 0.02
    # rotated vectors are uniform on the sphere: mean ~ 0
    assert float(R.quat_rotate(a, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)).mean(0).abs().max()) < 0.03


def test_shape_errors_name_the_shapes():
    with pytest.raises(ValueError, match=r"\(\.\.\., 4\).*\(2, 3\)"):
        R.quat_to_matrix(torch.zeros(2, 3))
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\)"):
        R.matrix_to_quat(torch.zeros(2, 4, 4))
    with pytest.raises(ValueError, match=r"\(\.\.\., 4, 4\)"):
        R.matrix_to_trs(torch.zeros(3, 3))


# ---------------------------------------------------------------- slerp, swing-twist, trs, dual quats
@pytest.mark.parametrize("dtype", DTYPES)
def test_slerp_endpoints_and_midpoint(dtype):
    a, b = _rand_quats(2, 5, dtype=dtype, seed=8)
    _same_rotation(R.quat_slerp(a, b, 0.0), a, TOL[dtype] * 10)
    _same_rotation(R.quat_slerp(a, b, 1.0), b, TOL[dtype] * 10)
    mid = R.quat_slerp(a, b, 0.5)
    tol = 1e-4 if dtype == torch.float32 else 1e-9
    torch.testing.assert_close(R.quat_angle(a, mid), R.quat_angle(mid, b), atol=tol, rtol=0)
    torch.testing.assert_close(2 * R.quat_angle(a, mid), R.quat_angle(a, b), atol=tol, rtol=0)
    # shortest arc: -b is the same rotation, same result
    _same_rotation(R.quat_slerp(a, -b, 0.5), mid, TOL[dtype] * 10)
    # per-element t broadcast
    t = torch.tensor([0.0, 0.25, 0.5, 0.75, 1.0], dtype=dtype)
    out = R.quat_slerp(a, b, t)
    torch.testing.assert_close(R.quat_angle(a, out), t * R.quat_angle(a, b), atol=tol, rtol=0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_swing_twist_recomposes(dtype):
    q = _rand_quats(4, 30, dtype=dtype, seed=9)
    axis = torch.nn.functional.normalize(
        torch.randn(4, 30, 3, dtype=dtype, generator=torch.Generator().manual_seed(10)), dim=-1
    )
    swing_angle, twist_angle = R.swing_twist(q, axis)
    assert swing_angle.shape == (4, 30) and twist_angle.shape == (4, 30)
    assert bool((twist_angle > -math.pi).all() and (twist_angle <= math.pi).all())
    twist = R.axis_angle_to_quat(axis, twist_angle)
    swing = R.quat_multiply(q, R.quat_conjugate(twist))  # q = swing * twist
    tol = 1e-4 if dtype == torch.float32 else 1e-9
    # the swing has no component about the axis and its angle is the reported swing angle
    assert float((swing[..., :3] * axis).sum(-1).abs().max()) < tol
    torch.testing.assert_close(R.quat_angle(swing), swing_angle, atol=tol * 10, rtol=0)
    _same_rotation(R.quat_multiply(swing, twist), q, tol)


def test_swing_twist_of_pure_twist_and_pure_swing():
    axis = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    for ang in [0.3, -1.2, 2.5, math.pi]:
        s, t = R.swing_twist(R.axis_angle_to_quat(axis, torch.tensor(ang, dtype=torch.float64)), axis)
        assert abs(float(s)) < 1e-12 and abs(float(t) - ang) < 1e-12
        s, t = R.swing_twist(
            R.axis_angle_to_quat(torch.tensor([1.0, 0, 0], dtype=torch.float64), torch.tensor(ang).double()), axis
        )
        assert abs(float(s) - abs(ang)) < 1e-7 and abs(float(t)) < 1e-12


@pytest.mark.parametrize("dtype", DTYPES)
def test_trs_round_trip(dtype):
    g = torch.Generator().manual_seed(11)
    t = torch.randn(3, 6, 3, dtype=dtype, generator=g)
    q = R.quat_standardize(_rand_quats(3, 6, dtype=dtype, seed=12))
    s = torch.rand(3, 6, 3, dtype=dtype, generator=g) * 2 + 0.1
    m = R.trs_to_matrix(t, q, s)
    assert m.shape == (3, 6, 4, 4)
    torch.testing.assert_close(m[..., 3, :], torch.tensor([0, 0, 0, 1], dtype=dtype).expand(3, 6, 4))
    # T @ R @ S applied to a point
    p = torch.randn(3, 6, 3, dtype=dtype, generator=g)
    torch.testing.assert_close(R.transform_points(m, p), R.quat_rotate(q, p * s) + t, atol=TOL[dtype] * 10, rtol=0)
    t2, q2, s2 = R.matrix_to_trs(m)
    tol = TOL[dtype] * 100
    torch.testing.assert_close(t2, t, atol=tol, rtol=0)
    torch.testing.assert_close(s2, s, atol=tol, rtol=0)
    _same_rotation(q2, q, tol)


@pytest.mark.parametrize("dtype", DTYPES)
def test_dual_quat_round_trip(dtype):
    g = torch.Generator().manual_seed(13)
    t = torch.randn(2, 9, 3, dtype=dtype, generator=g)
    q = _rand_quats(2, 9, dtype=dtype, seed=14)
    m = R.trs_to_matrix(t, q)
    real, dual = R.matrix_to_dual_quat(m)
    assert real.shape == (2, 9, 4) and dual.shape == (2, 9, 4)
    # unit dual quaternion: |real| = 1, real . dual = 0
    torch.testing.assert_close(torch.linalg.norm(real, dim=-1), torch.ones(2, 9, dtype=dtype))
    assert float((real * dual).sum(-1).abs().max()) < TOL[dtype] * 10
    torch.testing.assert_close(R.dual_quat_to_matrix(real, dual), m, atol=TOL[dtype] * 100, rtol=0)
    # scaled (non-unit) dual quaternions give the same transform
    torch.testing.assert_close(R.dual_quat_to_matrix(3 * real, 3 * dual), m, atol=TOL[dtype] * 100, rtol=0)


# ---------------------------------------------------------------- gradients
_AXIS = torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64) / math.sqrt(0.98)

#: name -> (function of one float64 tensor, input factory). Inputs are generic (away from branch cuts).
GRAD_CASES = {
    "quat_normalize": (R.quat_normalize, lambda: _rand_quats(3) * 1.7),
    "quat_standardize": (R.quat_standardize, lambda: R.quat_standardize(_rand_quats(3))),
    "quat_conjugate": (R.quat_conjugate, lambda: _rand_quats(3)),
    "quat_multiply": (lambda q: R.quat_multiply(q, q.flip(0)), lambda: _rand_quats(3)),
    "quat_rotate": (lambda q: R.quat_rotate(q, torch.ones(3, 3, dtype=q.dtype)), lambda: _rand_quats(3)),
    "quat_to_matrix": (R.quat_to_matrix, lambda: _rand_quats(3)),
    "matrix_to_quat": (R.matrix_to_quat, lambda: R.quat_to_matrix(_rand_quats(3, seed=15))),
    "rotvec_to_quat": (R.rotvec_to_quat, lambda: torch.randn(3, 3, dtype=torch.float64)),
    "quat_to_rotvec": (R.quat_to_rotvec, lambda: R.quat_standardize(_rand_quats(3, seed=16))),
    "axis_angle_to_quat": (
        lambda a: R.axis_angle_to_quat(a[..., :3], a[..., 3]),
        lambda: torch.randn(3, 4, dtype=torch.float64),
    ),
    "quat_angle": (lambda q: R.quat_angle(q, q.flip(0) + 0.1), lambda: _rand_quats(3, seed=17)),
    "quat_angle_from_identity": (R.quat_angle, lambda: R.quat_standardize(_rand_quats(3, seed=17))),
    "quat_slerp": (lambda q: R.quat_slerp(q, q.flip(0), 0.3), lambda: _rand_quats(3, seed=18)),
    "swing_twist": (lambda q: torch.stack(R.swing_twist(q, _AXIS), -1), lambda: _rand_quats(3, seed=19)),
    "trs_to_matrix": (
        lambda x: R.trs_to_matrix(x[..., :3], x[..., 3:7], x[..., 7:]),
        lambda: torch.cat([torch.randn(3, 3), _rand_quats(3).float(), torch.rand(3, 3) + 0.5], -1).double(),
    ),
    "matrix_to_trs": (
        lambda m: torch.cat(R.matrix_to_trs(m), -1),
        lambda: R.trs_to_matrix(torch.randn(3, 3).double(), _rand_quats(3, seed=20), torch.rand(3, 3).double() + 1),
    ),
    "transform_points": (
        lambda m: R.transform_points(m, torch.ones(3, 3, dtype=m.dtype)),
        lambda: torch.randn(3, 4, 4, dtype=torch.float64),
    ),
    "matrix_to_dual_quat": (
        lambda m: torch.cat(R.matrix_to_dual_quat(m), -1),
        lambda: R.trs_to_matrix(torch.randn(3, 3).double(), _rand_quats(3, seed=21)),
    ),
    "dual_quat_to_matrix": (
        lambda x: R.dual_quat_to_matrix(x[..., :4], x[..., 4:]),
        lambda: torch.cat(R.matrix_to_dual_quat(R.trs_to_matrix(torch.randn(3, 3).double(), _rand_quats(3))), -1),
    ),
    "umeyama": (
        lambda d: R.umeyama(torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 3], [1, 1, 1]]).double(), d),
        lambda: torch.randn(5, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(22)),
    ),
}


def test_every_differentiable_function_has_a_gradcheck_case():
    skip = {"quat_identity", "random_quat"}  # no differentiable input
    covered = {name.removesuffix("_from_identity") for name in GRAD_CASES}
    assert set(R.__all__) - skip <= covered


@pytest.mark.parametrize("name", sorted(GRAD_CASES))
def test_gradcheck_float64(name):
    torch.manual_seed(0)
    fn, make = GRAD_CASES[name]
    x = make().detach().requires_grad_(True)
    assert torch.autograd.gradcheck(fn, (x,), eps=1e-6, atol=1e-5)


#: functions that take quaternions, evaluated at the identity and at 180 degrees
_Q_FUNCS = {
    "quat_normalize": R.quat_normalize,
    "quat_to_matrix": R.quat_to_matrix,
    "quat_to_rotvec": R.quat_to_rotvec,
    "quat_angle": R.quat_angle,
    "quat_angle_pair": lambda q: R.quat_angle(q, R.quat_identity(*q.shape[:-1], dtype=q.dtype)),
    "quat_slerp": lambda q: R.quat_slerp(R.quat_identity(*q.shape[:-1], dtype=q.dtype), q, 0.5),
    "swing_twist": lambda q: torch.stack(R.swing_twist(q, torch.tensor([1.0, 0, 0], dtype=q.dtype)), -1),
    "matrix_to_quat": lambda q: R.matrix_to_quat(R.quat_to_matrix(q)),
    "dual_quat": lambda q: torch.cat(R.matrix_to_dual_quat(R.trs_to_matrix(torch.ones(3, dtype=q.dtype), q)), -1),
}


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("name", sorted(_Q_FUNCS))
def test_finite_gradients_at_identity_and_180_degrees(name, dtype):
    x = torch.tensor(
        [
            [0.0, 0.0, 0.0, 1.0],  # identity
            [1.0, 0.0, 0.0, 0.0],  # 180 degrees about x (the twist axis of the swing_twist case)
            [0.0, 1.0, 0.0, 0.0],  # 180 degrees about y
            [0.0, 0.0, 1.0, 0.0],  # 180 degrees about z
        ],
        dtype=dtype,
    )
    for row in x:
        q = row.clone().requires_grad_(True)
        out = _Q_FUNCS[name](q[None])
        assert torch.isfinite(out).all(), (name, row)
        (g,) = torch.autograd.grad(out.sum(), q)
        assert torch.isfinite(g).all(), (name, row, g)


def test_finite_gradient_rotvec_to_quat_at_zero_and_pi():
    for v in [torch.zeros(3), torch.tensor([math.pi, 0.0, 0.0])]:
        for dtype in DTYPES:
            x = v.to(dtype).requires_grad_(True)
            (g,) = torch.autograd.grad(R.rotvec_to_quat(x).sum(), x)
            assert torch.isfinite(g).all()
