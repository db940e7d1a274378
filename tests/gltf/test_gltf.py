"""torchrig.gltf, the torch-free glTF layer: GLB chunks, the writer's buffer read back by the reader, tables, nodes."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pygltflib
import pytest

from torchrig.gltf.components import FLOAT, UBYTE, UINT, USHORT, component_name, component_type_of
from torchrig.gltf.nodes import node_levels, node_local, node_parents, quat_to_matrix_np, trs_np
from torchrig.gltf.reader import GltfError, GltfFile, split_glb
from torchrig.gltf.writer import BufferBuilder, glb_bytes

ASSETS = Path(__file__).parents[1] / "assets"


def test_component_tables():
    assert [component_type_of(t) for t in (np.uint8, np.uint16, np.uint32, np.float32)] == [UBYTE, USHORT, UINT, FLOAT]
    assert component_name(USHORT) == "UNSIGNED_SHORT" and component_name(7) == "7"
    with pytest.raises(ValueError, match="float64"):
        component_type_of(np.float64)


def _write_glb(path: Path, arrays: list[tuple[np.ndarray, str]], nodes: list[dict] | None = None) -> list[int]:
    b = BufferBuilder()
    indices = [b.accessor(a, t, minmax=True) for a, t in arrays]
    doc = pygltflib.GLTF2(asset=pygltflib.Asset(version="2.0"), accessors=b.accessors, bufferViews=b.views,
                          buffers=[b.buffer()], nodes=[pygltflib.Node(**n) for n in nodes or []])  # fmt: skip
    path.write_bytes(glb_bytes(doc.gltf_to_json().encode(), bytes(b.blob)))
    return indices


def test_writer_round_trips_through_the_reader_aligned(tmp_path):
    rng = np.random.default_rng(0)
    arrays = [
        (rng.normal(size=(5, 3)).astype(np.float32), "VEC3"),
        (np.arange(7, dtype=np.uint8), "SCALAR"),  # 7 bytes: the next view must be re-aligned
        (rng.integers(0, 60000, size=(3, 4)).astype(np.uint16), "VEC4"),
        (rng.normal(size=(2, 16)).astype(np.float32), "MAT4"),
    ]
    idx = _write_glb(tmp_path / "a.glb", arrays)
    f = GltfFile(tmp_path / "a.glb")
    assert f.is_glb and all(v.byteOffset % 4 == 0 for v in f.doc.bufferViews)
    for i, (a, t) in zip(idx, arrays, strict=True):
        got = f.accessor(i, f"accessor {i}", {t}, {component_type_of(a.dtype)})
        np.testing.assert_array_equal(got, a.reshape(a.shape[0], -1))
    assert f.doc.accessors[0].min == [float(x) for x in arrays[0][0].min(0)]
    with pytest.raises(GltfError, match=r"accessor 1 \(accessor 1\): type 'SCALAR', expected VEC3"):
        f.accessor(1, "accessor 1", {"VEC3"}, {UBYTE})
    with pytest.raises(GltfError, match=r"count 7, expected 8"):
        f.accessor(1, "accessor 1", {"SCALAR"}, {UBYTE}, count=8)


def test_split_glb_refuses_broken_containers(tmp_path):
    data = (ASSETS / "RiggedSimple.glb").read_bytes()
    text, binary = split_glb(data)
    assert json.loads(text)["asset"]["version"] == "2.0" and binary is not None
    assert split_glb(glb_bytes(text, binary)) == (text + b" " * (-len(text) % 4), binary)
    cases = {
        data[:10]: "truncated GLB: 10 bytes",
        b"glTF" + struct.pack("<II", 1, 12): "version 1",
        data[:-8]: f"GLB header says {len(data)} bytes but the file has {len(data) - 8}",
        data[:8]
        + struct.pack("<I", 20)
        + struct.pack("<II", 100, 0x4E4F534A): "chunk 0 of 100 bytes runs past the end",
        b"glTF" + struct.pack("<III", 2, 20, 0) + b"BIN\0": "the first GLB chunk is not JSON",
    }
    for bad, message in cases.items():
        with pytest.raises(GltfError, match=message):
            split_glb(bad)


def test_reader_error_class_is_the_callers():
    from torchrig.rig_glb import RigFileError

    with pytest.raises(RigFileError, match="no such file"):
        GltfFile(ASSETS / "missing.glb", error=RigFileError)


def test_nodes_parents_levels_locals(tmp_path):
    nodes = [
        {"children": [1, 2], "translation": [1.0, 0, 0]},
        {"children": [3], "rotation": [0, 0, 0.7071067811865476, 0.7071067811865476]},
        {"scale": [2.0, 2.0, 2.0]},
        {"matrix": [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 5, 6, 7, 1]},
    ]
    _write_glb(tmp_path / "n.glb", [(np.zeros((1, 3), np.float32), "VEC3")], nodes)
    f = GltfFile(tmp_path / "n.glb")
    parent = node_parents(f)
    assert parent == [-1, 0, 0, 1]
    levels, depth = node_levels(f, parent)
    assert [x.tolist() for x in levels] == [[0], [1, 2], [3]] and depth.tolist() == [0, 1, 1, 2]
    np.testing.assert_allclose(node_local(f, 3)[:3, 3], [5, 6, 7])  # column-major matrix
    np.testing.assert_allclose(node_local(f, 1)[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(trs_np(np.ones(3), np.array([0, 0, 0, 2.0]), 3 * np.ones(3)),
                               [[3, 0, 0, 1], [0, 3, 0, 1], [0, 0, 3, 1], [0, 0, 0, 1]])  # fmt: skip
    q = np.random.default_rng(1).normal(size=(5, 4))
    r = quat_to_matrix_np(q)
    np.testing.assert_allclose(r @ r.transpose(0, 2, 1), np.broadcast_to(np.eye(3), (5, 3, 3)), atol=1e-12)
    nodes[3]["children"] = [0]  # a cycle
    _write_glb(tmp_path / "c.glb", [(np.zeros((1, 3), np.float32), "VEC3")], nodes)
    with pytest.raises(GltfError, match="several parents|cycle"):
        node_parents(GltfFile(tmp_path / "c.glb"))
