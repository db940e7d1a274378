"""torchrig.deformers.skinned: LBS and DQS source rigs against per-vertex formulas, and their gradients."""

import pytest
import torch

from torchrig.deformers.skinned import DQSDeformer, LBSDeformer
from torchrig.rotations import axis_angle_to_quat, quat_normalize, transform_points
from torchrig.skeleton import Skeleton
from torchrig.skinned_mesh import SkinnedMesh

D = torch.float64

pytestmark = pytest.mark.usefixtures("one_thread")


def _mesh(seed=0, V=12, one_bone=False):
    g = torch.Generator().manual_seed(seed)
    sk = Skeleton(["a", "b", "c"], torch.tensor([-1, 0, 1]),
                  torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=D),
                  quat_normalize(torch.randn(3, 4, generator=g, dtype=D)))  # fmt: skip
    v = torch.randn(V, 3, generator=g, dtype=D)
    if one_bone:
        idx = torch.randint(0, 3, (V, 1), generator=g)
        w = torch.ones(V, 1, dtype=D)
    else:
        idx = torch.stack([torch.randperm(3, generator=g)[:2] for _ in range(V)])
        w = torch.rand(V, 2, generator=g, dtype=D) + 0.1
        w = w / w.sum(1, keepdim=True)
    faces = torch.tensor([[0, 1, 2], [2, 3, 4]])
    return SkinnedMesh(skeleton=sk, bind_vertices=v, faces=faces, weight_indices=idx, weight_values=w)


def _poses(Q=4, seed=1):
    g = torch.Generator().manual_seed(seed)
    return axis_angle_to_quat(torch.randn(Q, 3, 3, generator=g, dtype=D), 2 * torch.rand(Q, 3, generator=g, dtype=D))


def test_weights_are_required():
    m = _mesh()
    bare = SkinnedMesh(skeleton=m.skeleton, bind_vertices=m.bind_vertices, faces=m.faces)
    for cls in (LBSDeformer, DQSDeformer):
        with pytest.raises(ValueError, match=f"{cls.__name__}: skin weights are required"):
            cls(bare)


def test_lbs_is_the_weighted_sum_of_skinned_positions():
    m = _mesh()
    d = LBSDeformer(m)
    P = _poses()
    out = d.deform(P)
    M = d.skin_transforms(P)
    ref = torch.zeros_like(out)
    for i in range(m.num_vertices):
        for k in range(2):
            ref[:, i] += m.weight_values[i, k] * transform_points(M[:, m.weight_indices[i, k]], m.bind_vertices[i])
    torch.testing.assert_close(out, ref)


def test_the_rest_pose_gives_the_bind_mesh_with_default_inverse_binds():
    for cls in (LBSDeformer, DQSDeformer):
        d = cls(_mesh())
        torch.testing.assert_close(d.rest_vertices(), d.bind_vertices)


def test_dqs_equals_lbs_for_rigidly_bound_vertices_and_keeps_lengths():
    m = _mesh(one_bone=True)
    P = _poses()
    lbs, dqs = LBSDeformer(m).deform(P), DQSDeformer(m).deform(P)
    torch.testing.assert_close(dqs, lbs)
    same = m.weight_indices[:, 0] == m.weight_indices[0, 0]  # vertices on the same bone keep their distances
    v = m.bind_vertices[same]
    dist = torch.cdist(v, v)
    torch.testing.assert_close(torch.cdist(dqs[:, same], dqs[:, same]), dist.expand(len(P), -1, -1))


def test_dqs_differs_from_lbs_where_weights_blend_but_not_at_rest():
    m = _mesh()
    P = _poses()
    lbs, dqs = LBSDeformer(m).deform(P), DQSDeformer(m).deform(P)
    assert float((lbs - dqs).norm(dim=-1).max()) > 1e-3
    rest = m.skeleton.rest_pose(1)
    torch.testing.assert_close(DQSDeformer(m).deform(rest), LBSDeformer(m).deform(rest))


@pytest.mark.parametrize("cls", [LBSDeformer, DQSDeformer])
def test_gradients_through_the_rotations(cls):
    d = cls(_mesh(V=5))
    q = _poses(Q=2).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda r: d.deform(r).sum(-1), (q,), atol=1e-6)
