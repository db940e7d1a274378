"""torchrig.sampling.measures: displacement and dependency measures against closed forms, argmax ties, errors.

(LBS weight recovery and the interaction counts are in tests/sampling/test_selection.py.)
"""

import math

import pytest
import torch

from torchrig.deformers.base import Deformer
from torchrig.deformers.skinned import LBSDeformer
from torchrig.rotations import axis_angle_to_quat, quat_identity
from torchrig.sampling.grid import per_joint_samples
from torchrig.sampling.measures import displacement_dependency, joint_interactions, stable_argmax
from torchrig.skeleton import Skeleton
from torchrig.skinned_mesh import SkinnedMesh

D = torch.float64

pytestmark = pytest.mark.usefixtures("one_thread")


def _mesh(J=3):
    t = torch.zeros(J, 3, dtype=D)
    t[1:, 0] = 1.0
    sk = Skeleton([f"j{i}" for i in range(J)], [-1] + list(range(J - 1)), t, quat_identity(J, dtype=D))
    x = torch.linspace(0.05, J - 0.05, 4 * J, dtype=D)
    v = torch.cat([torch.stack([x, torch.full_like(x, y), torch.zeros_like(x)], 1) for y in (-0.2, 0.2)])
    bone = v[:, 0].floor().long().clamp(max=J - 1)
    return SkinnedMesh(skeleton=sk, bind_vertices=v, faces=torch.tensor([[0, 1, 2]]),
                       weight_indices=bone[:, None], weight_values=torch.ones(len(v), 1, dtype=D))  # fmt: skip


class _Static(Deformer):
    """Ignores the pose: nothing moves."""

    def _deform(self, rotations):
        return self.bind_vertices.expand(rotations.shape[0], -1, -1).clone()


class _HalfRigid(LBSDeformer):
    """Moves every vertex half-way between the rest mesh and its LBS position: dependency 1/2 where LBS says 1."""

    def _deform(self, rotations):
        return 0.5 * (self.bind_vertices + self.blend(self.skin_transforms(rotations)))


def test_the_rms_displacement_of_a_rigidly_carried_vertex_is_its_chord():
    """Rotating joint j by angle t about z moves a vertex at distance r from it by the chord 2 r sin(t / 2)."""
    mesh = _mesh()
    d = LBSDeformer(mesh)
    angles = torch.tensor([0.3, 0.8, 1.4], dtype=D)
    poses = quat_identity(6, 3, dtype=D)
    poses[:3, 1] = axis_angle_to_quat(torch.tensor([0.0, 0, 1], dtype=D).expand(3, 3), angles)
    poses[3:, 2] = poses[:3, 1]
    ids = torch.tensor([1, 1, 1, 2, 2, 2])
    disp, dep = displacement_dependency(d, poses, ids)
    v = mesh.bind_vertices
    for j, pivot in ((1, torch.tensor([1.0, 0, 0], dtype=D)), (2, torch.tensor([2.0, 0, 0], dtype=D))):
        carried = v[:, 0] >= j
        r = (v - pivot).norm(dim=1)
        expected = r * torch.sqrt((4 * torch.sin(angles / 2) ** 2).mean())
        torch.testing.assert_close(disp[carried, j], expected[carried])
        assert bool((disp[~carried, j] == 0).all())
    assert bool((disp[:, 0] == 0).all()) and bool((dep[:, 0] == 0).all())  # joint 0 has no samples
    torch.testing.assert_close(dep[:, 1:], torch.nn.functional.one_hot(mesh.weight_indices[:, 0], 3)[:, 1:].to(D))


def test_dependency_is_the_share_of_the_motion_that_follows_the_joint():
    d = _HalfRigid(_mesh())
    poses, ids = per_joint_samples(d.skeleton, 6)
    _, dep = displacement_dependency(d, poses, ids)
    w = torch.nn.functional.one_hot(d.weight_indices[:, 0], 3).to(D)
    torch.testing.assert_close(dep, 0.5 * w, atol=1e-12, rtol=0)
    _, sub = displacement_dependency(d, poses, ids, per_joint=False)
    torch.testing.assert_close(sub, 0.5 * w.flip(1).cumsum(1).flip(1), atol=1e-12, rtol=0)


def test_a_rig_that_does_not_move_has_zero_measures():
    d = _Static(_mesh())
    poses, ids = per_joint_samples(d.skeleton, 4)
    disp, dep = displacement_dependency(d, poses, ids)
    assert disp.shape == dep.shape == (24, 3) and disp.dtype == D
    assert bool((disp == 0).all()) and bool((dep == 0).all())


def test_the_measures_come_back_in_the_sources_dtype():
    d = LBSDeformer(_mesh()).to(torch.float32)
    poses, ids = per_joint_samples(d.skeleton, 4)
    disp, dep = displacement_dependency(d, poses, ids)
    assert disp.dtype == dep.dtype == torch.float32
    assert float(dep.max()) <= 1.0 and float(dep.min()) >= 0.0


def test_bad_poses_and_joint_ids_are_refused():
    d = LBSDeformer(_mesh())
    poses, ids = per_joint_samples(d.skeleton, 2)
    with pytest.raises(ValueError, match=r"poses: expected shape \(Q, 3, 4\), got \(6, 2, 4\)"):
        displacement_dependency(d, poses[:, :2], ids)
    with pytest.raises(ValueError, match=r"joint_ids: must lie in \[0, 3\), got range \[0, 3\]"):
        displacement_dependency(d, poses, torch.tensor([0, 0, 1, 1, 2, 3]))


def test_stable_argmax_ties_infinities_and_errors():
    x = torch.tensor([1.0, 5.0, 5.0 + 1e-12, 4.0], dtype=D)
    assert stable_argmax(x) == 2 and stable_argmax(x, tol=1e-9) == 1
    assert stable_argmax(torch.tensor([1.0, math.inf, 2.0, math.inf]), tol=1.0) == 1
    assert stable_argmax(torch.tensor([-math.inf, -math.inf])) == 0
    for bad in (torch.zeros(0), torch.zeros(2, 2)):
        with pytest.raises(ValueError, match="stable_argmax: expected a non-empty"):
            stable_argmax(bad)


def test_joint_interactions_is_a_symmetric_count_matrix():
    g = torch.Generator().manual_seed(0)
    dep = torch.rand(40, 5, generator=g, dtype=D)
    m = joint_interactions(dep, tau=0.5)
    dense = (dep > 0.5).long()
    assert torch.equal(m, dense.T @ dense) and torch.equal(m, m.T)
    assert torch.equal(torch.diagonal(m), dense.sum(0))
    with pytest.raises(ValueError, match=r"dependency: expected shape \(V, J\)"):
        joint_interactions(dep[0])
    with pytest.raises(ValueError, match=r"nonrigid: expected shape \(40, 5\), got \(40, 4\)"):
        joint_interactions(dep, nonrigid=dep[:, :4])
    zero = joint_interactions(torch.zeros(3, 2), nonrigid=torch.zeros(3, 2))
    assert bool((zero == 0).all())  # no peak: no non-rigid dependency
