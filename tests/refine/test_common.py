"""torchrig.refine.common: the fixed skeleton part of the skinning, the trained rows, the validation split."""

import pytest
import torch

from torchrig.refine.common import fixed_joint_points, rig_rows, validation_split
from torchrig.rig import ConvertedRig
from torchrig.rotations import axis_angle_to_quat, quat_identity, transform_points, trs_to_matrix
from torchrig.skeleton import Skeleton
from torchrig.skinned_mesh import SkinnedMesh

D = torch.float64


def _rig(seed=0):
    g = torch.Generator().manual_seed(seed)
    sk = Skeleton(["a", "b"], torch.tensor([-1, 0]), torch.tensor([[0.0, 0, 0], [1, 0, 0]], dtype=D),
                  quat_identity(2, dtype=D))  # fmt: skip
    v = torch.randn(6, 3, generator=g, dtype=D)
    turn = axis_angle_to_quat(torch.tensor([0.0, 1, 0], dtype=D), torch.tensor(0.4, dtype=D))
    mesh_tf = trs_to_matrix(torch.tensor([0.2, -0.1, 0.5], dtype=D), turn)
    mesh = SkinnedMesh(skeleton=sk, bind_vertices=v, faces=torch.tensor([[0, 1, 2], [3, 4, 5]]), mesh_transform=mesh_tf)
    idx = torch.tensor([[0, 1], [1, 2], [2, 0], [0, 1], [1, 0], [2, 1]])  # bone 2 = the helper
    w = torch.rand(6, 2, generator=g, dtype=D)
    return ConvertedRig(mesh, idx, w / w.sum(1, keepdim=True), helper_parents=torch.tensor([1]))


def test_fixed_joint_points_are_each_slots_skinned_vertex():
    rig = _rig()
    g = torch.Generator().manual_seed(1)
    poses = axis_angle_to_quat(torch.randn(3, 2, 3, generator=g, dtype=D), torch.rand(3, 2, generator=g, dtype=D))
    globals_, mesh_inv, fixed = fixed_joint_points(rig, poses, rig.weight_indices)
    assert globals_.shape == (3, 2, 4, 4) and fixed.shape == (2, 3, 6, 3)
    torch.testing.assert_close(globals_, rig.skeleton.forward_kinematics(poses))
    torch.testing.assert_close(mesh_inv @ rig.mesh_transform, torch.eye(4, dtype=D))
    M = mesh_inv @ globals_ @ rig.inverse_bind  # glTF: inv(mesh) G_j IBM_j
    for k in range(2):
        for i in range(6):
            j = int(rig.weight_indices[i, k])
            j = 0 if j >= 2 else j  # a helper slot holds joint 0's point (masked out by the caller)
            torch.testing.assert_close(fixed[k, :, i], transform_points(M[:, j], rig.bind_vertices[i]))
    assert not fixed.requires_grad


def test_rig_rows_keeps_the_rows_and_drops_the_faces():
    rig = _rig()
    rows = torch.tensor([4, 1])
    sub = rig_rows(rig, rows)
    assert sub.bind_vertices.shape == (2, 3) and sub.faces.shape == (0, 3)
    assert torch.equal(sub.bind_vertices, rig.bind_vertices[rows])
    assert torch.equal(sub.weight_indices, rig.weight_indices[rows])
    assert torch.equal(sub.weight_values, rig.weight_values[rows])
    assert torch.equal(sub.helper_parents, rig.helper_parents) and sub.skeleton is rig.skeleton


@pytest.mark.parametrize("Q,every", [(10, 3), (9, 3), (7, 2), (5, 1), (2, 5), (1, 2)])
def test_validation_split(Q, every):
    train, val = validation_split(Q, every)
    assert train.shape == val.shape == (Q,) and train.dtype == torch.bool
    expected_val = torch.arange(Q) % every == every - 1
    if 0 < int(expected_val.sum()) < Q:
        assert torch.equal(val, expected_val) and torch.equal(train, ~expected_val)
    else:  # too few poses to split: both are all poses
        assert bool(train.all()) and bool(val.all())
