"""Write ``rig.json``: what the exported rig is, for programs that load ``rig.glb`` + ``controller.onnx``.

Keys (docs/design.md section 4): ``joint_names``, ``helper_names``, ``helper_parents`` (joint names),
``max_influences``, ``onnx: {"inputs": [...], "outputs": [...]}`` (each ``{"name", "dtype",
"shape"}``, symbolic dimensions as strings), ``units``, ``source``, ``torchrig_version``, and
``warnings`` (e.g. the ``K > 4`` note).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torchrig
from torchrig.contract import RIG_JSON_KEYS
from torchrig.errors import InputError
from torchrig.export.gltf import influence_warning
from torchrig.portable import portable_source_info
from torchrig.rig import ConvertedRig

__all__ = ["write_rig_json", "read_onnx_io", "describe_onnx_io", "RIG_JSON_KEYS"]


def read_onnx_io(path: str | os.PathLike) -> dict[str, list[dict]]:
    """Inputs and outputs of an ONNX model: ``{"inputs": [{"name", "dtype", "shape"}], "outputs": [...]}``.

    ``shape`` lists ints for fixed dimensions and strings for symbolic ones (e.g. ``"N"``).
    """
    import onnx  # lazy: onnx (~1.6 s) only where a model is read; the runtime uses onnxruntime

    return describe_onnx_io(onnx.load(str(path), load_external_data=False))


def describe_onnx_io(model) -> dict[str, list[dict]]:
    """:func:`read_onnx_io` of an in-memory ``onnx.ModelProto``."""
    import onnx  # lazy: as in read_onnx_io

    inits = {i.name for i in model.graph.initializer}

    def describe(v) -> dict:
        t = v.type.tensor_type
        shape = [d.dim_param if d.dim_param else (d.dim_value if d.HasField("dim_value") else "?") for d in t.shape.dim]
        return {"name": v.name, "dtype": onnx.helper.tensor_dtype_to_np_dtype(t.elem_type).name, "shape": shape}

    return {
        "inputs": [describe(v) for v in model.graph.input if v.name not in inits],
        "outputs": [describe(v) for v in model.graph.output],
    }


def write_rig_json(
    path: str | os.PathLike,
    rig: ConvertedRig,
    onnx_io: dict | str | os.PathLike,
    units: str,
    source: dict | str,
    max_influences: int,
    warnings: list[str] | None = None,
    meshes: list[str] | None = None,
) -> dict:
    """Write ``rig.json`` atomically (temporary name, then rename) and return its content.

    Args:
        path: output path.
        rig: the exported rig (names, helper parents).
        onnx_io: ``{"inputs": [...], "outputs": [...]}`` or the ``controller.onnx`` path to read it from.
        units: the asset's length unit (e.g. ``"m"``, or ``"asset units"``).
        source: what was converted (JSON-serialisable).
        max_influences: ``K`` as written in ``rig.glb``.
        warnings: notes to carry (the ``K > 4`` note is added when missing).
        meshes: the names of the meshes in ``rig.glb``, in order, written as ``meshes`` (None: one mesh, no key).
    """
    if not isinstance(onnx_io, dict):
        onnx_io = read_onnx_io(onnx_io)
    if set(onnx_io) != {"inputs", "outputs"}:
        raise InputError(f"write_rig_json: onnx_io must have keys inputs and outputs, got {sorted(onnx_io)}")
    if int(max_influences) < 1:
        raise InputError(f"write_rig_json: max_influences must be >= 1, got {max_influences}")
    notes = list(warnings or [])
    note = influence_warning(int(max_influences))
    if note and note not in notes:
        notes.append(note)
    names = list(rig.skeleton.names)
    if isinstance(source, dict):  # a source path becomes its file name + SHA-256 (docs/design.md section 4)
        source = portable_source_info(source)
    content = {
        "joint_names": names,
        "helper_names": list(rig.helper_names),
        "helper_parents": [names[p] for p in rig.helper_parents.tolist()],
        "max_influences": int(max_influences),
        "onnx": {"inputs": list(onnx_io["inputs"]), "outputs": list(onnx_io["outputs"])},
        "units": str(units),
        "source": source,
        "torchrig_version": torchrig.__version__,
        "warnings": notes,
    }
    if meshes is not None:
        content["meshes"] = [str(m) for m in meshes]
    text = json.dumps(content, indent=2, allow_nan=False) + "\n"
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return content
