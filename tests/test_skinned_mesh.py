"""SkinnedMesh: the one value type of a skinned mesh, validated, frozen, moved by .to(); deformers take it whole."""

from __future__ import annotations

import dataclasses
import inspect
import pickle
from pathlib import Path

import pytest
import torch

from torchrig import deformers
from torchrig import rotations as R
from torchrig.deformers import DQSDeformer, LBSDeformer
from torchrig.errors import TorchrigError
from torchrig.io.gltf import read_gltf
from torchrig.skeleton import Skeleton
from torchrig.skinned_mesh import MESH_FIELDS, SkinnedMesh, SkinnedMeshError

F64 = torch.float64
ASSET = Path(__file__).parent / "assets" / "RiggedSimple.glb"


def _skeleton(dtype=F64) -> Skeleton:
    t = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0]], dtype=dtype)
    bent = R.axis_angle_to_quat(torch.tensor([0.0, 0, 1], dtype=dtype), torch.tensor(0.3, dtype=dtype))
    rest = torch.stack([R.quat_identity(dtype=dtype), bent, R.quat_identity(dtype=dtype)])
    return Skeleton(["a", "b", "c"], [-1, 0, 1], t, rest)


def _fields(V: int = 5) -> dict:
    g = torch.Generator().manual_seed(0)
    w = torch.rand(V, 2, generator=g, dtype=F64)
    return dict(
        skeleton=_skeleton(),
        bind_vertices=torch.randn(V, 3, generator=g, dtype=torch.float32),  # converted to the skeleton's dtype
        faces=[[0, 1, 2], [2, 3, V - 1]],
        weight_indices=torch.tensor([[0, 1], [1, 2], [0, 2], [2, 1], [0, 1]])[:V],
        weight_values=w / w.sum(1, keepdim=True),
    )


def test_construction_converts_and_fills_the_defaults():
    m = SkinnedMesh(**_fields())
    assert m.bind_vertices.dtype == F64 and m.weight_values.dtype == F64 and m.dtype == F64
    assert m.faces.dtype == torch.long and m.faces.shape == (2, 3)
    assert (m.num_vertices, m.num_joints, m.num_faces, m.has_weights) == (5, 3, 2, True)
    # bind = rest by default: IBM = inv(rest globals), identity mesh transform
    torch.testing.assert_close(m.inverse_bind @ m.skeleton.rest_globals(), torch.eye(4, dtype=F64).expand(3, 4, 4))
    assert torch.equal(m.mesh_transform, torch.eye(4, dtype=F64)) and torch.equal(
        m.mesh_inverse, torch.eye(4, dtype=F64)
    )
    mesh = R.trs_to_matrix(torch.tensor([0.0, 2.0, 0.0], dtype=F64), R.quat_identity(dtype=F64))
    m2 = SkinnedMesh(**_fields(), mesh_transform=mesh)
    torch.testing.assert_close(m2.mesh_inverse @ mesh, torch.eye(4, dtype=F64))
    assert not SkinnedMesh(skeleton=_skeleton(), bind_vertices=torch.zeros(3, 3), faces=[[0, 1, 2]]).has_weights


@pytest.mark.parametrize(
    "change, message",
    [
        ({"bind_vertices": torch.zeros(5, 2)}, r"SkinnedMesh.bind_vertices: expected shape \(V, 3\), got \(5, 2\)"),
        ({"bind_vertices": torch.zeros(5)}, r"SkinnedMesh.bind_vertices: expected shape \(V, 3\), got \(5,\)"),
        ({"faces": [[0, 1, 2, 3]]}, r"SkinnedMesh.faces: expected shape \(F, 3\), got \(1, 4\)"),
        ({"faces": [[0, 1, 5]]}, r"SkinnedMesh.faces: vertex indices must lie in \[0, 5\), got range \[0, 5\]"),
        (
            {"inverse_bind": torch.zeros(2, 4, 4)},
            r"SkinnedMesh.inverse_bind: expected shape \(3, 4, 4\), got \(2, 4, 4\)",
        ),
        ({"mesh_transform": torch.eye(3)}, r"SkinnedMesh.mesh_transform: expected shape \(4, 4\), got \(3, 3\)"),
        ({"weight_values": None}, "weight_indices and weight_values must be given together"),
        ({"weight_values": torch.ones(5, 3)}, r"weight_values: .*shape \(V=5, K\), got \(5, 2\) and \(5, 3\)"),
        ({"weight_indices": torch.full((5, 2), 3)}, r"bone indices must lie in \[0, 3\), got range \[3, 3\]"),
        ({"bind_vertices": torch.full((5, 3), float("inf"))}, "bind_vertices: contains non-finite values"),
        ({"skeleton": "not a skeleton"}, "SkinnedMesh.skeleton: expected a Skeleton, got str"),
    ],
)
def test_bad_fields_name_the_field_and_the_expected_and_actual_value(change, message):
    with pytest.raises(SkinnedMeshError, match=message) as info:
        SkinnedMesh(**{**_fields(), **change})
    assert isinstance(info.value, TorchrigError) and isinstance(info.value, ValueError)


