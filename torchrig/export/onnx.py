"""ONNX export of the helper-bone controller (run-directory contract, docs/design.md section 4).

``controller.onnx`` is one self-contained file (no external data), ONNX opset :data:`OPSET` (18),
float32, with a dynamic batch ``N``:

- input ``rotations`` ``(N, J, 4)``: local joint rotations, xyzw, skin joint order;
- outputs ``helper_translation (N, H, 3)``, ``helper_rotation (N, H, 4)`` (unit xyzw) and
  ``helper_scale (N, H, 3)`` (positive): each helper node's local TRS.

``H = 0`` is supported (outputs ``(N, 0, .)``). The graph is produced by ``torch.onnx.export`` with
the dynamo exporter (``torch.export``-based, the default since torch 2.9 and the one that handles the
module's extra state; the TorchScript exporter does not), verified with ``onnx.checker`` and against
the contract's names and shapes, written to a temporary file and renamed into place. The model's
``metadata_props`` carry ``torchrig.joint_names``, ``torchrig.helper_names`` (JSON lists) and
``torchrig.version``.
"""

from __future__ import annotations

import copy
import json
import os
import warnings
from pathlib import Path

import torch

from torchrig.controller import ControllerModule

__all__ = ["OPSET", "INPUT_NAME", "OUTPUT_NAMES", "export_controller", "onnx_io_names", "onnx_io_spec"]

OPSET = 18
INPUT_NAME = "rotations"
OUTPUT_NAMES = ("helper_translation", "helper_rotation", "helper_scale")
_BATCH = "N"


def _version() -> str:
    import torchrig

    v = getattr(torchrig, "__version__", None)
    if v is None:
        from importlib.metadata import PackageNotFoundError, version

        try:
            v = version("torchrig")
        except PackageNotFoundError:
            v = "unknown"
    return str(v)


def _dims(value_info) -> list[int | str]:
    return [d.dim_param if d.dim_param else int(d.dim_value) for d in value_info.type.tensor_type.shape.dim]


def _check_contract(model, J: int, H: int) -> None:
    import onnx

    ins = [i.name for i in model.graph.input]
    outs = [o.name for o in model.graph.output]
    if ins != [INPUT_NAME] or outs != list(OUTPUT_NAMES):
        raise RuntimeError(f"export_controller: graph has inputs {ins} and outputs {outs}, expected "
                           f"[{INPUT_NAME!r}] and {list(OUTPUT_NAMES)}")  # fmt: skip
    expected = {INPUT_NAME: [J, 4], OUTPUT_NAMES[0]: [H, 3], OUTPUT_NAMES[1]: [H, 4], OUTPUT_NAMES[2]: [H, 3]}
    for vi in list(model.graph.input) + list(model.graph.output):
        dims = _dims(vi)
        if vi.type.tensor_type.elem_type != onnx.TensorProto.FLOAT:
            raise RuntimeError(f"export_controller: {vi.name} is not float32")
        if len(dims) != 3 or not isinstance(dims[0], str) or dims[1:] != expected[vi.name]:
            want = [_BATCH] + expected[vi.name]
            raise RuntimeError(f"export_controller: {vi.name} has shape {dims}, expected {want}")
    for init in model.graph.initializer:
        if init.data_location == onnx.TensorProto.EXTERNAL:
            raise RuntimeError(f"export_controller: initializer {init.name} uses external data")


def export_controller(module: ControllerModule, path: str | os.PathLike, opset: int = OPSET) -> None:
    """Write ``module`` as a single-file float32 ONNX model with a dynamic batch (module docstring).

    Args:
        module: the controller (any dtype, trainable or not; it is copied, not modified).
        path: destination ``.onnx`` file; written atomically (temp file in the same folder, then rename).
        opset: ONNX opset (default :data:`OPSET`).
    """
    import onnx

    if not isinstance(module, ControllerModule):
        raise TypeError(f"export_controller: expected a ControllerModule, got {type(module).__name__}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    m = copy.deepcopy(module).set_trainable(False).float().eval()
    J, H = m.num_joints, m.num_helpers
    example = m.rest_rotations.detach().expand(2, J, 4).clone()
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            warnings.simplefilter("ignore", DeprecationWarning)
            torch.onnx.export(
                m,
                (example,),
                str(tmp),
                input_names=[INPUT_NAME],
                output_names=list(OUTPUT_NAMES),
                opset_version=int(opset),
                dynamo=True,
                external_data=False,
                dynamic_shapes=({0: torch.export.Dim(_BATCH)},),
                verbose=False,
            )
        model = onnx.load(str(tmp), load_external_data=False)
        for vi in list(model.graph.input) + list(model.graph.output):  # one name for the batch dim everywhere
            d0 = vi.type.tensor_type.shape.dim[0]
            if d0.dim_param or not d0.HasField("dim_value"):
                d0.dim_param = _BATCH
        model.doc_string = (
            f"torchrig helper-bone controller: {INPUT_NAME} (N, {J}, 4) local joint rotations xyzw -> "
            f"helper_translation (N, {H}, 3), helper_rotation (N, {H}, 4) unit xyzw, helper_scale (N, {H}, 3)"
        )
        meta = {
            "torchrig.version": _version(),
            "torchrig.joint_names": json.dumps(list(m.info.get("joint_names", []))),
            "torchrig.helper_names": json.dumps(list(m.info.get("helper_names", []))),
        }
        del model.metadata_props[:]
        for k, v in meta.items():
            model.metadata_props.add(key=k, value=v)
        _check_contract(model, J, H)
        onnx.checker.check_model(model, full_check=True)
        onnx.save_model(model, str(tmp), save_as_external_data=False)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def onnx_io_spec(path: str | os.PathLike) -> dict[str, list[dict]]:
    """Inputs and outputs of an ONNX file: ``{"inputs": [{"name", "shape", "dtype"}], "outputs": [...]}``.

    ``shape`` lists ints and symbolic names (``"N"``); ``dtype`` is the ONNX type name (``"float32"``).
    """
    import onnx
    from onnx import helper

    model = onnx.load(str(path), load_external_data=False)

    def spec(vi) -> dict:
        dtype = helper.tensor_dtype_to_np_dtype(vi.type.tensor_type.elem_type).name
        return {"name": vi.name, "shape": _dims(vi), "dtype": dtype}

    inits = {i.name for i in model.graph.initializer}
    return {
        "inputs": [spec(v) for v in model.graph.input if v.name not in inits],
        "outputs": [spec(v) for v in model.graph.output],
    }


def onnx_io_names(path: str | os.PathLike) -> dict[str, list[str]]:
    """``{"inputs": [...], "outputs": [...]}``: the input and output names of an ONNX file (for ``rig.json``)."""
    s = onnx_io_spec(path)
    return {k: [v["name"] for v in s[k]] for k in ("inputs", "outputs")}
