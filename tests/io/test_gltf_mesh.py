"""torchrig.io._gltf_mesh: primitives concatenated with offsets, skin attribute sets, weight checks."""

import base64
import json

import numpy as np
import pytest

from torchrig.gltf.reader import GltfError, GltfFile
from torchrig.io._gltf_mesh import check_weights, read_primitives

TYPES = {1: "SCALAR", 3: "VEC3", 4: "VEC4"}
CTYPES = {"<f4": 5126, "|u1": 5121, "<u2": 5123, "<u4": 5125}


def _file(tmp_path, arrays, meshes, name="m.gltf", normalized=(), **extra):
    """``arrays``: numpy arrays, accessor ``i`` of array ``i`` (normalized if ``i`` in ``normalized``)."""
    blob, views, accessors = b"", [], []
    for i, a in enumerate(arrays):
        a = np.ascontiguousarray(a)
        a = a.reshape(a.shape[0], -1)
        blob += b"\0" * (-len(blob) % 4)
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": a.nbytes})
        blob += a.tobytes()
        accessors.append({"bufferView": i, "componentType": CTYPES[a.dtype.str], "count": a.shape[0],
                          "type": TYPES[a.shape[1]], **({"normalized": True} if i in normalized else {})})  # fmt: skip
    doc = {"asset": {"version": "2.0"}, "meshes": meshes, "bufferViews": views, "accessors": accessors,
           "buffers": [{"uri": "data:application/octet-stream;base64," + base64.b64encode(blob).decode(),
                        "byteLength": len(blob)}], **extra}  # fmt: skip
    path = tmp_path / name
    path.write_text(json.dumps(doc))
    return GltfFile(path)


def _prim(pos, idx=None, joints=(), weights=(), **kw):
    attrs = {"POSITION": pos, **{f"JOINTS_{k}": j for k, j in enumerate(joints)},
             **{f"WEIGHTS_{k}": w for k, w in enumerate(weights)}}  # fmt: skip
    return {"attributes": attrs, **({} if idx is None else {"indices": idx}), **kw}


def test_primitives_concatenate_with_face_offsets_and_pad_the_influences(tmp_path):
    p0 = np.arange(12, dtype="<f4").reshape(4, 3)
    p1 = -np.arange(9, dtype="<f4").reshape(3, 3)
    i0 = np.array([0, 1, 2, 2, 3, 0], dtype="<u2")
    j0 = np.array([[0, 1, 0, 0]] * 4, dtype="<u1")
    w0 = np.array([[0.5, 0.5, 0, 0]] * 4, dtype="<f4")
    j1a = np.array([[1, 0, 0, 0]] * 3, dtype="<u2")
    w1a = np.array([[255, 0, 0, 0]] * 3, dtype="<u1")  # normalized UNSIGNED_BYTE weights
    j1b = np.array([[2, 0, 0, 0]] * 3, dtype="<u1")
    w1b = np.array([[0, 0, 0, 0]] * 3, dtype="<f4")
    arrays = [p0, i0, j0, w0, p1, j1a, w1a, j1b, w1b]
    mesh = {"primitives": [_prim(0, 1, [2], [3]), _prim(4, None, [5, 7], [6, 8])]}
    f = _file(tmp_path, arrays, [mesh], normalized={6})
    pos, faces, joints, weights, counts = read_primitives(f, 0)
    np.testing.assert_array_equal(pos, np.concatenate([p0, p1]))
    assert faces.tolist() == [[0, 1, 2], [2, 3, 0], [4, 5, 6]]  # the second primitive: no indices, offset by 4
    assert counts == [(4, 2), (3, 1)]
    assert joints.shape == weights.shape == (7, 8)  # K = 8 (two sets), the first primitive padded
    np.testing.assert_array_equal(joints[:4, 4:], 0)
    np.testing.assert_array_equal(weights[:4, 4:], 0)
    np.testing.assert_allclose(weights[4:, 0], 1.0)
    assert joints[4:, 4].tolist() == [2, 2, 2]


