"""torchrig.gltf.reader: accessor decoding (strides, sparse, normalized, zero) and every check before it.

(GLB containers and buffer URIs are in tests/gltf/test_gltf.py and tests/io/test_io_gltf.py.)
"""

import base64
import json

import numpy as np
import pytest

from torchrig.gltf.components import BYTE, FLOAT, SHORT, UBYTE, UINT, USHORT
from torchrig.gltf.reader import MAX_ZERO_ACCESSOR, GltfError, GltfFile, attributes, get, is_int
from torchrig.rig_glb import RigFileError


def _uri(blob: bytes) -> str:
    return "data:application/octet-stream;base64," + base64.b64encode(blob).decode()


def _file(tmp_path, blob: bytes, views, accessors, name="a.gltf", **extra):
    doc = {"asset": {"version": "2.0"}, "buffers": [{"uri": _uri(blob), "byteLength": len(blob)}],
           "bufferViews": views, "accessors": accessors, **extra}  # fmt: skip
    path = tmp_path / name
    path.write_text(json.dumps(doc))
    return GltfFile(path)


def test_interleaved_views_are_read_with_their_stride(tmp_path):
    pos = np.arange(12, dtype="<f4").reshape(4, 3)
    uv = (np.arange(8, dtype="<u2").reshape(4, 2) * 1000).astype("<u2")
    rows = [pos[i].tobytes() + uv[i].tobytes() + b"\0" * 4 for i in range(4)]  # 12 + 4 + 4 padding = 20
    blob = b"".join(rows)
    f = _file(tmp_path, blob, [{"buffer": 0, "byteLength": len(blob), "byteStride": 20}], [
        {"bufferView": 0, "componentType": FLOAT, "count": 4, "type": "VEC3"},
        {"bufferView": 0, "byteOffset": 12, "componentType": USHORT, "count": 4, "type": "VEC2"},
        {"bufferView": 0, "byteOffset": 12, "componentType": USHORT, "count": 4, "type": "VEC2", "normalized": True},
    ])  # fmt: skip
    got = f.accessor(0, "POSITION", {"VEC3"}, {FLOAT})
    assert got.dtype == np.float64 and np.array_equal(got, pos)
    ints = f.accessor(1, "TEXCOORD_0", {"VEC2"}, {USHORT})
    assert ints.dtype == np.int64 and np.array_equal(ints, uv)
    np.testing.assert_allclose(f.accessor(2, "uv", {"VEC2"}, {USHORT}, normalize=True), uv / 65535.0)


def test_normalized_signed_components_clamp_at_minus_one(tmp_path):
    b = np.array([-128, -127, 0, 127], dtype="<i1").tobytes()
    s = np.array([-32768, 32767], dtype="<i2").tobytes()
    blob = b + s
    f = _file(tmp_path, blob, [{"buffer": 0, "byteLength": 4}, {"buffer": 0, "byteOffset": 4, "byteLength": 4}], [
        {"bufferView": 0, "componentType": BYTE, "count": 4, "type": "SCALAR"},
        {"bufferView": 1, "componentType": SHORT, "count": 2, "type": "SCALAR"},
    ])  # fmt: skip
    np.testing.assert_allclose(f.accessor(0, "w", {"SCALAR"}, {BYTE}, normalize=True)[:, 0], [-1, -1, 0, 1])
    np.testing.assert_allclose(f.accessor(1, "w", {"SCALAR"}, {SHORT}, normalize=True)[:, 0], [-1, 1])


def test_sparse_accessors_replace_the_listed_elements(tmp_path):
    base = np.zeros((5, 3), dtype="<f4")
    idx = np.array([1, 4], dtype="<u2")
    val = np.array([[1, 2, 3], [4, 5, 6]], dtype="<f4")
    blob = base.tobytes() + idx.tobytes() + val.tobytes()
    views = [{"buffer": 0, "byteLength": 60}, {"buffer": 0, "byteOffset": 60, "byteLength": 4},
             {"buffer": 0, "byteOffset": 64, "byteLength": 24}]  # fmt: skip
    sparse = {"count": 2, "indices": {"bufferView": 1, "componentType": USHORT}, "values": {"bufferView": 2}}
    f = _file(tmp_path, blob, views, [
        {"bufferView": 0, "componentType": FLOAT, "count": 5, "type": "VEC3", "sparse": sparse},
        {"componentType": FLOAT, "count": 5, "type": "VEC3", "sparse": sparse},  # no bufferView: zeros
    ])  # fmt: skip
    expected = base.astype(np.float64)
    expected[[1, 4]] = val
    np.testing.assert_array_equal(f.accessor(0, "morph", {"VEC3"}, {FLOAT}), expected)
    np.testing.assert_array_equal(f.accessor(1, "morph", {"VEC3"}, {FLOAT}), expected)


