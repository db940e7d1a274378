"""torchrig.export.bundle: the controller probe, helper tracks from the controller, the runtime check.

(The export directory's atomic replacement and its refusals: tests/export/test_export_gltf.py.)
"""

import numpy as np
import pytest
import torch
from onnx import TensorProto, helper, save
from rig_factory import TinyController, export_tiny, make_clip, make_rig

from torchrig.export.bundle import _fill_helper_tracks, check_onnx_contract, probe_controller, verify_export
from torchrig.export.gltf import write_rig_glb

OUTPUTS = ("helper_translation", "helper_rotation", "helper_scale")

pytestmark = pytest.mark.usefixtures("one_thread")


def _per_joint_onnx(path, J=4):
    """A model whose helper outputs have one row per joint (``(N, J, c)``) but declare a symbolic ``H``."""
    inits = [helper.make_tensor(name, TensorProto.INT64, [1], [v]) for name, v in
             (("s0", 0), ("s1", 1), ("e3", 3), ("e4", 4), ("ax", 2))]  # fmt: skip
    nodes = [helper.make_node("Slice", ["rotations", "s0", "e3", "ax"], ["helper_translation"]),
             helper.make_node("Identity", ["rotations"], ["helper_rotation"]),
             helper.make_node("Slice", ["rotations", "s1", "e4", "ax"], ["helper_scale"])]  # fmt: skip
    tails = list(zip(OUTPUTS, (3, 4, 3), strict=True))
    outs = [helper.make_tensor_value_info(n, TensorProto.FLOAT, ["N", "H", c]) for n, c in tails]
    inp = helper.make_tensor_value_info("rotations", TensorProto.FLOAT, ["N", J, 4])
    model = helper.make_model(helper.make_graph(nodes, "per_joint", [inp], outs, initializer=inits),
                              opset_imports=[helper.make_opsetid("", 17)])  # fmt: skip
    model.ir_version = 8
    save(model, str(path))
    return {"inputs": [{"name": "rotations", "dtype": "float32", "shape": ["N", J, 4]}],
            "outputs": [{"name": n, "dtype": "float32", "shape": ["N", "H", c]} for n, c in tails]}  # fmt: skip


def test_the_probe_catches_outputs_of_the_wrong_helper_count(tmp_path):
    io = _per_joint_onnx(tmp_path / "c.onnx")
    check_onnx_contract(io, 4, 2)  # symbolic H: the description alone cannot tell
    probe_controller(tmp_path / "c.onnx", 4, 4)  # one row per joint: right for H = 4
    with pytest.raises(ValueError, match="helper_translation"):
        probe_controller(tmp_path / "c.onnx", 4, 2)
    with pytest.raises(ValueError, match=r"^here: 'rotations' must be float32 \(N, 5, 4\)"):
        check_onnx_contract(io, 5, 2, where="here")


def test_clips_without_helper_tracks_get_the_controllers(tmp_path):
    rig = make_rig(K=4, H=2)
    module = TinyController(rig)
    export_tiny(module, tmp_path / "c.onnx")
    clip = make_clip(rig)
    rot_only = {"times": clip["times"], "rotations": clip["rotations"]}
    given = dict(clip, helper_scale=np.full_like(np.asarray(clip["helper_scale"]), 2.0))
    out = _fill_helper_tracks({"a": rot_only, "b": given}, tmp_path / "c.onnx", 2)
    with torch.no_grad():
        t, q, s = module(torch.as_tensor(clip["rotations"]).float())
    np.testing.assert_allclose(out["a"]["helper_translation"], t.numpy(), atol=1e-6)
    np.testing.assert_allclose(out["a"]["helper_rotation"], q.numpy(), atol=1e-6)
    assert "helper_translation" not in rot_only  # the caller's clip is not modified
    assert out["b"]["helper_scale"] is given["helper_scale"]  # tracks a clip has are kept
    empty = {"a": rot_only}
    assert _fill_helper_tracks(empty, tmp_path / "missing.onnx", 0) is empty  # no helpers: nothing to run


def test_verify_export_measures_files_against_the_rig(tmp_path):
    rig = make_rig(K=4, H=2)
    export_tiny(TinyController(rig), tmp_path / "c.onnx")
    write_rig_glb(tmp_path / "rig.glb", rig)
    err = verify_export(rig, tmp_path / "rig.glb", tmp_path / "c.onnx")
    assert 0.0 <= err < 1e-5
    other = make_rig(K=4, H=2, seed=5)  # the same structure, other weights
    assert verify_export(other, tmp_path / "rig.glb", tmp_path / "c.onnx") > 1e-3
