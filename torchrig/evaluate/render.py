"""The error picture: a mesh coloured by vertex error in % of the bbox diagonal, source beside converted."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from torchrig.evaluate.metrics import _numpy

__all__ = ["render_error_png"]


def _draw(ax, verts2d: np.ndarray, depth: np.ndarray, faces: np.ndarray, rgb: np.ndarray, shade: np.ndarray):
    from matplotlib.collections import PolyCollection  # lazy: matplotlib (~1 s) only for the PNG

    order = np.argsort(depth[faces].mean(1))  # painter's algorithm: far faces first
    colors = np.clip(rgb[order] * shade[order, None], 0, 1)
    ax.add_collection(PolyCollection(verts2d[faces[order]], facecolors=colors, edgecolors="none"))
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.axis("off")


def render_error_png(
    path: str | Path,
    source_vertices,
    converted_vertices,
    faces,
    rest_vertices,
    title: str = "",
    unit_scale: float = 1.0,
    unit_label: str = "vertex error",
) -> Path:
    """Source (grey) and converted (coloured by per-vertex error) meshes side by side, as a PNG.

    Args:
        source_vertices, converted_vertices: ``(V, 3)`` the same pose from both rigs.
        faces: ``(F, 3)``.
        rest_vertices: ``(V, 3)`` rest mesh; its principal axes fix the view (largest two on screen).
        unit_scale: divide errors by this for the colour bar (e.g. the bbox diagonal / 100 for %).
        unit_label: the colour bar's label.
    """
    import matplotlib  # lazy: matplotlib (~1 s) only for this PNG; metrics need numpy alone

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import cm
    from matplotlib.colors import Normalize

    src = np.asarray(_numpy(source_vertices), dtype=np.float64)
    cvt = np.asarray(_numpy(converted_vertices), dtype=np.float64)
    faces = np.asarray(_numpy(faces), dtype=np.int64)
    rest = np.asarray(_numpy(rest_vertices), dtype=np.float64)
    err = np.linalg.norm(cvt - src, axis=-1) / unit_scale
    centre = rest.mean(0)
    _, _, axes = np.linalg.svd(rest - centre, full_matrices=False)  # rows: principal axes
    light = np.array([0.3, 0.4, 1.0]) / np.linalg.norm([0.3, 0.4, 1.0])

    fig, (a0, a1) = plt.subplots(1, 2, figsize=(11, 5.5), dpi=110)
    norm = Normalize(vmin=0.0, vmax=max(float(err.max()), 1e-12))
    for ax, v, face_rgb in (
        (a0, src, np.full((len(faces), 3), 0.75)),
        (a1, cvt, cm.YlOrRd(norm(err[faces].mean(1)))[:, :3]),
    ):
        p = (v - centre) @ axes.T  # screen x, y = the two largest axes, depth = the third
        n = np.cross(p[faces[:, 1]] - p[faces[:, 0]], p[faces[:, 2]] - p[faces[:, 0]])
        n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-30
        shade = 0.35 + 0.65 * np.abs(n @ light)
        _draw(ax, p[:, :2], p[:, 2], faces, face_rgb, shade)
    a0.set_title("source rig")
    a1.set_title("converted rig (error)")
    fig.colorbar(cm.ScalarMappable(norm=norm, cmap="YlOrRd"), ax=a1, fraction=0.04, label=unit_label)
    if title:
        fig.suptitle(title)
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, bbox_inches="tight")
    plt.close(fig)
    tmp.replace(path)
    return path
