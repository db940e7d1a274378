"""Tests of DeltaMushDeformer (Mancewicz et al. 2014): LBS, umbrella smoothing, rest-pose deltas."""

from __future__ import annotations

import copy
import math
from dataclasses import replace

import numpy as np
import pytest
import torch
import trimesh
from trimesh.intersections import mesh_plane

from torchrig import rotations as R
from torchrig.deformers import DeltaMushDeformer, LBSDeformer
from torchrig.deformers.delta_mush import mesh_edges, smoothing_step_operator, umbrella_smooth, vertex_frames
from torchrig.demo_meshes import segment_weights, tube
from torchrig.skeleton import Skeleton
from torchrig.skinned_mesh import SkinnedMesh

Z = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
RADIUS = 0.2


def _cylinder(dtype=torch.float64, sections: int = 24, rings: int = 61):
    """A closed tube along +x (length 2, radius 0.2), joints at x = 0 and 1, smooth weights."""
    x = np.linspace(0.0, 2.0, rings)
    v, f = tube(np.stack([x, 0 * x, 0 * x], 1), RADIUS, sections=sections, caps=4)
    starts = np.array([[0.0, 0, 0], [1, 0, 0]])
    idx, val = segment_weights(v, starts, starts + np.array([1.0, 0, 0]), sigma=0.06)
    sk = Skeleton(["a", "b"], [-1, 0], torch.tensor([[0.0, 0, 0], [1, 0, 0]]), R.quat_identity(2)).to(dtype)
    return SkinnedMesh(skeleton=sk, bind_vertices=v, faces=f, weight_indices=idx, weight_values=val)


def _bend(sk: Skeleton, degrees: float) -> torch.Tensor:
    pose = sk.rest_pose(1)
    pose[0, 1] = R.axis_angle_to_quat(Z.to(sk.dtype), torch.tensor(math.radians(degrees), dtype=sk.dtype))
    return pose


def _section_area(vertices: np.ndarray, faces: np.ndarray, origin: np.ndarray, normal: np.ndarray) -> float:
    """Area of the closed mesh's cross-section by a plane, near ``origin`` (oriented segment loop)."""
    m = trimesh.Trimesh(vertices, faces, process=False)
    segs, fid = mesh_plane(m, normal, origin, return_faces=True)
    keep = np.linalg.norm(segs.mean(1) - origin, axis=1) < 3 * RADIUS
    segs, fn = segs[keep], m.face_normals[fid[keep]]
    d = segs[:, 1] - segs[:, 0]
    flip = np.einsum("ij,j->i", np.cross(fn, d), normal) < 0  # orient every segment the same way round
    a = np.where(flip[:, None], segs[:, 1], segs[:, 0]) - origin
    b = np.where(flip[:, None], segs[:, 0], segs[:, 1]) - origin
    return abs(0.5 * float(np.einsum("ij,j->i", np.cross(a, b), normal).sum()))


def _max_dihedral_near_joint(vertices: np.ndarray, faces: np.ndarray, rest: np.ndarray) -> float:
    m = trimesh.Trimesh(vertices, faces, process=False)
    near = np.abs(rest[m.face_adjacency_edges[:, 0], 0] - 1.0) < 0.3
    return float(np.degrees(m.face_adjacency_angles[near].max()))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_rest_pose_reproduces_the_rest_mesh(dtype):
    mesh = _cylinder(dtype, sections=16, rings=31)
    d = DeltaMushDeformer(mesh)
    v = mesh.bind_vertices
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(d.rest_vertices(), v, atol=tol, rtol=0)
    torch.testing.assert_close(d.deform(d.skeleton.rest_pose(3)), v.expand(3, -1, -1), atol=tol, rtol=0)
    # the smoothing really does something at rest (the deltas carry the detail)
    assert float(d.deltas.norm(dim=-1).max()) > 0.01
    # a bind pose that differs from the rest pose: the rest mesh is what LBS gives at rest
    sk = mesh.skeleton
    bind = R.trs_to_matrix(torch.tensor([0.2, 0.0, -0.1]), R.axis_angle_to_quat(Z.float(), torch.tensor(0.6))).to(dtype)
    ibm = torch.linalg.inv(bind @ sk.rest_globals())
    bound = replace(mesh, inverse_bind=ibm)
    d2, lbs = DeltaMushDeformer(bound), LBSDeformer(bound)
    torch.testing.assert_close(d2.rest_vertices(), lbs.rest_vertices(), atol=tol, rtol=0)


def test_differs_from_lbs_at_a_bend_and_reduces_the_collapse():
    mesh = _cylinder()
    dm, lbs = DeltaMushDeformer(mesh), LBSDeformer(mesh)
    pose = _bend(mesh.skeleton, 90.0)
    a, b = lbs.deform(pose)[0].numpy(), dm.deform(pose)[0].numpy()
    f, rest = mesh.faces.numpy(), mesh.bind_vertices.numpy()
    assert float(np.linalg.norm(a - b, axis=1).max()) > 0.01
    # the cross-section in the bisecting plane of the 90-degree bend: pi r^2 at rest, LBS pinches it
    # to ~0.7 pi r^2 (the joint ring's radius in the bend plane shrinks by cos 45 deg)
    origin, normal = np.array([1.0, 0.0, 0.0]), np.array([1.0, 1.0, 0.0]) / math.sqrt(2)
    full = math.pi * RADIUS**2
    area_lbs = _section_area(a, f, origin, normal) / full
    area_dm = _section_area(b, f, origin, normal) / full
    assert 0.65 < area_lbs < 0.75
    assert area_dm > area_lbs + 0.02
    # ... and it stays a clean surface: no fold at the inside of the bend (smoother than LBS)
    assert _max_dihedral_near_joint(b, f, rest) <= _max_dihedral_near_joint(a, f, rest)