def test_frozen_copies_and_dtype_device_moves():
    m = SkinnedMesh(**_fields())
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.faces = torch.zeros(0, 3)  # type: ignore[misc]
    m32 = m.to(torch.float32)
    assert m.dtype == F64 and m32.dtype == torch.float32  # a copy: the original is unchanged
    for f in ("bind_vertices", "inverse_bind", "mesh_transform", "mesh_inverse", "weight_values"):
        assert getattr(m32, f).dtype == torch.float32 and torch.allclose(getattr(m32, f).double(), getattr(m, f))
    assert m32.faces.dtype == torch.long and m32.weight_indices.dtype == torch.long
    assert m32.skeleton.dtype == torch.float32 and m32.skeleton.names == m.skeleton.names
    assert m.to(device="cpu").device == torch.device("cpu") and m.to().dtype == F64
    # a move is not validated again (a meta tensor has no values to check) and keeps mesh_inverse as it was
    meta = m.to(device="meta")
    assert meta.bind_vertices.is_meta and meta.faces.is_meta and meta.mesh_inverse.is_meta
    with pytest.raises(SkinnedMeshError, match="floating dtype"):
        m.to(torch.int64)
    bare = m.with_weights(None, None)
    assert not bare.has_weights and bare.weight_values is None and m.has_weights
    with pytest.raises(SkinnedMeshError, match="bone indices"):
        m.with_weights(m.weight_indices + 5, m.weight_values)


def test_from_attributes_reads_a_gltf_source():
    src = read_gltf(ASSET, dtype=F64)
    m = SkinnedMesh.from_attributes(src)
    assert set(MESH_FIELDS) == {f.name for f in dataclasses.fields(SkinnedMesh) if f.init}
    for f in MESH_FIELDS[1:]:
        assert torch.equal(getattr(m, f), getattr(src, f)), f
    assert m.skeleton is src.skeleton


def test_check_samples():
    m = SkinnedMesh(**_fields())
    q = m.skeleton.rest_pose(4)
    m.check_samples(q, torch.zeros(4, 5, 3))
    m.check_samples(q)
    with pytest.raises(SkinnedMeshError, match=r"X: poses: expected shape \(Q, 3, 4\), got \(4, 2, 4\)"):
        m.check_samples(q[:, :2], where="X: ")
    with pytest.raises(SkinnedMeshError, match=r"vertices: expected shape \(4, 5, 3\), got \(4, 6, 3\)"):
        m.check_samples(q, torch.zeros(4, 6, 3))
    q[0, 0, 0] = float("nan")
    with pytest.raises(SkinnedMeshError, match="poses: contain non-finite values"):
        m.check_samples(q)


def test_deformers_take_the_mesh_whole_and_expose_its_fields():
    m = SkinnedMesh(**_fields())
    d = DQSDeformer(m, name="toy")
    assert d.mesh is m and d.name == "toy"
    for f in (*MESH_FIELDS, "mesh_inverse"):
        assert getattr(d, f) is getattr(m, f), f
    assert (d.num_vertices, d.num_joints) == (5, 3)
    with pytest.raises(AttributeError):
        d.bind_vertices = torch.zeros(5, 3)
    again = pickle.loads(pickle.dumps(d))  # a frozen mesh still pickles (and deep-copies) with its deformer
    assert torch.equal(again.deform(d.skeleton.rest_pose(2)), d.deform(d.skeleton.rest_pose(2)))
    d32 = d.to(torch.float32)  # nn.Module.to moves the mesh (skeleton included)
    assert d32.mesh.dtype == torch.float32 and d32.skeleton.dtype == torch.float32 and d32.faces.dtype == torch.long
    assert d32.deform(d32.skeleton.rest_pose(2)).dtype == torch.float32
    with pytest.raises(ValueError, match="LBSDeformer: skin weights are required"):
        LBSDeformer(m.with_weights(None, None))


def test_the_old_positional_signature_is_refused_with_a_way_out():
    f = _fields()
    with pytest.raises(TypeError, match=r"expected a SkinnedMesh as the first argument, got Skeleton.*SkinnedMesh\("):
        LBSDeformer(f["skeleton"])
    with pytest.raises(TypeError, match="positional"):
        LBSDeformer(f["skeleton"], f["bind_vertices"], f["faces"])
    with pytest.raises(TypeError, match="positional"):
        deformers.DeltaMushDeformer(SkinnedMesh(**f), 3)  # the deformer's own options are keyword-only


@pytest.mark.parametrize("name", [n for n in deformers.__all__ if n.endswith("Deformer") and n != "Deformer"])
def test_every_deformer_takes_a_mesh_then_keyword_only_options(name):
    params = list(inspect.signature(getattr(deformers, name)).parameters.values())
    assert params[0].name == "mesh" and params[0].kind == inspect.Parameter.POSITIONAL_OR_KEYWORD
    assert all(p.kind == inspect.Parameter.KEYWORD_ONLY for p in params[1:]), name
    assert "name" in [p.name for p in params]
