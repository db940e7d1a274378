"""Metrics of a converted rig against its source, and an error picture.

Errors are per-vertex Euclidean distances ``e_qi = |p_qi - y_qi|`` reported in the asset's units
and as a percentage of the rest mesh's bounding-box diagonal:
``rmse = sqrt(mean_qi e_qi^2)``, ``max = max_qi e_qi``, ``mean = mean_qi e_qi``.
"""

from __future__ import annotations

import numpy as np

from torchrig.errors import InputError

__all__ = ["vertex_errors", "error_metrics", "format_table"]


def vertex_errors(predicted, target) -> np.ndarray:
    """Per-vertex error ``(Q, V)`` between ``(Q, V, 3)`` arrays (numpy or torch)."""
    p = np.asarray(_numpy(predicted), dtype=np.float64)
    y = np.asarray(_numpy(target), dtype=np.float64)
    if p.shape != y.shape or p.ndim != 3 or p.shape[-1] != 3:
        raise InputError(f"vertex_errors: expected two (Q, V, 3) arrays of one shape, got {p.shape} and {y.shape}")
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
