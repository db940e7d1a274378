"""Scaling curves of the SSDS fit: wall time against V, Q, J and H, one axis at a time, with log-log slopes.

What one point measures: :meth:`torchrig.fit.ssds.SSDSFitter.fit` (the ``fit`` stage of the pipeline,
data preparation included, sampling and evaluation excluded) on a synthetic case, with the pipeline's
default fit settings except ``max_rounds_per_helper = 1`` and ``replace_min_gain = None`` (every helper kept): one
helper is inserted after every round, so every fit runs exactly ``H + 1`` rounds (``H`` insertions, then one round
at the full budget) and the work per point does not depend on when the loss happens to stall. Reported per point:
the whole fit's seconds, the data preparation's, and the mean seconds per round (``(fit - prepare) / rounds``).

The synthetic case (:func:`synthetic_case`): a closed tube of ``V`` vertices along a chain of ``J``
joints (swing cone 45 degrees, twist +-30), skinned by DQS with distance-to-bone weights (<= 4
influences), deformed in ``Q`` random in-limit poses. The axes vary one at a time around the mid
point (``V = 4000, Q = 400, J = 20, H = 4`` by default); the slope of an axis is the least-squares
slope of ``log(seconds)`` on ``log(value)``.

Run: ``python scripts/bench_scaling.py [--device cuda] [--threads 1] [--quick]`` (writes a JSON file,
a PNG plot and, with ``--out``, a Markdown section between ``<!-- scaling:begin -->`` and
``<!-- scaling:end -->`` markers, :func:`torchrig.bench.report.splice`).
"""

from __future__ import annotations

import gc
import math
import os
import time
from pathlib import Path

import numpy as np
import torch

from torchrig.bench.machine import machine_info
from torchrig.bench.plots import save_figure
from torchrig.deformers import DQSDeformer
from torchrig.demo_meshes import segment_weights, tube
from torchrig.errors import InputError
from torchrig.fit.ssds import SSDSFitter
from torchrig.fit.ssds_config import SSDSConfig
from torchrig.sampling import random_poses
from torchrig.skeleton import JointLimits, Skeleton
from torchrig.skinned_mesh import SkinnedMesh

__all__ = ["AXES", "MID", "synthetic_case", "time_fit", "run_scaling", "slopes", "render_markdown", "plot_scaling"]

#: the mid point every axis varies around
MID = {"V": 4000, "Q": 400, "J": 20, "H": 4}
#: default values of each axis
AXES = {
    "V": [1000, 2000, 4000, 8000, 16000, 32000, 64000],
    "Q": [100, 200, 400, 1000, 2000],
    "J": [5, 10, 20, 40, 60],
    "H": [1, 2, 4, 8, 16],
}
#: the name of the generated section in a document (:func:`torchrig.bench.report.splice`)
SECTION = "scaling"


def synthetic_case(V: int, J: int, seed: int = 0):
    """A DQS tube of about ``V`` vertices on a chain of ``J`` joints (see the module docstring)."""
    sections = max(8, int(round(math.sqrt(V / 4.0))))
    caps = 2
    rings = max(2, int(round((V - 2 - 2 * caps * sections) / sections)))
    length = 2.0
    x = np.linspace(0.0, length, rings)
    v, f = tube(np.stack([x, 0 * x, 0 * x], 1), 0.12, sections=sections, caps=caps)
    bone = length / J
    pos = np.stack([np.arange(J) * bone, np.zeros(J), np.zeros(J)], 1)
    idx, val = segment_weights(v, pos, pos + np.array([bone, 0.0, 0.0]), sigma=0.15 * bone)
    t = torch.as_tensor(pos, dtype=torch.float64)
    t[1:] = t[1:] - t[:-1]
    names = [f"j{i}" for i in range(J)]
    sk = Skeleton(names, list(range(-1, J - 1)), t, torch.tensor([[0.0, 0, 0, 1]] * J, dtype=torch.float64))
    rad = math.pi / 180
    sk.limits = JointLimits(
        sk.limits.twist_axis,
        torch.full((J,), 45 * rad, dtype=torch.float64),
        torch.full((J,), -30 * rad, dtype=torch.float64),
        torch.full((J,), 30 * rad, dtype=torch.float64),
    )
    mesh = SkinnedMesh(skeleton=sk, bind_vertices=torch.from_numpy(v), faces=torch.from_numpy(f),
                       weight_indices=torch.from_numpy(idx), weight_values=torch.from_numpy(val))  # fmt: skip
    src = DQSDeformer(mesh)
    src.name = f"scaling_V{V}_J{J}"
    return src.to(torch.float32)


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def time_fit(V: int, Q: int, J: int, H: int, device: str = "cpu", threads: int = 1, seed: int = 0) -> dict:
    """Time one SSDS fit of the synthetic case; ``{"V", "Q", "J", "H", "vertices", "seconds", ...}``."""
    src = synthetic_case(V, J, seed)
    poses = random_poses(src.skeleton, Q, seed=seed + 1).to(torch.float32)
    with torch.no_grad():
        targets = src.deform(poses)
    cfg = SSDSConfig(
        max_helpers=H,
        max_rounds_per_helper=1,
        max_rounds=H + 3,
        replace_min_gain=None,
        device=device,
        num_threads=threads,
    )
    gc.collect()
    _sync(device)
    t0, c0 = time.perf_counter(), time.process_time()
    fitter = SSDSFitter(cfg, callbacks=[]).fit(src, poses, targets)
    _sync(device)
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    prepare = float(fitter.stage_seconds_.get("prepare", 0.0))
    rounds = len(fitter.history_)
    out = {
        "V": V, "Q": Q, "J": J, "H": H, "vertices": src.num_vertices, "rounds": rounds,
        "helpers": int(fitter.rig_.num_helpers), "seconds": seconds, "cpu_seconds": cpu, "prepare_seconds": prepare,
        "seconds_per_round": (seconds - prepare) / max(rounds, 1),
        "train_rmse_pct": float(fitter.history_[-1]["rmse_pct_bbox"]) if rounds else float("nan"),
    }  # fmt: skip
    del fitter, targets, src
    gc.collect()
    return out


