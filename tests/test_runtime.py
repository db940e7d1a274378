"""The standalone runtime: rig.glb + controller.onnx evaluated with numpy + onnxruntime + pygltflib only."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from rig_factory import TinyController, bind_rotations, export_tiny, make_clip, make_rig

from torchrig.export.bundle import write_export
from torchrig.export.gltf import write_rig_glb
from torchrig.rotations import random_quat
from torchrig.runtime import RigFileError, RuntimeRig

ROOT = Path(__file__).resolve().parents[1]


def export(tmp_path: Path, K: int = 4, H: int = 2, dtype=torch.float64, **kw):
    rig = make_rig(K=K, H=H, dtype=dtype)
    module = TinyController(rig)
    paths = write_export(tmp_path / "export", rig, module, {"kind": "test"}, export_onnx=export_tiny, **kw)
    return rig, module, paths


def poses(n: int, J: int = 4, seed: int = 0) -> torch.Tensor:
    return random_quat(n, J, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def diag(rig) -> float:
    rest = rig.deform(rig.skeleton.rest_pose(1).double())[0]
    return float(torch.linalg.norm(rest.max(0).values - rest.min(0).values))


@pytest.mark.parametrize("K,H,dtype", [(4, 2, torch.float64), (6, 2, torch.float64), (4, 0, torch.float64),
                                       (4, 2, torch.float32)])  # fmt: skip
def test_runtime_matches_in_memory_rig(tmp_path, K, H, dtype):
    rig, module, paths = export(tmp_path, K, H, dtype)
    rt = RuntimeRig(paths["glb"].parent)
    assert (rt.num_joints, rt.num_helpers, rt.num_vertices) == (4, H, 32)
    assert rt.joint_names == rig.skeleton.names and rt.helper_names == rig.helper_names
    r = poses(6)
    t, q, s = rt.predict_helpers(r.numpy())
    assert t.shape == (6, H, 3) and q.shape == (6, H, 4) and s.shape == (6, H, 3)
    if H:
        with torch.no_grad():
            want = module(r.float())
        for got, w in zip((t, q, s), want, strict=True):
            np.testing.assert_allclose(got, w.numpy(), atol=1e-5)
    with torch.no_grad():
        ref = rig.to(torch.float64).deform(r, *(torch.from_numpy(x).double() for x in (t, q, s))).numpy()
    got = rt.deform(r.numpy())
    assert got.shape == (6, 32, 3)
    err = np.abs(got - ref).max() / diag(rig.to(torch.float64))
    assert err <= 1e-5, err
    # the helpers matter (they move vertices) and the runtime follows them
    if H:
        still = rt.deform(r.numpy(), *rig.to(torch.float64).rest_helper_pose(6))
        assert np.abs(still - got).max() > 1e3 * np.abs(got - ref).max()
    # load(glb, onnx) is the same rig; a small chunk gives the same result
    rt2 = RuntimeRig.load(paths["glb"], paths["onnx"])
    tol = 1e-12 * np.abs(got).max()  # round-off only: the LBS GEMM's blocking depends on the chunk
    np.testing.assert_allclose(rt2.deform(r.numpy(), chunk=40), got, rtol=0, atol=tol)


def test_runtime_at_bind_pose_gives_bind_vertices(tmp_path):
    """Independent of rig.deform: bind rotations + helpers at rest skin to the stored bind mesh."""
    rig, _, paths = export(tmp_path)
    rt = RuntimeRig(paths["glb"].parent)
    r = bind_rotations(rig)[None].numpy()
    rest = [x.numpy() for x in rig.rest_helper_pose(1)]
    np.testing.assert_allclose(rt.deform(r, *rest)[0], rig.bind_vertices.numpy(), atol=1e-5)
    # and the joint node globals are the skeleton's FK (root_transform included)
    g = rt.node_globals(poses(3).numpy(), *(np.repeat(x, 3, 0) for x in rest))
    fk = rig.skeleton.forward_kinematics(poses(3)).numpy()
    np.testing.assert_allclose(g[:, rt.glb.skin_nodes[:4]], fk, atol=1e-5)


def test_runtime_imports_no_torch(tmp_path):
    rig, _, paths = export(tmp_path)
    r = poses(2)
    code = (
        "import json, sys\n"
        "import numpy as np\n"
        "from torchrig.runtime import RuntimeRig\n"
        "import torchrig.contract, torchrig.gltf.components, torchrig.gltf.writer\n"
        "from torchrig.gltf.nodes import node_levels, node_parents\n"
        "from torchrig.gltf.reader import GltfFile\n"
        f"rt = RuntimeRig({str(paths['glb'].parent)!r})\n"
        f"out = rt.deform(np.array({r.tolist()!r}))\n"
        # the shared glTF layer reads a source asset too, still without torch
        f"f = GltfFile({str(ROOT / 'tests' / 'assets' / 'SimpleSkin.gltf')!r})\n"
        "assert f.accessor(1, 'POSITION', {'VEC3'}, {5126}).shape == (10, 3)\n"
        "assert [len(x) for x in node_levels(f, node_parents(f))[0]] == [1, 1, 1]\n"
        "training = {'torch', 'torchrig.export', 'torchrig.rig', 'torchrig.skeleton', 'torchrig.rotations',"
        " 'torchrig.fit', 'torchrig.controller', 'torchrig.helper_bones', 'torchrig.io'}\n"
        "bad = sorted(m for m in sys.modules if m in training or m.split('.')[0] == 'torch'"
        " or any(m.startswith(t + '.') for t in training))\n"
        "print(json.dumps({'bad': bad, 'out': out.tolist()}))\n"
    )
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["bad"] == []
    np.testing.assert_allclose(np.array(result["out"]), RuntimeRig(paths["glb"].parent).deform(r.numpy()), atol=1e-12)


def test_runtime_plays_baked_animation(tmp_path):
    rig, _, paths = export(tmp_path, animations={"clip": make_clip(rig := make_rig())})
    rt = RuntimeRig(paths["glb"].parent)
    clip = rt.animations()["clip"]
    want = make_clip(rig)
    np.testing.assert_allclose(clip["times"], want["times"].numpy(), atol=1e-7)
    helpers = [clip[k] for k in ("helper_translation", "helper_rotation", "helper_scale")]
    got = rt.deform(clip["rotations"], *helpers)
    with torch.no_grad():
        ref = rig.deform(*(torch.from_numpy(x) for x in [clip["rotations"], *helpers])).numpy()
        ref2 = rig.deform(*(want[k].double() for k in ("rotations", "helper_translation", "helper_rotation",
                                                        "helper_scale"))).numpy()  # fmt: skip
    np.testing.assert_allclose(got, ref, atol=1e-5 * diag(rig))
    np.testing.assert_allclose(got, ref2, atol=1e-5 * diag(rig))  # the baked values are the given ones


def test_runtime_errors(tmp_path):
    rig, _, paths = export(tmp_path)
    rt = RuntimeRig(paths["glb"].parent)
    with pytest.raises(ValueError, match=r"expected shape \(N, 4, 4\), got \(4, 4\)"):
        rt.deform(np.zeros((4, 4)))
    with pytest.raises(ValueError, match=r"helper_scale: expected shape \(1, 2, 3\)"):
        rt.deform(poses(1).numpy(), np.zeros((1, 2, 3)), np.zeros((1, 2, 4)) + [0, 0, 0, 1], np.ones((1, 1, 3)))
    with pytest.raises(RigFileError, match="no such file"):
        RuntimeRig(tmp_path / "nowhere")
    # a controller for another helper count does not drive this rig.glb
    other = make_rig(H=1)
    export_tiny(TinyController(other), tmp_path / "h1.onnx")
    with pytest.raises(RigFileError, match="drives 1 helpers|helper_translation"):
        RuntimeRig.load(paths["glb"], tmp_path / "h1.onnx").deform(poses(1).numpy())
    # a rig.glb with fewer skin joints than the controller's J cannot be driven
    write_rig_glb(tmp_path / "h0.glb", make_rig(H=0))
    with pytest.raises(RigFileError):
        RuntimeRig.load(tmp_path / "h0.glb", paths["onnx"]).deform(poses(1).numpy())
    (tmp_path / "junk.glb").write_bytes(b"not a glb")
    with pytest.raises(RigFileError, match="junk.glb"):
        RuntimeRig.load(tmp_path / "junk.glb", paths["onnx"])


def test_runtime_with_the_real_controller_export(tmp_path):
    """End to end: a fitted LassoController, exported by write_export's default ONNX exporter."""
    from torchrig.controller import LassoController

    rig = make_rig(K=4, H=2)
    r = poses(40, seed=3)
    with torch.no_grad():
        t, q, s = (x.double() for x in TinyController(rig)(r.float()))
    rest = (rig.helper_rest_translation, rig.helper_rest_rotation, rig.helper_rest_scale)
    module = LassoController(alpha=1e-4, degree=1).fit(r, rig.skeleton, t, q, s, *rest).to_module()
    paths = write_export(tmp_path / "export", rig, module, {"kind": "test"})
    rt = RuntimeRig(paths["glb"].parent)
    test = poses(5, seed=4)
    with torch.no_grad():
        want = module(test.float())
    got = rt.predict_helpers(test.numpy())
    for a, b in zip(got, want, strict=True):
        np.testing.assert_allclose(a, b.numpy(), atol=1e-5)
    with torch.no_grad():
        ref = rig.deform(test, *(w.double() for w in want)).numpy()
    assert np.abs(rt.deform(test.numpy()) - ref).max() <= 1e-5 * diag(rig)


