"""Baked-samples .npz: round trip, validation errors, quaternion renormalisation."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from rig_factory import minimal

from torchrig.deformers import BakedDeformer, NotEvaluableError
from torchrig.io import NpzError, load_baked, load_gltf, save_baked
from torchrig.skinning import lbs

ASSETS = Path(__file__).parents[1] / "assets"


def test_round_trip_from_gltf(tmp_path):
    src = load_gltf(ASSETS / "RiggedSimple.glb", dtype=torch.float64)
    poses = src.animations["animation_0"][::10]
    path = save_baked(tmp_path / "rigged.npz", src, poses)
    assert path.exists() and not list(tmp_path.glob(".*tmp*"))  # temp file renamed away
    baked = load_baked(path, dtype=torch.float64)
    assert isinstance(baked, BakedDeformer) and not baked.evaluable
    assert baked.name == "rigged_baked" and baked.source_info == {"path": str(path), "kind": "baked"}
    assert baked.skeleton.names == src.skeleton.names
    assert baked.skeleton.parents.tolist() == src.skeleton.parents.tolist()
    torch.testing.assert_close(baked.rest_vertices(), src.rest_vertices())
    torch.testing.assert_close(baked.deform(poses), src.deform(poses))
    torch.testing.assert_close(baked.faces, src.faces)
    # weights stored dense, read back sparse (<= 2 influences in this asset)
    assert baked.weight_indices.shape == (160, 2)
    # the root transform is saved in the mesh's space, so the baked skeleton's skinning matrices mean the
    # same: LBS of the rest mesh reproduces the source (its bind differs from rest by one common rotation)
    m = baked.skin_transforms(poses)
    torch.testing.assert_close(
        lbs(baked.rest_vertices(), m, baked.weight_indices, baked.weight_values), src.deform(poses), atol=1e-5, rtol=0
    )
    with pytest.raises(NotEvaluableError, match="1 of 1 poses"):
        baked.deform(torch.tensor([[[0.0, 0.6, 0.0, 0.8]] * 2], dtype=torch.float64))


def test_round_trip_float32_and_baked_to_baked(tmp_path):
    src = load_gltf(ASSETS / "SimpleSkin.gltf")
    poses = src.animations["animation_0"][::20]
    baked = load_baked(save_baked(tmp_path / "a.npz", src, poses))
    assert baked.bind_vertices.dtype == torch.float32
    torch.testing.assert_close(baked.deform(poses), src.deform(poses))
    again = load_baked(save_baked(tmp_path / "b.npz", baked, poses, compress=True))
    torch.testing.assert_close(again.vertices, baked.vertices)
    torch.testing.assert_close(again.skeleton.root_transform, baked.skeleton.root_transform)


def write(tmp_path: Path, arrays: dict) -> Path:
    path = tmp_path / "baked.npz"
    np.savez(path, **arrays)
    return path


def test_minimal_file_loads_and_weights_become_sparse(tmp_path):
    a = minimal()
    a["weights"] = np.array([[1.0, 0.0], [0.5, 0.5], [0.0, 2.0], [0.25, 0.75]])
    d = load_baked(write(tmp_path, a), dtype=torch.float64)
    assert d.num_poses == 3 and d.weight_indices.shape == (4, 2)
    dense = torch.zeros(4, 2, dtype=torch.float64).scatter_add(1, d.weight_indices, d.weight_values)
    torch.testing.assert_close(dense, torch.tensor(a["weights"] / a["weights"].sum(1, keepdims=True)))
    torch.testing.assert_close(d.deform(torch.tensor(a["poses"])), torch.tensor(a["vertices"]))
    torch.testing.assert_close(d.skeleton.rest_scales, torch.ones(2, 3, dtype=torch.float64))


def _drop(key):
    return lambda a: a.pop(key)


def _set(key, value):
    def f(a):
        a[key] = value(a) if callable(value) else value

    return f


def _nan(key):
    def f(a):
        a[key] = a[key].astype(np.float64)
        a[key].flat[1] = np.nan

    return f


BAD = [
    ("missing", _drop("vertices"), r"missing required keys \['vertices'\]"),
    (
        "vertices shape",
        _set("vertices", np.zeros((3, 4, 2))),
        r"vertices: expected shape \(Q=3, V=4, 3\), got \(3, 4, 2\)",
    ),
    ("pose count", _set("vertices", np.zeros((2, 4, 3))), r"vertices: expected shape \(Q=3, V=4, 3\), got \(2, 4, 3\)"),
    ("poses joints", _set("poses", np.tile([0, 0, 0, 1.0], (3, 3, 1))), r"poses: expected shape \(Q, J=2, 4\)"),
    ("translations", _set("rest_translations", np.zeros((3, 3))), r"rest_translations: expected shape \(J=2, 3\)"),
    ("nan vertices", _nan("vertices"), r"vertices: non-finite value at index \(0, 0, 1\)"),
    ("nan rest", _nan("rest_vertices"), "rest_vertices: non-finite"),
    (
        "zero quaternion",
        _set("rest_rotations", np.array([[0, 0, 0, 1.0], [0, 0, 0, 0]])),
        r"rest_rotations: zero quaternion at index \(1,\)",
    ),
    (
        "zero pose",
        _set("poses", lambda a: a["poses"] * np.array([1, 0, 1])[:, None, None]),
        r"poses: zero quaternion at index \(1, 0\)",
    ),
    ("unordered", _set("parents", np.array([1, -1])), r"not in topological order: parents\[0\] = 1"),
    ("cycle", _set("parents", np.array([1, 0])), "cycle in the joint hierarchy: a -> b"),
    ("self parent", _set("parents", np.array([-1, 1])), "cycle in the joint hierarchy: b"),
    ("parent range", _set("parents", np.array([-1, 5])), r"parents\[1\] = 5 is out of range"),
    ("float parents", _set("parents", np.array([-1.0, 0.0])), "parents: expected a integer array"),
    (
        "duplicate names",
        _set("joint_names", np.array(["a", "a"])),
        r"joint_names: names must be unique, duplicated: \['a'\]",
    ),
    (
        "object names",
        _set("joint_names", np.array(["a", "b"], dtype=object)),
        "joint_names: cannot load without pickle",
    ),
    ("faces range", _set("faces", np.array([[0, 1, 9]])), r"faces: vertex indices must lie in \[0, 4\)"),
    (
        "negative weights",
        _set("weights", np.array([[1, 0], [1, -1], [1, 0], [1, 0.0]])),
        r"weights: negative weight at index \(1, 1\)",
    ),
    ("weights shape", _set("weights", np.ones((4, 3))), r"weights: expected shape \(V=4, J=2\)"),
    ("root", _set("root_transform", np.ones((4, 4))), "root_transform: last row must be"),
    # issue 9: these gave tracebacks (or a rig that could not be evaluated) instead of a clear error
    (
        "zero rest scale",
        _set("rest_scales", np.array([[1.0, 1.0, 1.0], [1.0, 0.0, 1.0]])),
        r"rest_scales: zero scale at index \(1, 1\)",
    ),
    (
        "singular root",
        _set("root_transform", np.diag([1.0, 0.0, 1.0, 1.0])),
        r"root_transform: singular matrix \(det 0\)",
    ),
    (
        "no vertices",
        lambda a: a.update(rest_vertices=np.zeros((0, 3)), vertices=np.zeros((3, 0, 3)), faces=np.zeros((0, 3), int)),
        r"rest_vertices: expected at least one vertex, got shape \(0, 3\)",
    ),
    (
        "no poses",
        lambda a: a.update(poses=np.zeros((0, 2, 4)), vertices=np.zeros((0, 4, 3))),
        r"poses: expected at least one pose",
    ),
    (
        "no joints",
        lambda a: a.update(
            joint_names=np.array([], dtype=str),
            parents=np.zeros(0, int),
            rest_translations=np.zeros((0, 3)),
            rest_rotations=np.zeros((0, 4)),
            poses=np.zeros((3, 0, 4)),
        ),
        r"joint_names: expected at least one joint",
    ),
]


@pytest.mark.parametrize("name,mutate,message", BAD, ids=[b[0] for b in BAD])
def test_validation_errors(tmp_path, name, mutate, message):
    a = minimal()
    mutate(a)
    path = tmp_path / "baked.npz"
    np.savez(path, **a)
    with pytest.raises(NpzError, match=message) as info:
        load_baked(path)
    assert str(path) in str(info.value)


def test_unreadable_files(tmp_path):
    with pytest.raises(NpzError, match="no such file"):
        load_baked(tmp_path / "nope.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(NpzError, match="cannot read as .npz"):
        load_baked(tmp_path / "junk.npz")
    np.save(tmp_path / "single.npy", np.zeros(3))
    with pytest.raises(NpzError, match="single array"):
        load_baked(tmp_path / "single.npy")


def test_quaternion_renormalisation_warns(tmp_path):
    a = minimal()
    a["poses"] = a["poses"] * 1.01
    with pytest.warns(UserWarning, match=r"poses: quaternions up to 0.01 away from unit length; renormalised"):
        d = load_baked(write(tmp_path, a), dtype=torch.float64)
    torch.testing.assert_close(torch.linalg.norm(d.poses, dim=-1), torch.ones(3, 2, dtype=torch.float64))
    a = minimal()
    a["rest_rotations"] = a["rest_rotations"] * (1 + 5e-4)  # within 1e-3: silent, still normalised
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        d = load_baked(write(tmp_path, a), dtype=torch.float64)
    torch.testing.assert_close(d.skeleton.rest_rotations, torch.tensor([[0, 0, 0, 1.0]] * 2, dtype=torch.float64))


def test_unknown_keys_warn(tmp_path):
    a = minimal()
    a["rest_scale"] = np.ones((2, 3))  # a typo of rest_scales
    with pytest.warns(UserWarning, match=r"unknown keys \['rest_scale'\]"):
        load_baked(write(tmp_path, a))


def test_save_baked_checks_poses(tmp_path):
    src = load_gltf(ASSETS / "SimpleSkin.gltf")
    with pytest.raises(ValueError, match=r"poses: expected shape \(\.\.\., 2, 4\)"):
        save_baked(tmp_path / "x.npz", src, torch.zeros(3, 5, 4))
    assert not list(tmp_path.iterdir())
