"""Pictures of a run: the error over each clip's frames, and each joint's sampled range vs its clips' range.

Per-frame errors (:func:`frame_errors`) are the per-vertex distances ``e_ti = |p_ti - y_ti|`` of frame ``t``:
``rmse_t = sqrt(mean_i e_ti^2)`` and ``max_t = max_i e_ti``, in % of the rest mesh's bbox diagonal.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np

from torchrig.evaluate import vertex_errors
from torchrig.safepath import printable

__all__ = ["frame_errors", "plot_clip_errors", "plot_rom", "safe_name", "file_stems", "MAX_STEM"]


#: longest file-name stem made from an asset's name (file systems allow 255 bytes)
MAX_STEM = 64


def safe_name(name: str) -> str:
    """A file-name-safe form of a set name (``clip:Walk 1`` -> ``Walk_1``): ASCII letters, digits, ``-_.``,
    at most :data:`MAX_STEM` characters."""
    base = name.split(":", 1)[-1]
    out = "".join(c if (c.isascii() and c.isalnum()) or c in "-_." else "_" for c in base) or "clip"
    return out[:MAX_STEM]


def file_stems(names: list[str]) -> dict[str, str]:
    """A distinct :func:`safe_name` per name (case-insensitively: macOS and Windows fold case): a name whose safe
    form is already taken, or was cut, gets the first hex digits of its SHA-256 appended."""
    out: dict[str, str] = {}
    taken: set[str] = set()
    for name in names:
        stem = safe_name(name)
        if stem.casefold() in taken or len(name.split(":", 1)[-1]) > MAX_STEM:
            digest = hashlib.sha256(name.encode("utf-8", "surrogatepass")).hexdigest()
            stem = f"{stem[: MAX_STEM - 9]}_{digest[:8]}"
            k = 1
            while stem.casefold() in taken:  # two names with the same 32-bit digest prefix
                stem, k = f"{stem[: MAX_STEM - 9]}_{digest[k : k + 8]}", k + 1
        taken.add(stem.casefold())
        out[name] = stem
    return out


def frame_errors(predicted, target, bbox_diagonal: float) -> dict[str, list[float]]:
    """``{"rmse_pct": [T], "max_pct": [T]}`` of ``(T, V, 3)`` arrays (numpy or torch)."""
    e = vertex_errors(predicted, target) * (100.0 / bbox_diagonal)
    return {"rmse_pct": np.sqrt((e**2).mean(1)).tolist(), "max_pct": e.max(1).tolist()}


def plot_clip_errors(path: str | Path, name: str, fps: float, curves: dict[str, dict[str, list[float]]]) -> None:
    """A PNG of RMSE (solid) and max (dashed) error per frame, one colour per rig (``{"converted": ...,
    "LBS-only": ...}`` of :func:`frame_errors`), in % of the bbox diagonal against time in seconds."""
    import matplotlib  # lazy: matplotlib (~1 s) only where a plot is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.2), dpi=100)
    colors = {"converted": "tab:blue", "LBS-only": "tab:orange"}
    for label, c in curves.items():
        t = np.arange(len(c["rmse_pct"])) / fps
        color = colors.get(label)
        ax.plot(t, c["rmse_pct"], "-", color=color, label=f"{label} RMSE")
        ax.plot(t, c["max_pct"], "--", color=color, label=f"{label} max")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("error vs source, % of bbox diagonal")
    ax.set_title(f"{printable(name, 80)}: error per frame")  # a name from the asset: escaped, cut
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_rom(path: str | Path, limits: dict, sampled: dict[str, np.ndarray]) -> None:
    """A PNG per joint: the limits (bars), the range the training poses sample and the clips' range.

    Args:
        limits: the ``limits.json`` table (:func:`torchrig.sampling.rom.limits_table`).
        sampled: ``{"swing": (J,), "twist_min": (J,), "twist_max": (J,)}`` radians of the training poses
            (:func:`torchrig.sampling.rom.clip_ranges` of them).
    """
    import matplotlib  # lazy: matplotlib (~1 s) only where a plot is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    joints = limits["joints"]
    J = len(joints)
    deg = 180.0 / math.pi
    y = np.arange(J)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 1.8 + 0.32 * J), dpi=100, sharey=True)
    h = 0.26
    a1.barh(y - h, [r["swing_deg"] for r in joints], h, color="0.8", label="limit")
    a1.barh(y, np.asarray(sampled["swing"]) * deg, h, color="tab:blue", label="sampled (training)")
    if joints and "clip_swing_deg" in joints[0]:
        a1.barh(y + h, [r["clip_swing_deg"] for r in joints], h, color="tab:red", label="clips")
    a1.set_xlabel("max swing (deg)")
    a1.set_yticks(y, [r["name"] for r in joints], fontsize=7)
    a1.invert_yaxis()
    for r, yy in zip(joints, y, strict=True):
        a2.plot([r["twist_min_deg"], r["twist_max_deg"]], [yy - h, yy - h], color="0.7", lw=5, solid_capstyle="butt")
        if "clip_twist_min_deg" in r:
            a2.plot([r["clip_twist_min_deg"], r["clip_twist_max_deg"]], [yy + h, yy + h], color="tab:red", lw=3,
                    marker="|", markersize=8, solid_capstyle="butt")  # fmt: skip
    a2.plot(
        np.stack([np.asarray(sampled["twist_min"]) * deg, np.asarray(sampled["twist_max"]) * deg]),
        np.stack([y, y]),
        color="tab:blue",
        lw=3,
        solid_capstyle="butt",
    )
    a2.axvline(0, color="k", lw=0.5)
    a2.set_xlabel("twist range (deg): limit (grey), sampled (blue), clips (red)")
    margin = f", margin {limits['margin_deg']:g} deg" if limits.get("margin_deg") is not None else ""
    fig.suptitle(f"range of motion: rom={limits['rom']}{margin}", fontsize=10)
    fig.legend(*a1.get_legend_handles_labels(), loc="lower center", ncol=3, fontsize=8)
    fig.tight_layout(rect=(0, 0.45 / (1.8 + 0.32 * J), 1, 1))
    fig.savefig(path)
    plt.close(fig)