@pytest.mark.parametrize("asset", ["SimpleSkin.gltf", "RiggedSimple.glb"])
def test_runtime_reproduces_real_assets(tmp_path, asset):
    """A shared asset read by torchrig.io, exported with its clip (H = 0), validated, and played by the
    runtime: equal to the source LBS deformer (bind != rest pose in both assets)."""
    from gltf_validator import messages, require_validator, validate_file

    from torchrig.io.gltf import read_gltf
    from torchrig.rig import ConvertedRig

    src = read_gltf(ROOT / "tests" / "assets" / asset, dtype=torch.float64)
    rig = ConvertedRig(src.mesh)  # the source's own skin: an LBS rig without helpers
    (name,) = src.animations
    clip = {"times": src.clip_times[name], "rotations": src.animations[name]}
    paths = write_export(tmp_path / "export", rig, TinyController(rig), {"asset": asset}, "m", {name: clip},
                         export_onnx=export_tiny)  # fmt: skip
    rt = RuntimeRig(paths["glb"].parent)
    baked = rt.animations()[name]
    np.testing.assert_allclose(baked["times"], clip["times"].numpy(), atol=1e-6)
    got = rt.deform(baked["rotations"])
    with torch.no_grad():
        ref = src.to_deformer("lbs").deform(clip["rotations"]).numpy()
    rest = ref[0]
    assert np.abs(got - ref).max() <= 1e-5 * np.linalg.norm(rest.max(0) - rest.min(0))
    require_validator()
    report = validate_file(paths["glb"])
    assert report["issues"]["numErrors"] == 0, messages(report, 0)


