"""torchrig.contract: the exported rig's names, shapes and keys, and the check every reader and writer uses."""

from __future__ import annotations

import subprocess
import sys

import pytest

from torchrig.contract import (
    ONNX_INPUT,
    ONNX_OUTPUTS,
    RIG_JSON_KEYS,
    check_onnx_io,
    node_layout,
    onnx_shapes,
)


def io(J="4", H="2", dtype="float32", batch="N"):
    ins = [{"name": ONNX_INPUT, "dtype": dtype, "shape": [batch, J, 4]}]
    outs = [
        {"name": n, "dtype": "float32", "shape": [batch, H, c]} for n, c in zip(ONNX_OUTPUTS, (3, 4, 3), strict=True)
    ]
    return ins, outs


def test_names_follow_the_design_doc():
    assert ONNX_INPUT == "rotations"
    assert ONNX_OUTPUTS == ("helper_translation", "helper_rotation", "helper_scale")
    assert onnx_shapes(24, 8) == {"rotations": ("N", 24, 4), "helper_translation": ("N", 8, 3),
                                  "helper_rotation": ("N", 8, 4), "helper_scale": ("N", 8, 3)}  # fmt: skip
    assert RIG_JSON_KEYS[:3] == ("joint_names", "helper_names", "helper_parents")
    layout = node_layout(3, 2)
    assert list(layout["joints"]) == [0, 1, 2] and list(layout["helpers"]) == [3, 4]
    assert (layout["root"], layout["mesh"]) == (5, 6)


def test_check_onnx_io_returns_fixed_dims_and_accepts_symbolic_ones():
    assert check_onnx_io(*io(4, 2)) == (4, 2)
    assert check_onnx_io(*io("J", "H")) == (None, None)
    assert check_onnx_io(*io(4, 2), num_joints=4, num_helpers=2) == (4, 2)
    assert check_onnx_io(*io(None, 0)) == (None, 0)


@pytest.mark.parametrize(
    "mutate,message",
    [
        (lambda i, o: i[0].update(name="quats"), "expected exactly one input 'rotations'"),
        (lambda i, o: i.append(dict(i[0], name="extra")), "expected exactly one input"),
        (lambda i, o: o.pop(), r"missing output\(s\) \['helper_scale'\]"),
        (lambda i, o: i[0].update(dtype="float64"), "'rotations' must be float32"),
        (lambda i, o: i[0].update(shape=[2, 4, 4]), "with a dynamic N"),
        (lambda i, o: i[0].update(shape=["N", 4, 3]), r"'rotations' must be float32 \(N, J, 4\)"),
        (lambda i, o: o[1].update(shape=["N", 2, 3]), r"'helper_rotation' must be float32 \(N, H, 4\)"),
        (lambda i, o: o[2].update(shape=["N", 3, 3]), r"the outputs disagree on the helper count H: \[2, 3\]"),
    ],
)
def test_check_onnx_io_refuses(mutate, message):
    ins, outs = io(4, 2)
    mutate(ins, outs)
    with pytest.raises(ValueError, match=message):
        check_onnx_io(ins, outs)


def test_expected_counts_are_enforced():
    with pytest.raises(ValueError, match=r"'rotations' must be float32 \(N, 5, 4\)"):
        check_onnx_io(*io(4, 2), num_joints=5)
    with pytest.raises(ValueError, match=r"'helper_translation' must be float32 \(N, 3, 3\)"):
        check_onnx_io(*io(4, 2), num_helpers=3)


def test_contract_imports_nothing():
    code = "import sys, torchrig.contract; print(','.join(m for m in ('numpy', 'torch', 'onnx') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == ""
