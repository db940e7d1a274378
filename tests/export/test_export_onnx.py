"""ONNX export of the controller: the run-directory contract (docs/design.md section 4) and agreement with torch."""

from __future__ import annotations

import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from torchrig.controller import LassoController
from torchrig.export.onnx import INPUT_NAME, OUTPUT_NAMES, export_controller, onnx_io_names, onnx_io_spec
from torchrig.rotations import quat_multiply, random_quat, rotvec_to_quat
from torchrig.skeleton import Skeleton

F64 = torch.float64
J, H = 4, 3


def _skeleton(g: torch.Generator) -> Skeleton:
    return Skeleton(
        names=["root", "hip", "knee", "ankle"],
        parents=[-1, 0, 1, 2],
        rest_translations=torch.randn(J, 3, generator=g, dtype=F64),
        rest_rotations=random_quat(J, generator=g, dtype=F64),
    )


@pytest.fixture(scope="module")
def controller() -> LassoController:
    g = torch.Generator().manual_seed(0)
    sk = _skeleton(g)
    rel = rotvec_to_quat(0.7 * torch.randn(120, J, 3, generator=g, dtype=F64))
    u = rel[:, 1:, :3]  # helper h depends on joint h + 1
    t0, q0, s0 = torch.randn(H, 3, dtype=F64), random_quat(H, generator=g, dtype=F64), torch.ones(H, 3, dtype=F64)
    t = t0 + 2 * u + 0.01 * torch.randn(120, H, 3, generator=g, dtype=F64)
    q = quat_multiply(q0, rotvec_to_quat(0.5 * u + 0.3 * u.roll(1, -1) ** 2))
    s = s0 * torch.exp(u**2 - 0.2 * u)
    # "parent" interactions exercise the mixed monomials in the exported graph too
    return LassoController(alpha=1e-3, interactions="parent").fit(sk.from_relative(rel), sk, t, q, s, t0, q0, s0)


@pytest.fixture(scope="module")
def exported(controller, tmp_path_factory):
    folder = tmp_path_factory.mktemp("onnx")
    module = controller.to_module(F64, trainable=True)  # float64 + parameters: export must still give float32
    export_controller(module, folder / "controller.onnx")
    assert {n for n, _ in module.named_parameters()} == {"coef", "intercept"}  # the module is not modified
    return folder / "controller.onnx"


def test_one_file_without_external_data(exported):
    assert sorted(p.name for p in exported.parent.iterdir()) == ["controller.onnx"]  # no data file, no temp left
    model = onnx.load(str(exported), load_external_data=False)
    onnx.checker.check_model(model, full_check=True)
    assert all(init.data_location != onnx.TensorProto.EXTERNAL for init in model.graph.initializer)
    assert model.opset_import[0].version == 18
    meta = {p.key: p.value for p in model.metadata_props}
    assert json.loads(meta["torchrig.joint_names"]) == ["root", "hip", "knee", "ankle"]
    assert json.loads(meta["torchrig.helper_names"]) == ["helper_0", "helper_1", "helper_2"]


def test_names_and_shapes_follow_the_contract(exported):
    assert onnx_io_names(exported) == {"inputs": [INPUT_NAME], "outputs": list(OUTPUT_NAMES)}
    assert onnx_io_names(exported) == {
        "inputs": ["rotations"],
        "outputs": ["helper_translation", "helper_rotation", "helper_scale"],
    }
    spec = onnx_io_spec(exported)
    assert spec["inputs"] == [{"name": "rotations", "shape": ["N", J, 4], "dtype": "float32"}]
    assert [o["shape"] for o in spec["outputs"]] == [["N", H, 3], ["N", H, 4], ["N", H, 3]]
    assert all(o["dtype"] == "float32" for o in spec["outputs"])


@pytest.mark.parametrize("batch", [1, 37])
def test_onnx_matches_torch_on_random_poses(controller, exported, batch):
    g = torch.Generator().manual_seed(batch)
    poses = random_quat(batch, J, generator=g)  # float32, anywhere on SO(3)
    session = ort.InferenceSession(str(exported), providers=["CPUExecutionProvider"])
    outs = session.run(None, {"rotations": poses.numpy()})
    ref = controller.predict(poses.double())
    assert [o.dtype for o in outs] == [np.float32] * 3
    for got, want, c in zip(outs, ref, (3, 4, 3), strict=True):
        assert got.shape == (batch, H, c)
        np.testing.assert_allclose(got, want.numpy(), atol=1e-5, rtol=0)
    np.testing.assert_allclose(np.linalg.norm(outs[1], axis=-1), 1.0, atol=1e-6)
    assert (outs[2] > 0).all()


