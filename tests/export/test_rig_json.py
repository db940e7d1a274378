"""torchrig.export.rig_json: ONNX input/output descriptions and rig.json's content, errors and atomic write.

(The keys of a real export and the K > 4 note: tests/export/test_export_gltf.py.)
"""

import hashlib
import json

import onnx
import pytest
from onnx import TensorProto, helper
from rig_factory import make_rig

from torchrig.export.rig_json import RIG_JSON_KEYS, describe_onnx_io, read_onnx_io, write_rig_json

IO = {"inputs": [{"name": "rotations", "dtype": "float32", "shape": ["N", 4, 4]}], "outputs": []}


def _model():
    """Identity on ``x``: an initializer that is also a graph input, symbolic, fixed and unknown dimensions."""
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 3])
    w = helper.make_tensor_value_info("w", TensorProto.INT64, [2])
    unknown = helper.make_tensor_value_info("y", TensorProto.DOUBLE, None)
    unknown.type.tensor_type.shape.dim.add()  # a dimension with neither a value nor a name
    out = helper.make_tensor_value_info("z", TensorProto.FLOAT, ["N", 3])
    graph = helper.make_graph(
        [helper.make_node("Identity", ["x"], ["z"])], "g", [x, w, unknown], [out],
        initializer=[helper.make_tensor("w", TensorProto.INT64, [2], [1, 2])],
    )  # fmt: skip
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


def test_describe_onnx_io_names_dtypes_and_shapes(tmp_path):
    model = _model()
    io = describe_onnx_io(model)
    assert io == {
        "inputs": [
            {"name": "x", "dtype": "float32", "shape": ["N", 3]},
            {"name": "y", "dtype": "float64", "shape": ["?"]},
        ],
        "outputs": [{"name": "z", "dtype": "float32", "shape": ["N", 3]}],
    }  # the initializer "w" is not an input a caller feeds
    onnx.save(model, str(tmp_path / "m.onnx"))
    assert read_onnx_io(tmp_path / "m.onnx") == io


def test_rig_json_content_meshes_and_source_by_hash(tmp_path):
    rig = make_rig(K=4, H=2)
    (tmp_path / "asset.glb").write_bytes(b"asset")
    source = {"kind": "gltf", "path": str(tmp_path / "asset.glb")}
    content = write_rig_json(
        tmp_path / "rig.json", rig, IO, "cm", source, 4, warnings=["note a"], meshes=["body", "eyes"]
    )
    text = (tmp_path / "rig.json").read_text()
    assert json.loads(text) == content and text.endswith("\n")
    assert tuple(content) == (*RIG_JSON_KEYS, "meshes") and content["meshes"] == ["body", "eyes"]
    assert content["source"] == {"kind": "gltf", "file": "asset.glb", "sha256": hashlib.sha256(b"asset").hexdigest()}
    assert str(tmp_path) not in text  # never an absolute path
    assert content["warnings"] == ["note a"] and content["units"] == "cm"
    assert content["helper_parents"] == ["spine", "arm"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["asset.glb", "rig.json"]  # no temporary file left
    plain = write_rig_json(tmp_path / "b.json", rig, IO, "m", "demo: cylinder", 4)
    assert plain["source"] == "demo: cylinder" and "meshes" not in plain


def test_the_influence_note_is_added_once(tmp_path):
    rig = make_rig(K=6, H=2)
    first = write_rig_json(tmp_path / "a.json", rig, IO, "m", {}, 6)
    assert len(first["warnings"]) == 1 and "JOINTS_1" in first["warnings"][0]
    again = write_rig_json(tmp_path / "b.json", rig, IO, "m", {}, 6, warnings=first["warnings"])
    assert again["warnings"] == first["warnings"]


def test_bad_arguments_are_refused_and_nothing_is_written(tmp_path):
    rig = make_rig(K=4, H=2)
    with pytest.raises(ValueError, match=r"onnx_io must have keys inputs and outputs, got \['inputs'\]"):
        write_rig_json(tmp_path / "a.json", rig, {"inputs": []}, "m", {}, 4)
    with pytest.raises(ValueError, match="max_influences must be >= 1, got 0"):
        write_rig_json(tmp_path / "a.json", rig, IO, "m", {}, 0)
    with pytest.raises(ValueError):  # NaN is not JSON: refused, and the old file is kept
        (tmp_path / "a.json").write_text("old")
        write_rig_json(tmp_path / "a.json", rig, IO, "m", {"scale": float("nan")}, 4)
    assert (tmp_path / "a.json").read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]
