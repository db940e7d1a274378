"""Write the whole export directory (``rig.glb``, ``controller.onnx``, ``rig.json``) atomically.

Everything is written into a temporary directory next to ``export_dir``, checked (the ONNX
contract against the rig; optionally the standalone runtime against the in-memory rig), and only
then renamed into place: a reader never sees a half-written export directory.
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch import nn

from torchrig.contract import EXPORT_FILES, ONNX_OUTPUT_TAILS, ONNX_OUTPUTS, MeshPart, check_onnx_io
from torchrig.errors import InputError
from torchrig.export.gltf import write_rig_glb
from torchrig.export.rig_json import read_onnx_io, write_rig_json
from torchrig.rig import ConvertedRig
from torchrig.rotations import random_quat
from torchrig.runtime import OnnxController, RuntimeRig

__all__ = ["write_export", "check_onnx_contract", "probe_controller", "verify_export"]

log = logging.getLogger(__name__)


def check_onnx_contract(io: dict, num_joints: int, num_helpers: int, where: str = "controller.onnx") -> None:
    """Raise a ValueError unless ``io`` (see :func:`read_onnx_io`) is the docs/design.md section 4 contract
    (:func:`torchrig.contract.check_onnx_io`): input ``rotations`` float32 ``(N, J, 4)``, outputs
    ``helper_translation (N, H, 3)``, ``helper_rotation (N, H, 4)``, ``helper_scale (N, H, 3)``, dynamic ``N``.

    Dimensions the exporter left symbolic (other than ``N``) are accepted here; :func:`probe_controller`
    checks them by running the model."""
    try:
        check_onnx_io(io["inputs"], io["outputs"], num_joints, num_helpers)
    except ValueError as e:
        raise InputError(f"{where}: {e}") from None


def probe_controller(onnx_path: Path, num_joints: int, num_helpers: int) -> None:
    """Run the controller on batches of 1 and 3 rest-like poses; raise a ValueError on wrong output shapes."""
    controller = OnnxController(onnx_path)
    if controller.num_helpers is None:
        controller.num_helpers = num_helpers
    for n in (1, 3):
        r = np.zeros((n, num_joints, 4), dtype=np.float32)
        r[..., 3] = 1.0
        for name, out in zip(ONNX_OUTPUTS, controller(r), strict=True):
            c = ONNX_OUTPUT_TAILS[name]
            if out.shape != (n, num_helpers, c):
                raise InputError(
                    f"{onnx_path}: {name!r} has shape {out.shape} for {n} poses, expected {(n, num_helpers, c)}"
                )


def _fill_helper_tracks(animations: dict[str, dict], onnx_path: Path, num_helpers: int) -> dict[str, dict]:
    """Clips lacking helper tracks get them from the exported controller (as an engine would)."""
    if not num_helpers:
        return animations
    controller = None
    out = {}
    for name, clip in animations.items():
        clip = dict(clip)
        missing = [k for k in ONNX_OUTPUTS if k not in clip]
        if missing:
            controller = controller or OnnxController(onnx_path)
            rot = clip["rotations"]
            rot = rot.detach().cpu().numpy() if isinstance(rot, torch.Tensor) else np.asarray(rot)
            for k, v in zip(ONNX_OUTPUTS, controller(rot), strict=True):
                clip.setdefault(k, v)
        out[name] = clip
    return out


def verify_export(rig: ConvertedRig, glb: Path, onnx: Path, num_poses: int = 4, seed: int = 0) -> float:
    """Max vertex distance, as a fraction of the rest bbox diagonal, between the standalone runtime on
    the files and ``rig.deform`` with the controller's helper TRS, on the rest pose and random poses."""
    rt = RuntimeRig.load(glb, onnx)
    rig64 = rig.to(torch.float64)
    g = torch.Generator().manual_seed(seed)
    J = rig.skeleton.num_joints
    poses = torch.cat([rig64.skeleton.rest_pose(1), random_quat(num_poses - 1, J, generator=g, dtype=torch.float64)])
    t, q, s = (torch.from_numpy(x).double() for x in rt.predict_helpers(poses.numpy()))
    with torch.no_grad():
        ref = rig64.deform(poses, t, q, s).numpy()
    got = rt.deform(poses.numpy(), t.numpy(), q.numpy(), s.numpy())
    diag = float(np.linalg.norm(ref[0].max(0) - ref[0].min(0))) or 1.0
    return float(np.abs(got - ref).max() / diag)


