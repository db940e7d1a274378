"""Helper bones: per-pose log-scale / quaternion / translation local to a parent joint."""

import math

import pytest
import torch

from torchrig.helper_bones import HelperBones, helper_inverse_bind
from torchrig.rig import ConvertedRig
from torchrig.rotations import axis_angle_to_quat, quat_identity, random_quat, trs_to_matrix
from torchrig.skeleton import Skeleton
from torchrig.skinning import skinning_transforms

D = torch.float64


def _skeleton():
    t = torch.tensor([[0.1, 0.2, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=D)
    r = axis_angle_to_quat(
        torch.tensor([[0.0, 0, 1], [1.0, 0, 0], [0, 1.0, 0]], dtype=D), torch.tensor([0.3, 0.2, -0.4], dtype=D)
    )
    return Skeleton(["a", "b", "c"], torch.tensor([-1, 0, 1]), t, r)


def _setup(Q=5, seed=0):
    sk = _skeleton()
    g = torch.Generator().manual_seed(seed)
    poses = random_quat(Q, 3, generator=g, dtype=D)
    G = sk.forward_kinematics(poses)
    # a bind pose that is not the rest pose, and a mesh node that is not at the origin
    ibm = torch.linalg.inv(sk.forward_kinematics(random_quat(3, generator=g, dtype=D)))
    mesh = trs_to_matrix(torch.tensor([0.3, -0.2, 0.5], dtype=D), random_quat(generator=g, dtype=D))
    return sk, poses, G, ibm, torch.linalg.inv(mesh), mesh


def test_rest_parameters_skin_like_the_parent():
    sk, poses, G, ibm, mesh_inv, _ = _setup()
    hb = HelperBones(5, dtype=D)
    hb.add(
        1,
        torch.tensor([0.2, 0.5, -0.1], dtype=D),
        rest_rotation=axis_angle_to_quat(torch.tensor([0, 0, 1.0], dtype=D), torch.tensor(0.7, dtype=D)),
    )
    hb.add(2, torch.tensor([-0.3, 0.0, 0.4], dtype=D), rest_scale=torch.tensor([1.5, 0.5, 2.0], dtype=D))
    X = hb.skin_transforms(G, ibm, mesh_inv)
    joints = skinning_transforms(G, ibm, mesh_inv)
    assert X.shape == (5, 2, 4, 4)
    torch.testing.assert_close(X, joints[:, [1, 2]], atol=1e-12, rtol=0)
    t, q, s = hb.local()
    assert t.shape == (5, 2, 3) and q.shape == (5, 2, 4) and s.shape == (5, 2, 3)
    # the same as the converted rig's helper bones (one convention for both)
    rig_ibm = helper_inverse_bind(ibm, hb.parents, hb.rest_local())
    torch.testing.assert_close(rig_ibm, hb.inverse_bind(ibm))


def test_non_rest_parameters_match_converted_rig():
    sk, poses, G, ibm, mesh_inv, mesh = _setup(Q=4, seed=1)
    g = torch.Generator().manual_seed(2)
    hb = HelperBones(4, dtype=D)
    init_t = torch.randn(4, 3, generator=g, dtype=D)
    init_q = random_quat(4, generator=g, dtype=D)
    init_s = 0.5 + torch.rand(4, 3, generator=g, dtype=D)
    hb.add(0, torch.tensor([0.1, 0.1, 0.1], dtype=D), init_t, init_q, init_s)
    X = hb.skin_transforms(G, ibm, mesh_inv)
    V = 6
    rig = ConvertedRig(
        skeleton=sk,
        bind_vertices=torch.randn(V, 3, generator=g, dtype=D),
        faces=torch.tensor([[0, 1, 2]]),
        inverse_bind=ibm,
        mesh_transform=mesh,
        weight_indices=torch.zeros(V, 1, dtype=torch.long),
        weight_values=torch.ones(V, 1, dtype=D),
        helper_parents=hb.parents,
        helper_rest_translation=hb.rest_translation,
        helper_rest_rotation=hb.rest_rotation,
        helper_rest_scale=hb.rest_scale,
    )
    t, q, s = hb.local()
    torch.testing.assert_close(rig.bone_transforms(poses, t, q, s)[:, 3:], X, atol=1e-12, rtol=0)
    torch.testing.assert_close(s[:, 0], init_s)  # log-scale parametrisation round trip


def test_add_keeps_existing_helpers_and_state_round_trip():
    hb = HelperBones(3, dtype=D)
    hb.add(0, torch.zeros(3, dtype=D), init_t=torch.tensor([1.0, 2.0, 3.0], dtype=D))
    with torch.no_grad():
        hb.translation[:, 0, 0] = torch.tensor([5.0, 6.0, 7.0], dtype=D)
    before = [p.detach().clone() for p in (hb.translation, hb.rotation, hb.log_scale)]
    assert hb.add(2, torch.ones(3, dtype=D)) == 1
    assert hb.num_helpers == 2 and hb.parents.tolist() == [0, 2]
    for p, b in zip((hb.translation, hb.rotation, hb.log_scale), before, strict=True):
        assert torch.equal(p[:, :1], b)
    torch.testing.assert_close(hb.translation[:, 1], torch.ones(3, 3, dtype=D))  # default: rest TRS
    hb2 = HelperBones.from_state(hb.state())
    for a, b in zip(hb.local(), hb2.local(), strict=True):
        assert torch.equal(a, b)
    assert torch.equal(hb2.parents, hb.parents) and torch.equal(hb2.rest_translation, hb.rest_translation)


def test_rigid_keeps_scale_exactly_one_through_optimisation():
    sk, poses, G, ibm, mesh_inv, _ = _setup(Q=6, seed=3)
    hb = HelperBones(6, rigid=True, dtype=D)
    hb.add(1, torch.zeros(3, dtype=D), init_s=torch.full((3,), 2.0, dtype=D))  # ignored: rigid
    assert not hb.log_scale.requires_grad
    target = skinning_transforms(G, ibm, mesh_inv)[:, [2]] @ torch.diag(torch.tensor([2.0, 0.5, 1.0, 1.0], dtype=D))
    opt = torch.optim.Adam([p for p in hb.parameters() if p.requires_grad], lr=0.05)
    first = None
    for _ in range(60):
        opt.zero_grad()
        loss = ((hb.skin_transforms(G, ibm, mesh_inv) - target) ** 2).sum()
        first = float(loss.detach()) if first is None else first
        loss.backward()
        opt.step()
    assert float(loss.detach()) < first  # it optimised the rotation / translation
    assert torch.equal(hb.local()[2], torch.ones(6, 1, 3, dtype=D))
    assert torch.equal(hb.log_scale, torch.zeros(6, 1, 3, dtype=D))
    # non-rigid helpers do change scale under the same optimisation
    hb2 = HelperBones(6, dtype=D)
    hb2.add(1, torch.zeros(3, dtype=D))
    opt = torch.optim.Adam(hb2.parameters(), lr=0.05)
    for _ in range(20):
        opt.zero_grad()
        ((hb2.skin_transforms(G, ibm, mesh_inv) - target) ** 2).sum().backward()
        opt.step()
    assert not torch.allclose(hb2.local()[2], torch.ones(6, 1, 3, dtype=D))


def test_normalised_rotation_and_errors():
    hb = HelperBones(2, dtype=D)
    hb.add(0, torch.zeros(3, dtype=D), init_q=torch.tensor([0.0, 0.0, 0.0, 3.0], dtype=D))
    torch.testing.assert_close(hb.local()[1], quat_identity(2, 1, dtype=D))
    assert math.isclose(float(hb.rotation.detach()[0, 0, 3]), 3.0)  # the parameter itself is free
    with pytest.raises(ValueError, match=r"\(2, 3\)"):
        hb.add(0, torch.zeros(3, dtype=D), init_t=torch.zeros(3, 3, dtype=D))
    with pytest.raises(ValueError, match="positive"):
        hb.add(0, torch.zeros(3, dtype=D), init_s=-torch.ones(3, dtype=D))
    with pytest.raises(ValueError, match="joint_globals"):
        hb.skin_transforms(torch.zeros(3, 3, 4, 4, dtype=D), torch.zeros(3, 4, 4, dtype=D))