def test_sparse_indices_out_of_range_are_refused(tmp_path):
    idx = np.array([7], dtype="<u1")
    val = np.array([1.0], dtype="<f4")
    blob = idx.tobytes() + b"\0\0\0" + val.tobytes()
    views = [{"buffer": 0, "byteLength": 1}, {"buffer": 0, "byteOffset": 4, "byteLength": 4}]
    f = _file(tmp_path, blob, views, [
        {"componentType": FLOAT, "count": 3, "type": "SCALAR",
         "sparse": {"count": 1, "indices": {"bufferView": 0, "componentType": UBYTE}, "values": {"bufferView": 1}}},
        {"componentType": FLOAT, "count": 3, "type": "SCALAR",
         "sparse": {"count": 1, "indices": {"bufferView": 0, "componentType": FLOAT}, "values": {"bufferView": 1}}},
    ])  # fmt: skip
    with pytest.raises(GltfError, match=r"sparse index 7 out of range \[0, 3\)"):
        f.accessor(0, "a", {"SCALAR"}, {FLOAT})
    with pytest.raises(GltfError, match="sparse indices componentType 5126, expected an unsigned integer"):
        f.accessor(1, "a", {"SCALAR"}, {FLOAT})


def test_accessor_checks_name_the_accessor_and_the_problem(tmp_path):
    blob = np.arange(8, dtype="<f4").tobytes()
    nan = np.array([0.0, np.nan], dtype="<f4").tobytes()
    views = [{"buffer": 0, "byteLength": 32}, {"buffer": 0, "byteLength": 32, "byteStride": 2},
             {"buffer": 0, "byteOffset": 24, "byteLength": 16}]  # fmt: skip
    f = _file(tmp_path, blob + nan, views, [
        {"bufferView": 0, "componentType": FLOAT, "count": 2, "type": "VEC4"},  # 0: fine
        {"bufferView": 0, "componentType": FLOAT, "count": 3, "type": "VEC4"},  # 1: past the view
        {"bufferView": 1, "componentType": FLOAT, "count": 2, "type": "VEC2"},  # 2: stride < element
        {"bufferView": 2, "componentType": FLOAT, "count": 1, "type": "VEC2"},  # 3: a view at byte 24
        {"bufferView": 0, "componentType": UBYTE, "count": 4, "type": "MAT2"},  # 4: non-float matrix
        {"bufferView": 9, "componentType": FLOAT, "count": 1, "type": "SCALAR"},  # 5: no such view
        {"bufferView": 0, "componentType": FLOAT, "count": 0, "type": "SCALAR"},  # 6: count 0
        {"bufferView": 0, "componentType": 5124, "count": 1, "type": "SCALAR"},  # 7: INT (not in glTF)
        {"componentType": FLOAT, "count": MAX_ZERO_ACCESSOR + 1, "type": "SCALAR"},  # 8: huge zeros
        {"bufferView": 0, "byteOffset": -4, "componentType": FLOAT, "count": 1, "type": "SCALAR"},  # 9
    ])  # fmt: skip
    assert f.accessor(0, "x", {"VEC4"}, {FLOAT}, count=2, min_count=2).shape == (2, 4)
    assert f.accessor(3, "x", {"VEC2"}, {FLOAT}).tolist() == [[6.0, 7.0]]
    cases = [
        (1, {"VEC4"}, {FLOAT}, r"x \(accessor 1\): 3 elements of 16 bytes \(stride 16\) .* need 48 bytes .* has 32"),
        (2, {"VEC2"}, {FLOAT}, "byteStride 2 is smaller than the element size 8"),
        (4, {"MAT2"}, {UBYTE}, "non-float MAT2 accessors"),
        (5, {"SCALAR"}, {FLOAT}, r"bufferView 9 does not exist \(3 bufferViews\)"),
        (6, {"SCALAR"}, {FLOAT}, "invalid count 0"),
        (7, {"SCALAR"}, {FLOAT}, "componentType 5124, expected FLOAT"),
        (8, {"SCALAR"}, {FLOAT}, r"count \d+ without a bufferView exceeds"),
        (9, {"SCALAR"}, {FLOAT}, "invalid byteOffset -4"),
        (0, {"VEC3", "SCALAR"}, {FLOAT}, "type 'VEC4', expected SCALAR or VEC3"),
        (0, {"VEC4"}, {UBYTE, USHORT}, "componentType FLOAT, expected UNSIGNED_BYTE or UNSIGNED_SHORT"),
        (12, {"VEC4"}, {FLOAT}, r"x: accessor 12 does not exist \(10 accessors\)"),
    ]
    for index, types, ctypes, message in cases:
        with pytest.raises(GltfError, match=message):
            f.accessor(index, "x", types, ctypes)
    with pytest.raises(GltfError, match="count 2, expected at least 3"):
        f.accessor(0, "x", {"VEC4"}, {FLOAT}, min_count=3)
    # a NaN in a float accessor names the first bad element
    g = _file(tmp_path, nan, [{"buffer": 0, "byteLength": 8}],
              [{"bufferView": 0, "componentType": FLOAT, "count": 2, "type": "SCALAR"}], name="nan.gltf")  # fmt: skip
    with pytest.raises(GltfError, match="non-finite value .*first at element 1"):
        g.accessor(0, "x", {"SCALAR"}, {FLOAT})