@pytest.mark.parametrize(
    ("prim", "message"),
    [
        (_prim(0, 1, [2], [3], mode=1), "mode LINES is not supported"),
        (_prim(0, 1, [2], [3], mode=9), "mode 9 is not supported"),
        ({"attributes": {"JOINTS_0": 2, "WEIGHTS_0": 3}}, "no POSITION attribute"),
        (_prim(0, 4, [2], [3]), "5 triangle indices is not a multiple of 3"),
        (_prim(0, 5, [2], [3]), r"vertex index 7 out of range \[0, 4\)"),
        (_prim(0, 1), r"skin attributes must be matching JOINTS_0..n / WEIGHTS_0..n, got \[\]"),
        (_prim(0, 1, [2, 2], [3]), r"got \['JOINTS_0', 'JOINTS_1', 'WEIGHTS_0'\]"),
        (
            {"attributes": {"POSITION": 0, "JOINTS_1": 2, "WEIGHTS_1": 3}, "indices": 1},
            r"got \['JOINTS_1', 'WEIGHTS_1'\]",
        ),
        (_prim(0, 1, [3], [3]), "JOINTS_0 .*componentType FLOAT, expected UNSIGNED_BYTE or UNSIGNED_SHORT"),
        (_prim(0, 1, [2], [6]), r"WEIGHTS_0 \(accessor 6\): count 2, expected 4"),
    ],
)
def test_bad_primitives_are_refused_naming_the_primitive(tmp_path, prim, message):
    arrays = [np.zeros((4, 3), "<f4"), np.array([0, 1, 2], "<u2"), np.zeros((4, 4), "<u1"), np.ones((4, 4), "<f4"),
              np.array([0, 1, 2, 0, 1], "<u2"), np.array([0, 1, 7], "<u2"), np.ones((2, 4), "<f4")]  # fmt: skip
    f = _file(tmp_path, arrays, [{"primitives": [prim]}])
    with pytest.raises(GltfError, match="mesh 0 primitive 0.*" + message):
        read_primitives(f, 0)


def test_missing_meshes_primitives_and_morph_targets(tmp_path):
    arrays = [np.zeros((3, 3), "<f4"), np.zeros((3, 4), "<u1"), np.ones((3, 4), "<f4")]
    ok = _prim(0, None, [1], [2])
    f = _file(tmp_path, arrays, [{"primitives": []}, {"primitives": [{**ok, "targets": [{"POSITION": 0}]}]},
                                 {"primitives": [{**ok, "targets": [{"POSITION": 0}]}], "weights": [0.5]}])  # fmt: skip
    with pytest.raises(GltfError, match=r"mesh 3 does not exist \(3 meshes\)"):
        read_primitives(f, 3)
    with pytest.raises(GltfError, match="mesh 0 has no primitives"):
        read_primitives(f, 0)
    with pytest.warns(UserWarning, match="morph targets .*ignored"):
        assert read_primitives(f, 1)[0].shape == (3, 3)
    with pytest.raises(GltfError, match="morph targets with non-zero default weights are not supported"):
        read_primitives(f, 2)


def test_quantized_positions_need_the_extension(tmp_path):
    arrays = [np.array([[0, 255, 128]] * 3, "<u1"), np.zeros((3, 4), "<u1"), np.ones((3, 4), "<f4")]
    mesh = [{"primitives": [_prim(0, None, [1], [2])]}]
    with pytest.raises(GltfError, match="POSITION .*componentType UNSIGNED_BYTE, expected FLOAT"):
        read_primitives(_file(tmp_path, arrays, mesh), 0)
    f = _file(tmp_path, arrays, mesh, name="q.gltf", normalized={0}, extensionsUsed=["KHR_mesh_quantization"])
    np.testing.assert_allclose(read_primitives(f, 0)[0][0], [0.0, 1.0, 128 / 255])


def test_check_weights_renormalises_and_refuses_bad_weights(tmp_path):
    f = _file(tmp_path, [np.zeros((1, 3), "<f4")], [])
    joints = np.array([[0, 1, 7, 0], [2, 0, 0, 0]])
    weights = np.array([[0.2, 0.6, 0.0, 0.0], [3.0, 0.0, 0.0, 0.0]])
    j, w = check_weights(f, joints, weights, J=3)
    assert j.tolist() == [[0, 1, 0, 0], [2, 0, 0, 0]]  # an unused out-of-range slot becomes joint 0
    np.testing.assert_allclose(w, [[0.25, 0.75, 0, 0], [1, 0, 0, 0]])
    with pytest.raises(GltfError, match=r"body: negative skin weight at vertex 1: \[-0.1, 1.1, 0.0, 0.0\]"):
        check_weights(f, joints, np.array([[1.0, 0, 0, 0], [-0.1, 1.1, 0, 0]]), 3, "body")
    with pytest.raises(GltfError, match="vertex 0 uses joint 7 with a non-zero weight but the skin has 3 joints"):
        check_weights(f, joints, np.array([[0.2, 0.6, 0.2, 0.0], [1.0, 0, 0, 0]]), 3)
    with pytest.raises(GltfError, match=r"1 vertices have all skin weights zero \(first: vertex 1\)"):
        check_weights(f, joints, np.array([[1.0, 0, 0, 0], [0.0, 0, 0, 0]]), 3)
