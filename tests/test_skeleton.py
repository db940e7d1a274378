"""Tests of torchrig.skeleton: FK against a hand-computed chain, validation, limits, helpers."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchrig import rotations as R
from torchrig.skeleton import JointLimits, Skeleton, forward_kinematics


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1]])


def _t(x: float, y: float, z: float) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = [x, y, z]
    return m


def _qz(a: float) -> torch.Tensor:
    return torch.tensor([0.0, 0.0, math.sin(a / 2), math.cos(a / 2)], dtype=torch.float64)


def _qx(a: float) -> torch.Tensor:
    return torch.tensor([math.sin(a / 2), 0.0, 0.0, math.cos(a / 2)], dtype=torch.float64)


def _chain() -> Skeleton:
    return Skeleton(
        names=["root", "elbow", "wrist"],
        parents=[-1, 0, 1],
        rest_translations=torch.tensor([[1.0, 2.0, 0.0], [2.0, 0.0, 0.0], [0.0, 1.5, 0.0]], dtype=torch.float64),
        rest_rotations=torch.stack([_qz(0.0), _qz(0.0), _qz(0.0)]),
        rest_scales=torch.tensor([[1.0, 1.0, 1.0], [2.0, 2.0, 2.0], [1.0, 1.0, 1.0]], dtype=torch.float64),
        root_transform=torch.from_numpy(_t(0.0, 0.0, -1.0)),
    )


def test_forward_kinematics_matches_hand_computed_chain():
    sk = _chain()
    a, b, c = 0.3, -1.1, 0.7
    pose = torch.stack([_qz(a), _qz(b), _qx(c)])[None]
    g = sk.forward_kinematics(pose)[0].numpy()
    s2 = np.diag([2.0, 2.0, 2.0, 1.0])
    # G_j = G_parent @ T_j @ R_j @ S_j, root under root_transform
    g0 = _t(0, 0, -1) @ _t(1, 2, 0) @ _rz(a)
    g1 = g0 @ _t(2, 0, 0) @ _rz(b) @ s2
    g2 = g1 @ _t(0, 1.5, 0) @ _rx(c)
    np.testing.assert_allclose(g, np.stack([g0, g1, g2]), atol=1e-12)
    # joint positions: the child offset is scaled by the parent's scale (glTF semantics)
    np.testing.assert_allclose(g[2, :3, 3], g1[:3, 3] + 2.0 * (g1[:3, :3] / 2.0) @ np.array([0, 1.5, 0]))


def test_forward_kinematics_batched_and_both_dtypes():
    sk = _chain()
    pose = R.random_quat(2, 5, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    g = sk.forward_kinematics(pose)
    assert g.shape == (2, 5, 3, 4, 4)
    for i in range(2):
        for k in range(5):
            torch.testing.assert_close(g[i, k], sk.forward_kinematics(pose[i, k][None])[0])
    g32 = sk.to(torch.float32).forward_kinematics(pose.float())
    assert g32.dtype == torch.float32
    torch.testing.assert_close(g32.double(), g, atol=1e-5, rtol=0)


def test_forward_kinematics_function_computes_levels_itself_and_has_gradients():
    sk = _chain()
    pose = R.random_quat(4, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    local = sk.local_transforms(pose).requires_grad_(True)
    g = forward_kinematics(local, sk.parents, sk.root_transform)
    torch.testing.assert_close(g, sk.forward_kinematics(pose))
    (grad,) = torch.autograd.grad(g[..., 2, :3, 3].sum(), local)
    assert torch.isfinite(grad).all() and float(grad[..., 0, :, :].abs().sum()) > 0
    assert torch.autograd.gradcheck(
        lambda q: sk.forward_kinematics(q), (pose[:2].clone().requires_grad_(True),), eps=1e-6, atol=1e-5
    )


def test_parents_must_be_topologically_ordered_and_acyclic():
    t = torch.zeros(2, 3)
    q = R.quat_identity(2)
    with pytest.raises(ValueError, match=r"parents\[0\].*got 1"):
        Skeleton(["a", "b"], [1, -1], t, q)  # child before parent
    with pytest.raises(ValueError, match=r"parents\[1\].*got 1"):
        Skeleton(["a", "b"], [-1, 1], t, q)  # self loop (a cycle of length one)
    with pytest.raises(ValueError, match=r"parents\[0\].*got 1"):
        Skeleton(["a", "b"], [1, 0], t, q)  # two-cycle
    with pytest.raises(ValueError, match=r"parents\[1\].*got -2"):
        Skeleton(["a", "b"], [-1, -2], t, q)
    with pytest.raises(ValueError, match="unique"):
        Skeleton(["a", "a"], [-1, 0], t, q)
    with pytest.raises(ValueError, match=r"rest_translations.*\(2, 3\).*\(2, 2\)"):
        Skeleton(["a", "b"], [-1, 0], torch.zeros(2, 2), q)


def test_pose_shape_errors_and_lookups():
    sk = _chain()
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 4\).*\(5, 2, 4\)"):
        sk.forward_kinematics(torch.zeros(5, 2, 4))
    assert sk.index("elbow") == 1 and sk.children(0) == [1] and sk.children(2) == []
    with pytest.raises(KeyError, match="no joint named 'knee'"):
        sk.index("knee")
    assert sk.rest_pose(2, 3).shape == (2, 3, 3, 4)


def test_relative_rotations_round_trip():
    sk = Skeleton(
        ["a", "b"],
        [-1, 0],
        torch.tensor([[0.0, 0, 0], [1, 0, 0]], dtype=torch.float64),
        torch.stack([_qz(0.4), _qx(-0.9)]),
    )
    pose = R.random_quat(6, 2, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    rel = sk.relative_rotations(pose)
    torch.testing.assert_close(sk.from_relative(rel), pose)
    rest_rel = sk.relative_rotations(sk.rest_pose(1))
    torch.testing.assert_close(rest_rel, R.quat_identity(1, 2, dtype=torch.float64))


def test_limits_contains():
    axis = torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64)
    lim = JointLimits(
        twist_axis=axis,
        swing=torch.tensor([0.5], dtype=torch.float64),
        twist_min=torch.tensor([-0.2], dtype=torch.float64),
        twist_max=torch.tensor([0.4], dtype=torch.float64),
    )

    def q(swing_axis, swing, twist):
        s = R.axis_angle_to_quat(torch.tensor(swing_axis, dtype=torch.float64), torch.tensor(swing).double())
        t = R.axis_angle_to_quat(axis[0], torch.tensor(twist, dtype=torch.float64))
        return R.quat_multiply(s, t)[None]  # (J=1, 4)

    cases = [
        (q([0, 1, 0], 0.0, 0.0), True),
        (q([0, 1, 0], 0.45, 0.35), True),
        (q([0, 1, 1], 0.49, -0.19), True),
        (q([0, 1, 0], 0.55, 0.0), False),  # swing outside the cone
        (q([0, 0, 1], 0.1, 0.45), False),  # twist above max
        (q([0, 0, 1], 0.1, -0.25), False),  # twist below min
    ]
    got = lim.contains(torch.stack([c for c, _ in cases]))
    assert got.shape == (len(cases), 1)
    assert got[:, 0].tolist() == [ok for _, ok in cases]
    # -q is the same rotation: same answer
    assert lim.contains(-torch.stack([c for c, _ in cases]))[:, 0].tolist() == [ok for _, ok in cases]


def test_default_limits_and_twist_axes_point_along_the_bones():
    # non-identity rest rotations: the default twist axis (in the joint's local rest frame) must map to
    # the bone direction in world space, for inner joints (towards the child) and for leaves (incoming bone)
    sk = Skeleton(
        names=["a", "b", "c", "d"],
        parents=[-1, 0, 1, 1],
        rest_translations=torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 2]], dtype=torch.float64),
        rest_rotations=torch.stack([_qz(0.3), _qx(math.pi / 2), _qz(-1.0), _qx(0.7)]),
    )
    g = sk.rest_globals()
    pos = g[:, :3, 3]
    world_axis = (g[:, :3, :3] @ sk.limits.twist_axis[..., None])[..., 0]
    expected = torch.stack([pos[1] - pos[0], pos[2] - pos[1], pos[2] - pos[1], pos[3] - pos[1]])
    expected = expected / torch.linalg.norm(expected, dim=-1, keepdim=True)
    torch.testing.assert_close(world_axis, expected)
    torch.testing.assert_close(sk.limits.swing, torch.full((4,), math.pi / 2, dtype=torch.float64))
    # the rest pose is within the default limits
    assert bool(sk.limits.contains(sk.relative_rotations(sk.rest_pose(1))).all())


def test_map_and_to_convert_every_tensor():
    sk = _chain().to(torch.float32)
    assert sk.dtype == torch.float32
    assert sk.rest_rotations.dtype == sk.root_transform.dtype == sk.limits.swing.dtype == torch.float32
    assert sk.parents.dtype == torch.long
    assert sk.forward_kinematics(sk.rest_pose(1)).dtype == torch.float32