def write_export(
    export_dir: str | os.PathLike,
    rig: ConvertedRig,
    controller_module: nn.Module,
    source: dict,
    units: str = "asset units",
    animations: dict[str, dict] | None = None,
    *,
    export_onnx: Callable[[nn.Module, Path], object] | None = None,
    verify: bool = True,
    tolerance: float = 1e-4,
    meshes: list[MeshPart] | None = None,
) -> dict[str, Path]:
    """Write ``export_dir/{rig.glb, controller.onnx, rig.json}`` atomically.

    Args:
        export_dir: the export directory (replaced whole if it exists).
        rig: the converted rig.
        controller_module: the controller, exported with ``export_onnx``.
        source: what was converted (for ``rig.json``).
        units: the asset's length unit.
        animations: clips to bake into ``rig.glb`` (see :func:`write_rig_glb`); clips without helper
            tracks get them from the exported controller.
        export_onnx: ``(module, path)`` writer (default :func:`torchrig.export.onnx.export_controller`).
        verify: check the standalone runtime on the written files against ``rig.deform``.
        tolerance: allowed runtime-vs-rig error, as a fraction of the rest bbox diagonal.
        meshes: the source's meshes (ranges of the rig's vertices and faces): one mesh node each in
            ``rig.glb``, their names in ``rig.json`` ``meshes`` when there are several (default: one mesh).

    Returns:
        ``{"glb": .../rig.glb, "onnx": .../controller.onnx, "json": .../rig.json}`` (final paths).
    """
    if export_onnx is None:
        from torchrig.export.onnx import export_controller as export_onnx  # lazy: imports onnx (~1.6 s)
    export_dir = Path(export_dir)
    export_dir.parent.mkdir(parents=True, exist_ok=True)
    J, H = rig.skeleton.num_joints, rig.num_helpers
    tmp = Path(tempfile.mkdtemp(prefix=f".{export_dir.name}.tmp-", dir=export_dir.parent))
    try:
        onnx_path, glb_path, json_path = (tmp / EXPORT_FILES[k] for k in ("onnx", "glb", "json"))
        export_onnx(controller_module, onnx_path)
        io = read_onnx_io(onnx_path)
        check_onnx_contract(io, J, H, str(onnx_path.name))
        probe_controller(onnx_path, J, H)
        if animations:
            animations = _fill_helper_tracks(animations, onnx_path, H)
        warnings = write_rig_glb(glb_path, rig, animations, meshes=meshes)
        names = [p.name for p in meshes] if meshes and len(meshes) > 1 else None
        write_rig_json(json_path, rig, io, units, source, rig.max_influences, warnings, meshes=names)
        if verify:
            err = verify_export(rig, glb_path, onnx_path)
            if not err <= tolerance:
                raise RuntimeError(
                    f"write_export: the exported files disagree with the in-memory rig by {err:.3g} of the bbox "
                    f"diagonal (tolerance {tolerance:g})"
                )
            log.info("export verified: runtime vs rig max error %.3g of the bbox diagonal", err)
        # swap into place: old -> trash, tmp -> export_dir, drop trash
        trash = None
        if export_dir.exists():
            trash = Path(tempfile.mkdtemp(prefix=f".{export_dir.name}.old-", dir=export_dir.parent))
            os.rename(export_dir, trash / export_dir.name)
        try:
            os.rename(tmp, export_dir)
        except OSError:
            if trash is not None:
                os.rename(trash / export_dir.name, export_dir)
            raise
        if trash is not None:
            shutil.rmtree(trash, ignore_errors=True)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return {k: export_dir / name for k, name in EXPORT_FILES.items()}
