"""Write ``report/viewer.html`` and its data: each clip's source vertices and vertex errors, baked per frame.

Layout (all paths relative to ``report/``)::

    viewer.html                  the page (three.js, no network; see vendor/README.md)
    vendor/three-viewer.min.js   three.js subset + GLTFLoader + OrbitControls, MIT (vendor/LICENSE-three.txt)
    viewer/index.json            {"rig": "../export/rig.glb", "num_vertices", "bbox_diagonal", "faces" (F, 3),
                                  "rest_vertices" (V, 3), "clips": [{"name", "frames", "fps", "file", "max_error"}]}
    viewer/clip_<k>.bin          float32: source vertices (T, V, 3) then vertex errors (T, V), little-endian

The converted rig is ``export/rig.glb`` itself, skinned by three.js, its helper bones driven by the baked
helper channels of the clip's animation in ``rig.glb`` (written by the export). The page fetches files,
which browsers refuse from ``file://``: serve the run directory (``torchrig view RUN_DIR``, or
``python -m http.server`` in it) and open ``http://localhost:8000/report/viewer.html``.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from torchrig.errors import InputError

__all__ = ["write_viewer", "VENDOR_FILES"]

_HERE = Path(__file__).resolve().parent
VENDOR_FILES = ("three-viewer.min.js", "LICENSE-three.txt")


def write_viewer(
    report_dir: str | Path,
    clips: dict[str, tuple[np.ndarray, np.ndarray]],
    faces: np.ndarray,
    rest_vertices: np.ndarray,
    bbox_diagonal: float,
    fps: float,
) -> Path | None:
    """Write the viewer into ``report_dir``; returns ``viewer.html`` (None when there is no clip to play).

    Args:
        clips: name -> (source vertices ``(T, V, 3)``, per-vertex error of the converted rig ``(T, V)``).
        faces: ``(F, 3)`` triangles; rest_vertices: ``(V, 3)``; fps: frames per second of the clips.
    """
    if not clips:
        return None
    report_dir = Path(report_dir)
    data = report_dir / "viewer"
    data.mkdir(parents=True, exist_ok=True)
    vendor = report_dir / "vendor"
    vendor.mkdir(exist_ok=True)
    for f in VENDOR_FILES:
        shutil.copyfile(_HERE / "vendor" / f, vendor / f)
    shutil.copyfile(_HERE / "viewer.html", report_dir / "viewer.html")
    entries = []
    V = int(rest_vertices.shape[0])
    for k, (name, (verts, err)) in enumerate(clips.items()):
        verts = np.asarray(verts, dtype="<f4")
        err = np.asarray(err, dtype="<f4")
        if verts.ndim != 3 or verts.shape[1:] != (V, 3) or err.shape != verts.shape[:2]:
            raise InputError(
                f"write_viewer: clip {name!r}: expected (T, {V}, 3) and (T, {V}), got {verts.shape}, {err.shape}"
            )
        file = f"clip_{k}.bin"
        (data / file).write_bytes(verts.tobytes() + err.tobytes())
        entries.append({
            "name": name, "frames": int(verts.shape[0]), "fps": float(fps), "file": f"viewer/{file}",
            "max_error": max(float(err.max()), 1e-12),
        })  # fmt: skip
    index = {
        "rig": "../export/rig.glb",
        "num_vertices": V,
        "bbox_diagonal": float(bbox_diagonal),
        "faces": np.asarray(faces, dtype=np.int64).tolist(),
        "rest_vertices": np.round(np.asarray(rest_vertices, dtype=np.float64), 7).tolist(),
        "clips": entries,
    }
    (data / "index.json").write_text(json.dumps(index))
    return report_dir / "viewer.html"