def test_no_helpers_and_atomic_overwrite(controller, tmp_path):
    sk = _skeleton(torch.Generator().manual_seed(0))
    e3, e4 = torch.zeros(10, 0, 3, dtype=F64), torch.zeros(10, 0, 4, dtype=F64)
    poses = sk.from_relative(random_quat(10, J, generator=torch.Generator().manual_seed(1), dtype=F64))
    empty = LassoController(alpha=0.1).fit(poses, sk, e3, e4, e3 + 1, e3[0], e4[0], e3[0] + 1)
    path = tmp_path / "controller.onnx"
    path.write_bytes(b"stale")
    export_controller(empty.to_module(), path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["controller.onnx"]
    assert [o["shape"] for o in onnx_io_spec(path)["outputs"]] == [["N", 0, 3], ["N", 0, 4], ["N", 0, 3]]
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for n in (1, 5):
        outs = session.run(None, {"rotations": np.tile(np.array([0, 0, 0, 1], np.float32), (n, J, 1))})
        assert [o.shape for o in outs] == [(n, 0, 3), (n, 0, 4), (n, 0, 3)]
    with pytest.raises(TypeError, match="ControllerModule"):
        export_controller(torch.nn.Linear(2, 2), tmp_path / "x.onnx")


def test_no_exporter_metadata_and_no_build_paths(exported):
    """The file is the graph and the contract only: no stack traces, no source paths, no exporter doc strings."""
    from pathlib import Path

    import torchrig
    from torchrig.contract import ONNX_METADATA_KEYS

    data = exported.read_bytes()
    root = str(Path(torchrig.__file__).resolve().parents[1])
    for needle in (root, str(Path.home()), "site-packages", ".py:", 'File "', "Traceback", "pkg.torch"):
        assert needle.encode() not in data, needle
    model = onnx.load(str(exported))
    assert [p.key for p in model.metadata_props] == list(ONNX_METADATA_KEYS)
    assert model.producer_name == "torchrig" and "/" not in model.doc_string
    assert all(not n.doc_string and not n.metadata_props for n in model.graph.node)
    assert all(not n.doc_string for n in [*model.graph.input, *model.graph.output, *model.graph.initializer])
    assert not model.graph.value_info  # no exporter-annotated intermediate values either
    assert len(data) < 20_000  # J = 4, H = 3: the constants and ~60 nodes


def test_export_is_fast_for_a_character_sized_controller(tmp_path):
    """24 joints, 8 helpers, degree 2 ("joint"): P = 216 features, 72 targets; the export takes well under 1 s."""
    import time

    from torchrig.controller import ControllerModule
    from torchrig.controller.features import monomials

    g = torch.Generator().manual_seed(0)
    J24, H8 = 24, 8
    mono = monomials(J24, 2, "joint")
    P, T = mono.shape[0], 9 * H8
    coef = torch.randn(T, P, generator=g, dtype=F64) * (torch.rand(T, P, generator=g) < 0.1)
    module = ControllerModule(
        random_quat(J24, generator=g, dtype=F64), mono, torch.randn(P, generator=g, dtype=F64).abs() * 0.1,
        torch.rand(P, generator=g, dtype=F64) + 0.5, coef, torch.randn(T, generator=g, dtype=F64) * 0.1,
        torch.rand(T, generator=g, dtype=F64) * 0.1 + 0.01, torch.randn(H8, 3, generator=g, dtype=F64),
        random_quat(H8, generator=g, dtype=F64), torch.rand(H8, 3, generator=g, dtype=F64) + 0.5,
        feature_min=-torch.rand(P, dtype=F64), feature_max=torch.rand(P, dtype=F64),
    )  # fmt: skip
    start = time.perf_counter()
    export_controller(module, tmp_path / "controller.onnx")
    seconds = time.perf_counter() - start
    assert seconds < 1.0, seconds
    poses = random_quat(50, J24, generator=g)
    outs = ort.InferenceSession(str(tmp_path / "controller.onnx"), providers=["CPUExecutionProvider"]).run(
        None, {"rotations": poses.numpy()}
    )
    with torch.no_grad():
        ref = module.float()(poses)
    for got, want in zip(outs, ref, strict=True):
        np.testing.assert_allclose(got, want.numpy(), atol=2e-5, rtol=1e-5)
