"""torchrig.deformers.base: the Deformer interface (mesh fields, chunking, rest mesh, device/dtype moves)."""

import pytest
import torch

import torchrig.deformers.base as base
from torchrig.deformers.base import Deformer, NotEvaluableError, pose_chunks
from torchrig.errors import TorchrigError
from torchrig.rotations import axis_angle_to_quat, quat_identity, transform_points
from torchrig.skeleton import Skeleton
from torchrig.skinned_mesh import SkinnedMesh

D = torch.float64


class _Shift(Deformer):
    """Moves every vertex by the sum of the joints' rotation angles along x (a pose-dependent toy rig)."""

    def _deform(self, rotations):
        self.calls.append(rotations.shape[0])
        angle = 2 * torch.atan2(rotations[..., :3].norm(dim=-1), rotations[..., 3]).sum(-1)  # (Q,)
        out = self.bind_vertices.expand(rotations.shape[0], -1, -1).clone()
        out[..., 0] += angle[:, None]
        return out


def _mesh(weights=False, bind_offset=0.0):
    sk = Skeleton(["root", "tip"], torch.tensor([-1, 0]), torch.tensor([[0.0, 0, 0], [1, 0, 0]], dtype=D),
                  quat_identity(2, dtype=D))  # fmt: skip
    v = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=D)
    kw = {}
    if weights:
        kw = {"weight_indices": torch.zeros(3, 1, dtype=torch.long), "weight_values": torch.ones(3, 1, dtype=D)}
    if bind_offset:  # the bind pose is the rest pose shifted: inverse binds that undo a translation
        ibm = torch.eye(4, dtype=D).repeat(2, 1, 1)
        ibm[0, 0, 3], ibm[1, 0, 3] = -bind_offset, -1.0 - bind_offset
        kw["inverse_bind"] = ibm
    return SkinnedMesh(skeleton=sk, bind_vertices=v, faces=torch.tensor([[0, 1, 2]]), **kw)


def _toy():
    d = _Shift(_mesh(), name="toy")
    d.calls = []
    return d


def test_the_constructor_wants_a_skinned_mesh_and_weights_when_required():
    with pytest.raises(TypeError, match=r"_Shift: expected a SkinnedMesh as the first argument, got dict"):
        _Shift({"vertices": 1})

    class _NeedsWeights(_Shift):
        requires_weights = True

    with pytest.raises(ValueError, match="_NeedsWeights: skin weights are required"):
        _NeedsWeights(_mesh())
    assert _NeedsWeights(_mesh(weights=True)).num_vertices == 3


def test_mesh_fields_are_read_only_views_of_the_mesh():
    d = _toy()
    assert d.name == "toy" and d.num_vertices == 3 and d.num_joints == 2
    assert d.bind_vertices is d.mesh.bind_vertices and d.skeleton is d.mesh.skeleton
    assert d.weight_indices is None and d.weight_values is None
    with pytest.raises(AttributeError, match=r"_Shift.bind_vertices is the mesh's"):
        d.bind_vertices = torch.zeros(3, 3)
    assert isinstance(Deformer.faces, base._MeshField)  # on the class: the descriptor itself


def test_forward_checks_the_pose_and_chunks_long_batches(monkeypatch):
    d = _toy()
    with pytest.raises(ValueError):
        d.deform(quat_identity(2, 3, dtype=D))  # 3 joints for a 2-joint skeleton
    with pytest.raises(ValueError, match=r"\(Q, J, 4\)"):
        d.deform(quat_identity(2, dtype=D))  # no pose axis
    g = torch.Generator().manual_seed(0)
    P = axis_angle_to_quat(torch.randn(7, 2, 3, generator=g, dtype=D), torch.rand(7, 2, generator=g, dtype=D))
    whole = d.deform(P)
    assert d.calls == [7]
    monkeypatch.setattr(base, "pose_chunks", lambda q, v: pose_chunks(q, v, budget=6))  # 2 poses of 3 vertices
    d.calls.clear()
    chunked = d.deform(P.float())  # also cast to the mesh's dtype
    assert d.calls == [2, 2, 2, 1] and chunked.dtype == D
    torch.testing.assert_close(chunked, whole)


def test_pose_chunks_tile_the_pose_axis():
    for q, v, budget in ((0, 10, 5), (5, 1, 2), (10, 3, 9), (4, 100, 10)):
        sl = pose_chunks(q, v, budget)
        assert [i for s in sl for i in range(s.start, s.stop)] == list(range(q))
        assert all(s.stop - s.start == max(1, budget // v) for s in sl[:-1])


def test_skin_transforms_follow_gltf_and_the_rest_mesh_differs_from_the_bind_mesh():
    """With inverse binds that shift the mesh, the rest mesh is the bind mesh moved by the shift."""

    class _Rigid(Deformer):
        requires_weights = True

        def _deform(self, rotations):
            return self.blend(self.skin_transforms(rotations))

    d = _Rigid(_mesh(weights=True, bind_offset=0.5))
    M = d.skin_transforms(d.skeleton.rest_pose(1))
    expected = d.skeleton.rest_globals() @ d.inverse_bind
    torch.testing.assert_close(M[0], expected)
    torch.testing.assert_close(d.rest_vertices(), transform_points(M[0, 0], d.bind_vertices))
    torch.testing.assert_close(d.rest_vertices()[:, 0], d.bind_vertices[:, 0] - 0.5)
    assert d.bbox_diagonal() == pytest.approx(2**0.5)


def test_to_moves_the_mesh_and_the_animations():
    d = _toy()
    d.animations["wave"] = quat_identity(4, 2, dtype=D)
    f = d.to(torch.float32)
    assert f is d and d.bind_vertices.dtype == torch.float32 and d.skeleton.dtype == torch.float32
    assert d.animations["wave"].dtype == torch.float32 and d.mesh.mesh_inverse.dtype == torch.float32
    assert d.deform(quat_identity(1, 2)).dtype == torch.float32


def test_the_base_class_is_abstract_and_not_evaluable_is_a_torchrig_error():
    with pytest.raises(NotImplementedError):
        Deformer(_mesh()).deform(quat_identity(1, 2, dtype=D))
    assert issubclass(NotEvaluableError, TorchrigError) and issubclass(NotEvaluableError, RuntimeError)


def test_an_empty_pose_batch_gives_an_empty_result():
    out = _toy().deform(quat_identity(0, 2, dtype=D))
    assert out.shape == (0, 3, 3)