# --- issue 9: bad poses and broken files end in the package's own errors ------------------------------
def test_runtime_refuses_nan_inf_and_zero_quaternions(tmp_path):
    from torchrig.errors import TorchrigError
    from torchrig.runtime import PoseError

    _, _, paths = export(tmp_path)
    rt = RuntimeRig(paths["glb"].parent)
    r = poses(3).numpy()
    for value, what in [(np.nan, "non-finite"), (np.inf, "non-finite"), (0.0, "zero-norm quaternion")]:
        bad = r.copy()
        bad[1, 2] = value
        for call in (rt.deform, rt.predict_helpers, rt.node_globals):
            with pytest.raises(PoseError, match=rf"rotations: {what}.*index \(1, 2"):
                call(bad)
    assert issubclass(PoseError, TorchrigError) and issubclass(PoseError, ValueError)
    helpers = [np.repeat(x.numpy(), 3, 0) for x in make_rig().rest_helper_pose(1)]
    helpers[1] = helpers[1] * 0
    with pytest.raises(PoseError, match="helper_rotation: zero-norm quaternion"):
        rt.deform(r, *(np.asarray(h) for h in helpers))
    # merely unnormalised quaternions are normalised (documented): the same vertices
    np.testing.assert_allclose(rt.deform(3.0 * r), rt.deform(r), atol=1e-6)


