"""Metrics of a converted rig against its source, and an error picture.

Errors are per-vertex Euclidean distances ``e_qi = |p_qi - y_qi|`` reported in the asset's units
and as a percentage of the rest mesh's bounding-box diagonal:
``rmse = sqrt(mean_qi e_qi^2)``, ``max = max_qi e_qi``, ``mean = mean_qi e_qi``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["vertex_errors", "error_metrics", "format_table", "render_error_png"]


def vertex_errors(predicted, target) -> np.ndarray:
    """Per-vertex error ``(Q, V)`` between ``(Q, V, 3)`` arrays (numpy or torch)."""
    p = np.asarray(_numpy(predicted), dtype=np.float64)
    y = np.asarray(_numpy(target), dtype=np.float64)
    if p.shape != y.shape or p.ndim != 3 or p.shape[-1] != 3:
        raise ValueError(f"vertex_errors: expected two (Q, V, 3) arrays of one shape, got {p.shape} and {y.shape}")
    return np.linalg.norm(p - y, axis=-1)


def error_metrics(predicted, target, bbox_diagonal: float) -> dict:
    """``{"poses", "rmse", "max", "mean", "rmse_pct", "max_pct", "mean_pct", "worst_pose"}``."""
    e = vertex_errors(predicted, target)
    rmse = float(np.sqrt(np.mean(e**2)))
    out = {
        "poses": int(e.shape[0]),
        "rmse": rmse,
        "max": float(e.max()),
        "mean": float(e.mean()),
        "worst_pose": int(np.argmax(np.sqrt(np.mean(e**2, axis=1)))),
    }
    for k in ("rmse", "max", "mean"):
        out[f"{k}_pct"] = 100.0 * out[k] / bbox_diagonal
    return out


def format_table(rows: dict[str, dict], title: str = "") -> str:
    """A readable fixed-width table of ``{pose_set: metrics}`` (or ``{method: metrics}``)."""
    head = f"{'set':<28}{'poses':>7}{'RMSE':>12}{'max':>12}{'mean':>12}{'RMSE %':>9}{'max %':>9}"
    lines = ([title] if title else []) + [head, "-" * len(head)]
    for name, m in rows.items():
        lines.append(
            f"{name:<28}{m['poses']:>7}{m['rmse']:>12.3e}{m['max']:>12.3e}{m['mean']:>12.3e}"
            f"{m['rmse_pct']:>9.3f}{m['max_pct']:>9.3f}"
        )
    return "\n".join(lines)


def _numpy(x):
    if hasattr(x, "detach"):
        return x.detach().cpu().numpy()
    return x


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
