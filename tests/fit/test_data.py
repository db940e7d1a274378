"""torchrig.fit.data: the fit's validated inputs, precomputed forms and initial weights."""

import pytest
import torch

from torchrig.deformers.skinned import LBSDeformer
from torchrig.fit.data import initial_weights, prepare_data
from torchrig.fit.quadratic import bone_gram, target_matrix, vertex_bone_correlation
from torchrig.rotations import axis_angle_to_quat, quat_identity
from torchrig.skeleton import Skeleton
from torchrig.skinned_mesh import SkinnedMesh
from torchrig.skinning import sparse_to_dense

D = torch.float64
CPU = torch.device("cpu")

pytestmark = pytest.mark.usefixtures("one_thread")


def _source(duplicate=False, weights=True):
    """A 3-joint chain along x, a 2 x 8 grid of vertices (optionally with the first 3 vertices duplicated)."""
    sk = Skeleton(["a", "b", "c"], torch.tensor([-1, 0, 1]), torch.tensor([[0.0, 0, 0], [1, 0, 0], [1, 0, 0]], dtype=D),
                  quat_identity(3, dtype=D))  # fmt: skip
    x = torch.linspace(0, 2, 8, dtype=D)
    v = torch.cat([torch.stack([x, torch.full_like(x, y), torch.zeros_like(x)], 1) for y in (-0.1, 0.1)])
    faces = torch.tensor([[i, i + 1, i + 8] for i in range(7)] + [[i + 1, i + 9, i + 8] for i in range(7)])
    if duplicate:
        v = torch.cat([v, v[:3]])
    d = (v[:, :1] - torch.tensor([[0.0, 1.0, 2.0]], dtype=D)).abs()
    w = (1 - d).clamp(min=0)
    w = w / w.sum(1, keepdim=True)
    idx = torch.arange(3).expand(len(v), 3).contiguous()
    mesh = SkinnedMesh(skeleton=sk, bind_vertices=v, faces=faces, weight_indices=idx if weights else None,
                       weight_values=w if weights else None)  # fmt: skip
    return LBSDeformer(mesh) if weights else mesh, w


def _poses(Q=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    return axis_angle_to_quat(torch.randn(Q, 3, 3, generator=g, dtype=D), torch.rand(Q, 3, generator=g, dtype=D))


def test_prepare_data_precomputes_the_joint_forms():
    src, _ = _source()
    P = _poses()
    Y = src.deform(P)
    d = prepare_data(src, P, Y, None, None, device=CPU, dtype=D)
    assert (d.Q, d.V, d.J) == (5, 16, 3)
    torch.testing.assert_close(d.Y, target_matrix(Y))
    torch.testing.assert_close(d.c, (target_matrix(Y) ** 2).sum(1))
    torch.testing.assert_close(d.M, src.skin_transforms(P))
    torch.testing.assert_close(d.S_joints, bone_gram(d.M))
    torch.testing.assert_close(d.T_joints, vertex_bone_correlation(d.Y, d.M))
    assert d.diag == pytest.approx(float(torch.linalg.norm(torch.tensor([2.0, 0.2, 0.0]))))
    assert d.norm == pytest.approx(5 * 16 * d.diag**2)
    assert d.edges.shape[1] == 2 and int(d.edges.max()) < 16
    assert torch.equal(d.vh[:, 3], torch.ones(16, dtype=D))
    assert d.dependency is None and d.lock is None
    assert d.poses.dtype == D and d.v.dtype == D and d.rig_v.shape == (16, 3)


def test_coincident_vertices_with_equal_targets_are_welded():
    src, _ = _source(duplicate=True)
    P = _poses()
    Y = src.deform(P)
    lock = torch.zeros(19, dtype=torch.bool)
    dep = torch.rand(19, 3, dtype=D)
    d = prepare_data(src, P, Y, dep, lock, device=CPU, dtype=D)
    assert d.V == 16 and d.rig_v.shape == (19, 3) and d.faces.max() < 16
    assert d.dependency.shape == (16, 3) and d.lock.shape == (16,)
    assert d.source_weights[0].shape == (16, 3)
    apart = prepare_data(src, P, Y, None, None, device=CPU, dtype=D, welding=False)
    assert apart.V == 19


def test_bad_dependency_and_lock_shapes_are_refused():
    src, _ = _source()
    P = _poses(2)
    Y = src.deform(P)
    with pytest.raises(ValueError, match=r"dependency must be \(16, 3\), got \(16, 2\)"):
        prepare_data(src, P, Y, torch.zeros(16, 2), None, device=CPU, dtype=D)
    with pytest.raises(ValueError, match=r"lock must be \(16,\), got \(15,\)"):
        prepare_data(src, P, Y, None, torch.zeros(15, dtype=torch.bool), device=CPU, dtype=D)
    with pytest.raises(ValueError, match="SSDSFitter.fit: "):
        prepare_data(src, P, Y[:, :4], None, None, device=CPU, dtype=D)


def test_initial_weights_by_mode():
    src, w_src = _source()
    P = _poses(3)
    Y = src.deform(P)
    dep = torch.zeros(16, 3, dtype=D)
    dep[:8, 1] = 2.0  # half the rows depend on joint b; the other half have no dependency
    d = prepare_data(src, P, Y, dep, None, device=CPU, dtype=D)
    w, prior = initial_weights(d, "source")
    torch.testing.assert_close(w, w_src)
    w_auto, _ = initial_weights(d)  # auto: the source's weights first
    torch.testing.assert_close(w_auto, w_src)
    w_prox, prior_prox = initial_weights(d, "proximity")
    torch.testing.assert_close(w_prox.sum(1), torch.ones(16, dtype=D))
    assert bool((w_prox >= 0).all())
    torch.testing.assert_close(prior_prox, w_prox * (1 + 1e-3))  # prior = w + 1e-3 proximity
    torch.testing.assert_close(prior - w, 1e-3 * w_prox)
    w_dep, _ = initial_weights(d, "dependency")
    torch.testing.assert_close(w_dep[:8], torch.tensor([0.0, 1.0, 0.0], dtype=D).expand(8, 3))
    torch.testing.assert_close(w_dep[8:], w_prox[8:])  # rows without dependency: proximity
    # proximity puts the most weight on the nearest bone
    assert int(w_prox[0].argmax()) == 0
    with pytest.raises(ValueError, match="init_weights must be 'auto'"):
        initial_weights(d, "random")


def test_initial_weights_name_what_is_missing():
    src, _ = _source()
    P = _poses(2)
    d = prepare_data(src, P, src.deform(P), None, None, device=CPU, dtype=D)
    with pytest.raises(ValueError, match="no dependency matrix was given"):
        initial_weights(d, "dependency")
    d.source_weights = None
    with pytest.raises(ValueError, match="the source rig has no skin weights"):
        initial_weights(d, "source")
    w, _ = initial_weights(d)  # auto without source weights or dependency: proximity
    torch.testing.assert_close(w, initial_weights(d, "proximity")[0])
    fresh = prepare_data(src, P, src.deform(P), None, None, device=CPU, dtype=D)
    assert torch.equal(sparse_to_dense(*fresh.source_weights, 3), src.mesh.weight_values)
