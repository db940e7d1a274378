"""The benchmark's plots, from a benchmark summary: held-out error against the number of helpers.

- :func:`plot_error_vs_helpers`: the sweep (every method, one panel per sweep case);
- :func:`plot_versus`: the side-by-side comparison (torchrig's command and the peer per pose set, one panel per
  case).
"""

from __future__ import annotations

import math
from pathlib import Path

from torchrig.bench.methods import ROW_LABELS
from torchrig.bench.report import sweep_table
from torchrig.bench.versus import fidelity_rows, set_label

__all__ = ["save_figure", "plot_error_vs_helpers", "plot_versus"]


def save_figure(fig, path: str | Path, **savefig_kwargs) -> Path:
    """Write a matplotlib figure to ``path`` (its folder created) and close it; returns the path."""
    import matplotlib.pyplot as plt  # lazy: matplotlib (~1 s) only when a plot is written

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, **savefig_kwargs)
    plt.close(fig)
    return path


def _pyplot():
    import matplotlib  # lazy: matplotlib (~1 s) only where a plot is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_error_vs_helpers(summary: dict, path: str | Path) -> Path | None:
    """PNG: held-out RMSE (% of bbox diagonal) vs number of helpers, one panel per sweep case; None without data."""
    table = {c: t for c, t in sweep_table(summary).items() if t}
    if not table:
        return None
    plt = _pyplot()
    styles = {"nonrigid": ("C0", "o", "--"), "nonrigid_refined": ("C0", "o", "-"), "rigid": ("C1", "s", "--"),
              "rigid_refined": ("C1", "s", "-"), "dembones": ("C2", "^", "--"),
              "dembones_resolved": ("C2", "^", "-")}  # fmt: skip
    fig, axes = plt.subplots(1, len(table), figsize=(5.2 * len(table), 4.2), dpi=110, squeeze=False)
    for ax, (case, rows) in zip(axes[0], table.items(), strict=True):
        for row, pts in rows.items():
            hs = sorted(pts)
            color, marker, ls = styles.get(row, ("k", "x", "-"))
            ax.plot(hs, [pts[h] for h in hs], color=color, marker=marker, linestyle=ls, label=ROW_LABELS.get(row, row))
        ax.set_title(case)
        ax.set_xlabel("helper bones H")
        ax.set_ylabel("held-out RMSE (% of bbox diagonal)")
        ax.set_yscale("log")
        ax.set_xticks(sorted({h for pts in rows.values() for h in pts}))
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("Held-out error vs number of helpers (through each method's controller)")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_versus(summary: dict, path: str | Path) -> Path | None:
    """PNG: held-out RMSE % vs H per case of the comparison (random poses solid, clips dotted), torchrig and the
    peer; None without data."""
    fid = fidelity_rows(summary)
    cases = list(dict.fromkeys(f["case"] for f in fid))
    if not cases:
        return None
    plt = _pyplot()
    n = len(cases)
    cols = min(2, n)
    fig, axes = plt.subplots(math.ceil(n / cols), cols, figsize=(6 * cols, 4 * math.ceil(n / cols)), squeeze=False)
    hs = sorted({f["H"] for f in fid})
    for ax, c in zip(axes.flat, cases, strict=False):
        for key, color, label in (("torchrig", "tab:blue", "torchrig"), ("peer", "tab:red", "Dem Bones+LASSO+NNLS")):
            for s in dict.fromkeys(f["set"] for f in fid if f["case"] == c and f["set"] != "train"):
                pts = sorted((f["H"], f[key]) for f in fid if f["case"] == c and f["set"] == s and f[key] is not None)
                if pts:
                    ax.plot([x for x, _ in pts], [y for _, y in pts], "-o" if s == "test" else ":.", color=color,
                            label=f"{label}, {set_label(s)}")  # fmt: skip
        ax.set_title(c)
        ax.set_xlabel("helpers H")
        ax.set_ylabel("held-out RMSE, % of bbox diagonal")
        ax.set_xscale("log", base=2)
        ax.set_xticks(hs, [str(h) for h in hs])
        ax.set_xlim(min(hs) / 1.3, max(hs) * 1.3)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    fig.tight_layout()
    return save_figure(fig, path, dpi=90)