def test_zero_iterations_is_plain_lbs_and_batching():
    mesh = _cylinder(sections=12, rings=21)
    d0, lbs = DeltaMushDeformer(mesh, iterations=0), LBSDeformer(mesh)
    pose = R.random_quat(4, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    torch.testing.assert_close(d0.deform(pose), lbs.deform(pose), atol=1e-12, rtol=0)
    d = DeltaMushDeformer(mesh, iterations=3, step=0.7)
    assert d.iterations == 3 and d.step == 0.7
    batch = d.deform(pose)
    for i in range(4):
        torch.testing.assert_close(batch[i], d.deform(pose[i : i + 1])[0], atol=1e-12, rtol=0)


def test_gradients_and_float32():
    mesh = _cylinder(sections=12, rings=21)
    d = DeltaMushDeformer(mesh, iterations=4)
    pose = torch.cat(
        [_bend(mesh.skeleton, 60.0), R.random_quat(1, 2, generator=torch.Generator().manual_seed(1)).double()]
    )
    ref = d.deform(pose)
    out = copy.deepcopy(d).float().deform(pose.float())
    assert out.dtype == torch.float32
    torch.testing.assert_close(out.double(), ref, atol=1e-5, rtol=0)
    p = pose.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(d.deform(p).square().sum(), p)
    assert torch.isfinite(grad).all() and float(grad.abs().sum()) > 0


def test_graph_smoothing_and_frames():
    # a tetrahedron: every vertex neighbours the other three
    faces = torch.tensor([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    src, dst = mesh_edges(faces, 5)  # vertex 4 is isolated
    assert len(src) == 12 and set(zip(src.tolist(), dst.tolist(), strict=True)) == {
        (i, j) for i in range(4) for j in range(4) if i != j
    }
    x = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [5, 5, 5]], dtype=torch.float64)
    y = umbrella_smooth(x[None], src, dst, iterations=1, step=0.5)[0]
    torch.testing.assert_close(y[0], 0.5 * x[0] + 0.5 * x[1:4].mean(0))
    torch.testing.assert_close(y[4], x[4])  # isolated vertices stay
    many = umbrella_smooth(x, src, dst, iterations=60, step=0.5)
    torch.testing.assert_close(many[:4], x[:4].mean(0).expand(4, 3), atol=1e-9, rtol=0)  # shrinks to a point
    # frames are orthonormal and right-handed, the normal points outwards
    tet = x[:4] - x[:4].mean(0)
    fr = vertex_frames(tet, faces, torch.tensor([1, 2, 3, 1]))
    eye = torch.eye(3, dtype=torch.float64).expand(4, 3, 3)
    torch.testing.assert_close(fr.transpose(-1, -2) @ fr, eye)
    torch.testing.assert_close(torch.linalg.det(fr), torch.ones(4, dtype=torch.float64))
    assert bool(((fr[..., 2] * tet).sum(-1) > 0).all())


def test_sparse_smoothing_equals_the_edge_loop():
    # the deformer's smoothing (one CSR product per step) is the umbrella step of the edge lists, batched or not
    d = DeltaMushDeformer(_cylinder(sections=12, rings=21), iterations=7, step=0.6)
    x = d.bind_vertices + 0.05 * torch.randn(3, d.num_vertices, 3, generator=torch.Generator().manual_seed(0),
                                              dtype=torch.float64)  # fmt: skip
    welded = torch.zeros(3, d.weld_count.shape[0], 3, dtype=x.dtype).index_add(1, d.weld, x) / d.weld_count[:, None]
    ref = umbrella_smooth(welded, d.edge_src, d.edge_dst, 7, 0.6)
    torch.testing.assert_close(d.smooth(x), ref, atol=1e-12, rtol=0)
    torch.testing.assert_close(d.smooth(x[1]), ref[1], atol=1e-12, rtol=0)
    # the deformation (vertex-major frames, the face incidence as a sparse product) is the reference formula
    pose = R.random_quat(3, 2, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    s = d.smooth(d.blend(d.skin_transforms(pose)))
    frames = vertex_frames(s, d.welded_faces, d.neighbour)[:, d.weld]
    expected = s[:, d.weld] + (frames @ d.deltas[..., None])[..., 0]
    torch.testing.assert_close(d.deform(pose), expected, atol=1e-12, rtol=0)
    # an isolated vertex keeps its row of the identity; rows sum to one
    src, dst = mesh_edges(torch.tensor([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]), 5)
    crow, col, val = smoothing_step_operator(src, dst, 5, 0.5)
    B = torch.sparse_csr_tensor(crow, col, val, (5, 5)).to_dense()
    torch.testing.assert_close(B.sum(1), torch.ones(5, dtype=torch.float64))
    assert float(B[4, 4]) == 1.0 and float(B[0, 0]) == 0.5 and float(B[0, 1]) == pytest.approx(0.5 / 3)


def test_bad_options_are_refused():
    mesh = _cylinder(sections=8, rings=5)
    with pytest.raises(ValueError, match=r"step must lie in \(0, 1\]"):
        DeltaMushDeformer(mesh, step=1.5)
    with pytest.raises(ValueError, match="iterations must be an integer"):
        DeltaMushDeformer(mesh, iterations=-1)
    with pytest.raises(ValueError, match="required"):
        DeltaMushDeformer(mesh.with_weights(None, None))