def test_truncated_rig_glb_is_a_rig_file_error(tmp_path):
    _, _, paths = export(tmp_path)
    data = paths["glb"].read_bytes()
    for cut in (len(data) // 2, len(data) - 4, 20, 5):
        bad = tmp_path / f"cut{cut}.glb"
        bad.write_bytes(data[:cut])
        with pytest.raises(RigFileError, match=rf"cut{cut}.glb: .*(truncated|GLB header says)"):
            RuntimeRig.load(bad, paths["onnx"])


def test_corrupt_controller_is_a_rig_file_error(tmp_path):
    _, _, paths = export(tmp_path)
    data = paths["onnx"].read_bytes()
    flipped = bytearray(data)
    for i in range(0, len(flipped), 7):
        flipped[i] ^= 0xA5
    for name, content in [("half", data[: len(data) // 2]), ("flipped", bytes(flipped)), ("text", b"not onnx")]:
        bad = tmp_path / f"{name}.onnx"
        bad.write_bytes(content)
        with pytest.raises(RigFileError, match=rf"{name}.onnx: not a loadable ONNX model"):
            RuntimeRig.load(paths["glb"], bad)


def _onnx_model(path: Path, inputs: list, outputs: list) -> Path:
    """A model whose outputs are casts of its first input (names, dtypes and shapes as declared)."""
    import onnx
    from onnx import helper, numpy_helper

    x = inputs[0][0]
    nodes = []
    inits = [numpy_helper.from_array(np.array([0, 0]), "zeros"), numpy_helper.from_array(np.array([1, 2]), "axes")]
    for name, t, shape in outputs:
        inits.append(numpy_helper.from_array(np.array(shape[1:]), f"{name}_end"))
        nodes.append(helper.make_node("Cast", [x], [f"{name}_cast"], to=t))
        nodes.append(helper.make_node("Slice", [f"{name}_cast", "zeros", f"{name}_end", "axes"], [name]))
    graph = helper.make_graph(
        nodes,
        "g",
        [helper.make_tensor_value_info(n, t, s) for n, t, s in inputs],
        [helper.make_tensor_value_info(n, t, s) for n, t, s in outputs],
        initializer=inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)], ir_version=8)
    onnx.save(model, str(path))
    return path


def test_controller_not_following_the_contract_is_a_rig_file_error(tmp_path):
    from onnx import TensorProto

    _, _, paths = export(tmp_path)
    F, D = TensorProto.FLOAT, TensorProto.DOUBLE
    outs = [
        ("helper_translation", F, ["N", 2, 3]),
        ("helper_rotation", F, ["N", 2, 4]),
        ("helper_scale", F, ["N", 2, 3]),
    ]
    cases = {
        "input_name": ([("quats", F, ["N", 4, 4])], outs, "expected exactly one input 'rotations'"),
        "input_dtype": ([("rotations", D, ["N", 4, 4])], outs, "'rotations' must be float32"),
        "fixed_batch": ([("rotations", F, [2, 4, 4])], outs, "with a dynamic N"),
        "missing_output": ([("rotations", F, ["N", 4, 4])], outs[:2], r"missing output\(s\) \['helper_scale'\]"),
        "output_tail": ([("rotations", F, ["N", 4, 4])], [*outs[:2], ("helper_scale", F, ["N", 2, 4])],
                        "'helper_scale' must be float32"),
    }  # fmt: skip
    for name, (ins, o, message) in cases.items():
        path = _onnx_model(tmp_path / f"{name}.onnx", ins, o)
        with pytest.raises(RigFileError, match=rf"{name}.onnx: not a torchrig controller: .*{message}"):
            RuntimeRig.load(paths["glb"], path)
