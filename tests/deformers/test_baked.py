"""BakedDeformer: replays stored poses, refuses new ones, sparse weights from dense."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from torchrig import rotations as R
from torchrig.deformers import BakedDeformer, Deformer, NotEvaluableError
from torchrig.deformers.baked import sparse_from_dense
from torchrig.rotations import random_quat
from torchrig.skeleton import Skeleton
from torchrig.skinned_mesh import SkinnedMesh, SkinnedMeshError


def skeleton(J: int = 3, dtype=torch.float64) -> Skeleton:
    return Skeleton(
        names=[f"j{i}" for i in range(J)],
        parents=torch.arange(J) - 1,
        rest_translations=torch.tensor([[0.0, 1.0, 0.0]] * J, dtype=dtype),
        rest_rotations=torch.tensor([[0.0, 0.0, 0.0, 1.0]] * J, dtype=dtype),
    )


def baked(Q: int = 5, V: int = 6, J: int = 3, dtype=torch.float64, **kw) -> BakedDeformer:
    g = torch.Generator().manual_seed(0)
    rest = torch.randn(V, 3, generator=g, dtype=dtype)
    faces = torch.tensor([[0, 1, 2], [0, 2, V - 1]])
    poses = random_quat(Q, J, generator=g, dtype=dtype)
    verts = torch.randn(Q, V, 3, generator=g, dtype=dtype)
    mesh = SkinnedMesh(skeleton=skeleton(J, dtype), bind_vertices=rest, faces=faces)
    return BakedDeformer(mesh, poses=poses, vertices=verts, name="toy", **kw)


def test_replays_stored_poses_any_order_and_sign():
    d = baked()
    assert isinstance(d, Deformer) and d.evaluable is False
    order = torch.tensor([3, 0, 0, 4])
    q = d.poses[order].clone()
    q[1, 2] = -q[1, 2]  # q and -q are the same rotation
    q[2] = q[2] * 3.0  # not unit: same rotation
    q[3, 0, 0] += 3e-6  # within the 1e-5 tolerance
    torch.testing.assert_close(d.deform(q), d.vertices[order])
    torch.testing.assert_close(d(q), d.vertices[order])
    assert d.match_poses(q).tolist() == order.tolist()


def test_new_poses_raise_not_evaluable_naming_the_count():
    d = baked()
    q = d.poses[:4].clone()
    q[1, 1, 0] += 1e-3  # one joint off by 1e-3: no match
    q[3] = random_quat(3, generator=torch.Generator().manual_seed(9), dtype=torch.float64)
    with pytest.raises(NotEvaluableError, match=r"toy: 2 of 4 poses match none of the 5 stored poses"):
        d.deform(q)
    assert d.match_poses(q).tolist() == [0, -1, 2, -1]


def test_float32_and_many_poses_in_blocks():
    d = baked(Q=3000, V=3, J=2, dtype=torch.float32)
    idx = torch.randperm(3000, generator=torch.Generator().manual_seed(1))[:1500]
    q64 = d.poses[idx].double()  # a float64 copy of float32 poses still matches
    torch.testing.assert_close(d.deform(q64), d.vertices[idx])


def test_rest_is_bind_and_inverse_bind_default():
    d = baked()
    torch.testing.assert_close(d.rest_vertices(), d.bind_vertices)
    torch.testing.assert_close(
        d.inverse_bind @ d.skeleton.rest_globals(), torch.eye(4, dtype=torch.float64).expand(3, 4, 4)
    )
    d32 = d.to(torch.float32)
    assert d32.poses.dtype == torch.float32 and d32.vertices.dtype == torch.float32
    torch.testing.assert_close(d32.deform(d32.poses[:2]), d32.vertices[:2])


def test_shape_errors():
    sk = skeleton()
    mesh = SkinnedMesh(skeleton=sk, bind_vertices=torch.zeros(6, 3, dtype=torch.float64), faces=[[0, 1, 2]])
    q = random_quat(2, 3, dtype=torch.float64)
    with pytest.raises(SkinnedMeshError, match=r"BakedDeformer: poses: expected shape \(Q, 3, 4\), got \(2, 2, 4\)"):
        BakedDeformer(mesh, poses=torch.zeros(2, 2, 4), vertices=torch.zeros(2, 6, 3))
    with pytest.raises(ValueError, match=r"vertices: expected shape \(2, 6, 3\), got \(2, 5, 3\)"):
        BakedDeformer(mesh, poses=q, vertices=torch.zeros(2, 5, 3))
    with pytest.raises(ValueError, match="vertices: contain non-finite values"):
        BakedDeformer(mesh, poses=q, vertices=torch.full((2, 6, 3), float("nan")))
    # bind must be rest: another bind pose is refused, naming the difference
    moved = replace(mesh, mesh_transform=R.trs_to_matrix(torch.tensor([0.0, 0.5, 0.0]), R.quat_identity()))
    with pytest.raises(SkinnedMeshError, match=r"bind pose must be its rest pose .* differs by 0.5"):
        BakedDeformer(moved, poses=q, vertices=torch.zeros(2, 6, 3))
    with pytest.raises(ValueError, match=r"expected shape \(\.\.\., 3, 4\)"):
        baked().deform(torch.zeros(1, 2, 4))


def test_sparse_from_dense_keeps_nonzeros_up_to_8():
    dense = torch.zeros(3, 12, dtype=torch.float64)
    dense[0, [1, 5]] = torch.tensor([1.0, 3.0], dtype=torch.float64)
    dense[1, 2] = 2.0
    dense[2] = torch.arange(1.0, 13.0)  # 12 non-zeros: keep the 8 largest
    idx, w = sparse_from_dense(dense)
    assert idx.shape == (3, 8)
    recon = torch.zeros_like(dense).scatter_add(1, idx, w)
    expected0 = torch.zeros(12, dtype=torch.float64)
    expected0[[1, 5]] = torch.tensor([0.25, 0.75], dtype=torch.float64)
    torch.testing.assert_close(recon[0], expected0)
    assert recon[1, 2] == 1.0
    kept = torch.arange(5.0, 13.0, dtype=torch.float64)
    torch.testing.assert_close(recon[2, 4:], kept / kept.sum())
    idx, w = sparse_from_dense(dense[:2])
    assert idx.shape == (2, 2)  # K = the largest non-zero count
