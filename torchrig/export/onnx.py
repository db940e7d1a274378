"""ONNX export of the helper-bone controller (run-directory contract, docs/design.md section 4).

``controller.onnx`` is one self-contained file (no external data), ONNX opset :data:`OPSET` (18),
float32, with a dynamic batch ``N`` (names and shapes in :mod:`torchrig.contract`):

- input ``rotations`` ``(N, J, 4)``: local joint rotations, xyzw, skin joint order;
- outputs ``helper_translation (N, H, 3)``, ``helper_rotation (N, H, 4)`` (unit xyzw) and
  ``helper_scale (N, H, 3)`` (positive): each helper node's local TRS.

The graph is written directly with ``onnx.helper`` (no tracing): it is the fixed computation of
:meth:`torchrig.controller.ControllerModule.forward`, node for node (equations in
:mod:`torchrig.controller` and :mod:`torchrig.controller.features`)::

    q = rotations / sqrt(|rotations|^2 + 1e-12)                 quat_normalize
    rel_j = L(conj(rest_j)) q_j                                  quaternion product as a 4x4 matrix
    u = rel[..., :3] * sign(rel_w) (w >= 0)                     relative_vector
    f = prod_k [u_flat, 1][monomials[:, k]]                      evaluate_monomials (Gather + ReduceProd)
    f = min(max(f, feature_min), feature_max)                    clamp to the training range
    y = ((f - mean) / std @ (coef * mask)^T + intercept) * target_std
    t = t0 + y_t;  q = normalize(L(q0) rotvec_to_quat(y_r));  s = s0 * exp(y_s)

``H = 0`` is supported (outputs ``(N, 0, .)``). The model carries no exporter metadata (no stack
traces, no source paths): its ``doc_string`` describes the contract and ``metadata_props`` carry
``torchrig.joint_names``, ``torchrig.helper_names`` (JSON lists) and ``torchrig.version``. It is
verified with ``onnx.checker`` (full check) and against the contract, written to a temporary file
and renamed into place.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import TensorProto, helper, numpy_helper

import torchrig
from torchrig.contract import (
    BATCH_DIM,
    ONNX_INPUT,
    ONNX_METADATA_KEYS,
    ONNX_OPSET,
    ONNX_OUTPUT_TAILS,
    ONNX_OUTPUTS,
    check_onnx_io,
)
from torchrig.controller import ControllerModule
from torchrig.errors import InputError
from torchrig.export.rig_json import describe_onnx_io, read_onnx_io

__all__ = ["OPSET", "INPUT_NAME", "OUTPUT_NAMES", "export_controller", "controller_graph", "onnx_io_names",
           "onnx_io_spec"]  # fmt: skip

OPSET = ONNX_OPSET
INPUT_NAME = ONNX_INPUT
OUTPUT_NAMES = ONNX_OUTPUTS
#: IR version written (the lowest that carries opset 18; read by every onnxruntime >= 1.14)
IR_VERSION = 8
_TARGETS = 9  # per helper: translation (3), rotation vector (3), log-scale (3)


def _version() -> str:
    return str(getattr(torchrig, "__version__", "unknown"))


def _left_matrix(a: np.ndarray) -> np.ndarray:
    """``(..., 4, 4)`` matrices ``L(a)`` with ``L(a) @ b = a * b`` (Hamilton product, xyzw; rotations.quat_multiply)."""
    x, y, z, w = np.moveaxis(a, -1, 0)
    rows = [[w, -z, y, x], [z, w, -x, y], [-y, x, w, z], [-x, -y, -z, w]]
    return np.stack([np.stack(r, -1) for r in rows], -2)


class _Graph:
    """Nodes and float32/int64 initializers of one graph, with generated names."""

    def __init__(self) -> None:
        self.nodes: list = []
        self.inits: list = []
        self._n = 0

    def const(self, name: str, value: np.ndarray | float | list[int]) -> str:
        arr = np.asarray(value)
        arr = arr.astype(np.int64) if arr.dtype.kind in "iu" else arr.astype(np.float32)
        self.inits.append(numpy_helper.from_array(arr, name))
        return name

    def op(self, op_type: str, *inputs: str, out: str | None = None, **attrs) -> str:
        self._n += 1
        out = out or f"{op_type.lower()}_{self._n}"
        self.nodes.append(helper.make_node(op_type, list(inputs), [out], name=f"{op_type}_{self._n}", **attrs))
        return out

    def slice(self, x: str, start: int, end: int, axis: int, out: str | None = None) -> str:
        k = self._n + 1
        s, e, a = (self.const(f"slice{k}_{n}", [v]) for n, v in (("start", start), ("end", end), ("axis", axis)))
        return self.op("Slice", x, s, e, a, out=out)

    def normalize(self, q: str, eps: str, axes: str, out: str | None = None) -> str:
        """``q / sqrt(sum(q^2, -1) + eps)`` (rotations.quat_normalize)."""
        ss = self.op("ReduceSum", self.op("Mul", q, q), axes, keepdims=1)
        return self.op("Div", q, self.op("Sqrt", self.op("Add", ss, eps)), out=out)

    def left_multiply(self, matrices: str, q: str, minus1: str) -> str:
        """``L @ q`` per quaternion: ``(K, 4, 4)`` constants times ``(N, K, 4)``."""
        col = self.op("Unsqueeze", q, minus1)
        return self.op("Squeeze", self.op("MatMul", matrices, col), minus1)


def controller_graph(module: ControllerModule):
    """The ``onnx.ModelProto`` of ``module`` (float32, opset :data:`OPSET`, dynamic batch; see module docstring)."""
    m = module
    J, H, P = m.num_joints, m.num_helpers, m.num_features

    def np64(t: torch.Tensor) -> np.ndarray:
        return t.detach().cpu().to(torch.float64).numpy()

    g = _Graph()
    minus1 = g.const("axis_last", [-1])
    if H == 0:  # (N, 0, .) outputs, still dependent on N
        g.slice(g.slice(ONNX_INPUT, 0, 0, 1), 0, 3, 2, out=ONNX_OUTPUTS[0])
        g.slice(ONNX_INPUT, 0, 0, 1, out=ONNX_OUTPUTS[1])
        g.slice(g.slice(ONNX_INPUT, 0, 0, 1), 0, 3, 2, out=ONNX_OUTPUTS[2])
    else:
        eps = g.const("eps", 1e-12)
        # features: relative_vector, then the monomials of [u, 1]
        rest = np64(m.rest_rotations)
        conj = np.concatenate([-rest[:, :3], rest[:, 3:]], -1)
        q = g.normalize(ONNX_INPUT, eps, minus1)
        rel = g.left_multiply(g.const("rest_conj_left", _left_matrix(conj)), q, minus1)  # (N, J, 4)
        negative = g.op("Less", g.slice(rel, 3, 4, 2), g.const("zero", 0.0))
        sign = g.op("Where", negative, g.const("minus_one", -1.0), g.const("one", 1.0))
        u = g.op("Mul", g.slice(rel, 0, 3, 2), sign)  # (N, J, 3), w >= 0
        base = g.op("Reshape", u, g.const("base_shape", [0, 3 * J]))
        padded = g.op("Pad", base, g.const("pad", [0, 0, 0, 1]), g.const("pad_value", 1.0))  # (N, 3J + 1)
        gathered = g.op("Gather", padded, g.const("monomials", m.monomials.cpu().numpy()), axis=1)  # (N, P, d)
        f = g.op("ReduceProd", gathered, g.const("axis_2", [2]), keepdims=0)  # (N, P)
        f = g.op("Min", g.op("Max", f, g.const("feature_min", np64(m.feature_min))), g.const("feature_max",
                 np64(m.feature_max)))  # fmt: skip
        z = g.op("Div", g.op("Sub", f, g.const("feature_mean", np64(m.feature_mean))),
                 g.const("feature_std", np64(m.feature_std)))  # fmt: skip
        coef_t = np64(m.effective_coef()).T.reshape(P, _TARGETS * H)
        y = g.op("Add", g.op("MatMul", z, g.const("coef_t", coef_t)), g.const("intercept", np64(m.intercept)))
        y = g.op("Mul", y, g.const("target_std", np64(m.target_std)))
        y = g.op("Reshape", y, g.const("target_shape", [0, H, _TARGETS]))  # (N, H, 9)
        # decode_targets
        g.op("Add", g.const("rest_t", np64(m.helper_rest_translation)), g.slice(y, 0, 3, 2), out=ONNX_OUTPUTS[0])
        v = g.slice(y, 3, 6, 2)  # rotation vector; rotvec_to_quat with its Taylor branch near 0
        t2 = g.op("ReduceSum", g.op("Mul", v, v), minus1, keepdims=1)
        small = g.op("Less", t2, g.const("small", 1e-8))
        one = g.const("one_f", 1.0)
        t = g.op("Sqrt", g.op("Where", small, one, t2))
        half_t = g.op("Mul", t, g.const("half", 0.5))
        taylor_sinc = g.op("Sub", g.const("half_b", 0.5), g.op("Div", t2, g.const("c48", 48.0)))
        half_sinc = g.op("Where", small, taylor_sinc, g.op("Div", g.op("Sin", half_t), t))
        taylor_cos = g.op("Sub", one, g.op("Div", t2, g.const("c8", 8.0)))
        cos = g.op("Where", small, taylor_cos, g.op("Cos", half_t))
        p = g.op("Concat", g.op("Mul", v, half_sinc), cos, axis=-1)  # (N, H, 4)
        qh = g.left_multiply(g.const("rest_q_left", _left_matrix(np64(m.helper_rest_rotation))), p, minus1)
        g.normalize(qh, eps, minus1, out=ONNX_OUTPUTS[1])
        g.op("Mul", g.const("rest_s", np64(m.helper_rest_scale)), g.op("Exp", g.slice(y, 6, 9, 2)),
             out=ONNX_OUTPUTS[2])  # fmt: skip

    inputs = [helper.make_tensor_value_info(ONNX_INPUT, TensorProto.FLOAT, [BATCH_DIM, J, 4])]
    outputs = [helper.make_tensor_value_info(n, TensorProto.FLOAT, [BATCH_DIM, H, c]) for n, c in
               ONNX_OUTPUT_TAILS.items()]  # fmt: skip
    graph = helper.make_graph(g.nodes, "torchrig_controller", inputs, outputs, initializer=g.inits)
    model = helper.make_model(
        graph,
        opset_imports=[helper.make_opsetid("", OPSET)],
        ir_version=IR_VERSION,
        producer_name="torchrig",
        producer_version=_version(),
        doc_string=(
            f"torchrig helper-bone controller: {ONNX_INPUT} (N, {J}, 4) local joint rotations xyzw -> "
            f"helper_translation (N, {H}, 3), helper_rotation (N, {H}, 4) unit xyzw, helper_scale (N, {H}, 3)"
        ),
    )
    values = (
        _version(),
        json.dumps(list(m.info.get("joint_names", []))),
        json.dumps(list(m.info.get("helper_names", []))),
    )
    for k, v in zip(ONNX_METADATA_KEYS, values, strict=True):
        model.metadata_props.add(key=k, value=v)
    return model


def export_controller(module: ControllerModule, path: str | os.PathLike, opset: int = OPSET) -> None:
    """Write ``module`` as a single-file float32 ONNX model with a dynamic batch (module docstring).

    Args:
        module: the controller (any dtype, trainable or not; it is read, not modified).
        path: destination ``.onnx`` file; written atomically (temp file in the same folder, then rename).
        opset: ONNX opset; only :data:`OPSET` is written (the graph uses opset-18 operator signatures).
    """
    if not isinstance(module, ControllerModule):
        raise TypeError(f"export_controller: expected a ControllerModule, got {type(module).__name__}")
    if int(opset) != OPSET:
        raise InputError(f"export_controller: opset {opset} is not supported, only {OPSET}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model = controller_graph(module)
    io = describe_onnx_io(model)
    try:
        check_onnx_io(io["inputs"], io["outputs"], module.num_joints, module.num_helpers)
    except ValueError as e:  # the writer itself is wrong: not a user error
        raise RuntimeError(f"export_controller: {e}") from None
    onnx.checker.check_model(model, full_check=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        onnx.save_model(model, str(tmp), save_as_external_data=False)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def onnx_io_spec(path: str | os.PathLike) -> dict[str, list[dict]]:
    """Inputs and outputs of an ONNX file: ``{"inputs": [{"name", "dtype", "shape"}], "outputs": [...]}``.

    ``shape`` lists ints and symbolic names (``"N"``); ``dtype`` is the numpy type name (``"float32"``).
    The same as :func:`torchrig.export.rig_json.read_onnx_io` (what ``rig.json`` records).
    """
    return read_onnx_io(path)


def onnx_io_names(path: str | os.PathLike) -> dict[str, list[str]]:
    """``{"inputs": [...], "outputs": [...]}``: the input and output names of an ONNX file (for ``rig.json``)."""
    s = onnx_io_spec(path)
    return {k: [v["name"] for v in s[k]] for k in ("inputs", "outputs")}