def test_views_past_the_buffer_and_bad_buffers(tmp_path):
    blob = b"\0" * 8
    f = _file(tmp_path, blob, [{"buffer": 0, "byteOffset": 4, "byteLength": 8}, {"buffer": 3, "byteLength": 4}],
              [{"bufferView": 0, "componentType": UBYTE, "count": 1, "type": "SCALAR"},
               {"bufferView": 1, "componentType": UBYTE, "count": 1, "type": "SCALAR"}])  # fmt: skip
    with pytest.raises(GltfError, match=r"bufferView 0 spans bytes \[4, 12\) but buffer 0 holds 8 bytes"):
        f.accessor(0, "x", {"SCALAR"}, {UBYTE})
    with pytest.raises(GltfError, match=r"buffer 3 does not exist \(the file has 1 buffers\)"):
        f.accessor(1, "x", {"SCALAR"}, {UBYTE})
    doc = json.loads((tmp_path / "a.gltf").read_text())
    doc["buffers"][0]["uri"] = "data:application/octet-stream," + "AAAA"
    (tmp_path / "b.gltf").write_text(json.dumps(doc))
    with pytest.raises(GltfError, match="data URI is not base64-encoded"):
        GltfFile(tmp_path / "b.gltf").buffer(0)
    doc["buffers"][0]["uri"] = "data:application/octet-stream;base64,@@@"
    (tmp_path / "c.gltf").write_text(json.dumps(doc))
    with pytest.raises(GltfError, match="invalid base64 in data URI"):
        GltfFile(tmp_path / "c.gltf").buffer(0)
    doc["buffers"][0] = {"byteLength": 8}
    (tmp_path / "d.gltf").write_text(json.dumps(doc))
    with pytest.raises(GltfError, match="buffer 0 has no uri and is not the BIN chunk of a .glb"):
        GltfFile(tmp_path / "d.gltf").buffer(0)


def test_documents_that_are_not_gltf_raise_the_callers_error(tmp_path):
    (tmp_path / "bad.gltf").write_text("{not json")
    with pytest.raises(GltfError, match="cannot parse as glTF JSON"):
        GltfFile(tmp_path / "bad.gltf")
    (tmp_path / "bad.gltf").write_bytes(b"\xff\xfe")
    with pytest.raises(RigFileError, match=r"bad\.gltf: .*glTF JSON"):
        GltfFile(tmp_path / "bad.gltf", error=RigFileError)
    f = _file(tmp_path, b"", [], [])
    f.doc.nodes = [1, 2]
    with pytest.raises(GltfError, match="'nodes' must be an array of objects"):
        f.items("nodes")
    assert f.items("meshes") == [] and f.error("x").args[0].endswith("a.gltf: x")


def test_the_small_helpers():
    assert is_int(3) and not is_int(True) and not is_int(3.0)
    assert get({"a": None}, "a", 5) == 5 and get({"a": 0}, "a", 5) == 0 and get(None, "a", 1) == 1

    class Obj:
        def __init__(self):
            self.POSITION, self.NORMAL, self._private = 0, None, 3

    assert get(Obj(), "POSITION") == 0 and get(Obj(), "missing", "d") == "d"
    assert attributes(Obj()) == {"POSITION": 0}
    assert attributes({"POSITION": 1, "JOINTS_0": None}) == {"POSITION": 1}
    assert attributes(None) == {} and attributes(7) == {} and attributes("POSITION") == {}
    assert UINT == 5125