def slopes(points: dict[str, list[dict]], key: str = "seconds") -> dict[str, float]:
    """Least-squares slope of ``log(key)`` against ``log(axis value)`` per axis (``vertices`` for V)."""
    out = {}
    for axis, pts in points.items():
        if len(pts) < 2:
            continue
        x = np.log([p["vertices"] if axis == "V" else p[axis] for p in pts])
        y = np.log([max(p[key], 1e-12) for p in pts])
        out[axis] = float(np.polyfit(x, y, 1)[0])
    return out


def run_scaling(
    axes: dict[str, list[int]] | None = None,
    mid: dict[str, int] | None = None,
    device: str = "cpu",
    threads: int = 1,
    repeats: int = 1,
    log=print,
) -> dict:
    """Time every point of ``axes`` (default :data:`AXES`) around ``mid`` (default :data:`MID`).

    Each axis is swept on its own, its mid point included (timed again per axis, so a change of the
    machine's load between axes does not bend a curve); each point is the fastest of ``repeats`` fits.

    Returns ``{"points": {axis: [point, ...]}, "slopes", "slopes_per_round", "mid", "device", "threads",
    "wall_seconds", "machine"}``.
    """
    axes = dict(AXES if axes is None else axes)
    mid = dict(MID if mid is None else mid)
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError("run_scaling: --device cuda asked for, but torch sees no CUDA device")
    if threads:
        torch.set_num_threads(threads)
    machine = machine_info(threads)
    t_all = time.perf_counter()
    small = {k: max(2, v // 8) if k in ("V", "Q") else min(v, 3) for k, v in mid.items()}
    time_fit(**{**small, "V": 200, "H": 1}, device=device, threads=threads)  # warm-up (kernels, allocator)
    if int(repeats) != repeats or repeats < 1:
        raise InputError(f"run_scaling: repeats must be an integer >= 1, got {repeats!r}")
    for axis in axes:
        if axis not in mid:
            raise InputError(f"run_scaling: unknown axis {axis!r}; valid: {', '.join(mid)}")
    # one CPU thread: the process's CPU time is the fit's work, whatever else shares the cores; a GPU: wall time
    measure = "cpu_seconds" if not device.startswith("cuda") and threads == 1 else "seconds"
    points: dict[str, list[dict]] = {}
    for axis, values in axes.items():
        points[axis] = []
        for value in values:
            args = dict(mid, **{axis: int(value)})
            runs = [time_fit(**args, device=device, threads=threads) for _ in range(int(repeats))]
            p = dict(min(runs, key=lambda r: r[measure]), repeats=[r[measure] for r in runs])
            p["measure_seconds"] = p[measure]
            p["measure_per_round"] = p[measure] * p["seconds_per_round"] / max(p["seconds"], 1e-12)
            log(f"{axis}={value}: V={p['vertices']} Q={p['Q']} J={p['J']} H={p['H']}: fit {p['seconds']:.2f} s wall, "
                f"{p['cpu_seconds']:.2f} s CPU ({p['rounds']} rounds)")  # fmt: skip
            points[axis].append(p)
    return {
        "points": points,
        "measure": measure,
        "slopes": slopes(points, "measure_seconds"),
        "slopes_per_round": slopes(points, "measure_per_round"),
        "mid": mid,
        "device": device,
        "threads": threads,
        "repeats": int(repeats),
        "wall_seconds": time.perf_counter() - t_all,
        "machine": dict(machine, gpu=torch.cuda.get_device_name() if device.startswith("cuda") else None),
        "load_after": list(os.getloadavg()),
    }


def render_markdown(result: dict, command: str) -> str:
    """The Markdown section (tables per axis, slopes, the command, the machine)."""
    m = result["machine"]
    mid = ", ".join(f"{k} = {v}" for k, v in result["mid"].items())
    lines = [
        f"Command: `{command}` ({result['wall_seconds']:.0f} s in all). Device: {result['device']}, "
        f"{result['threads']} thread(s); GPU: {m.get('gpu') or 'none'}; "
        f"CPU: {m.get('cpu', '?')} ({m.get('cores', '?')} cores); load average "
        f"before / after: {', '.join(f'{x:.2f}' for x in m.get('load_before', []))} / "
        f"{', '.join(f'{x:.2f}' for x in result.get('load_after', []))}; commit {m.get('commit', '?')}.",
        "",
        f"One axis at a time around {mid} (each axis swept on its own, its mid point timed again). Each point: "
        f"the fastest of {result.get('repeats', 1)} `SSDSFitter.fit` calls (data preparation included) with "
        "`max_rounds_per_helper = 1`, so exactly H + 1 rounds. Slopes are of "
        + (
            "the process's **CPU seconds** (one thread: the fit's own work, whatever else shares the cores)"
            if result.get("measure") == "cpu_seconds"
            else "wall seconds"
        )
        + "; per round = that measure x (wall of the rounds / wall of the fit) / rounds.",
        "",
        "| axis | slope of the fit (log-log) | slope per round |",
        "|---|---|---|",
    ]
    for axis in result["points"]:
        s, r = result["slopes"].get(axis), result["slopes_per_round"].get(axis)
        lines.append(f"| {axis} | {s:.2f} | {r:.2f} |" if s is not None else f"| {axis} | - | - |")
    lines += ["", "| axis | V (vertices) | Q | J | H | rounds | fit CPU s | fit wall s | prepare wall s | "
              "measure / round |", "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for axis, pts in result["points"].items():
        for p in pts:
            lines.append(
                f"| {axis} | {p['vertices']} | {p['Q']} | {p['J']} | {p['H']} | {p['rounds']} "
                f"| {p.get('cpu_seconds', float('nan')):.2f} | {p['seconds']:.2f} | {p['prepare_seconds']:.2f} "
                f"| {p.get('measure_per_round', p['seconds_per_round']):.3f} |"
            )
    lines += ["", "![fit time against V, Q, J, H](bench_scaling.png)"]
    return "\n".join(lines)


def plot_scaling(result: dict, path: str | Path) -> Path:
    """PNG: log-log fit seconds (and seconds per round) against each axis, one panel per axis."""
    import matplotlib  # lazy: matplotlib (~1 s) only where the plot is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = result["points"]
    fig, axes = plt.subplots(1, len(pts), figsize=(4.2 * len(pts), 3.8), dpi=110, squeeze=False)
    for ax, (axis, ps) in zip(axes[0], pts.items(), strict=True):
        x = [p["vertices"] if axis == "V" else p[axis] for p in ps]
        ax.loglog(x, [p.get("measure_seconds", p["seconds"]) for p in ps], "o-", color="C0",
                  label=f"fit (slope {result['slopes'].get(axis, float('nan')):.2f})")  # fmt: skip
        ax.loglog(x, [p.get("measure_per_round", p["seconds_per_round"]) for p in ps], "s--", color="C1",
                  label=f"per round (slope {result['slopes_per_round'].get(axis, float('nan')):.2f})")  # fmt: skip
        ax.set_xticks(x, [str(v) for v in x], fontsize=7)
        ax.minorticks_off()
        ax.set_xlabel("V (vertices)" if axis == "V" else axis)
        ax.set_ylabel("CPU seconds" if result.get("measure") == "cpu_seconds" else "seconds")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"SSDS fit time, {result['device']}, {result['threads']} thread(s)", fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)
