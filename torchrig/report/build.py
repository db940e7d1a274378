"""Build a run's ``report/``: per-clip error plots, the range-of-motion plot, the viewer, the HTML page.

Called once at the end of the pipeline's evaluate stage (:func:`write_report`) and by ``torchrig evaluate
RUN_DIR`` (:func:`torchrig.pipeline.report_from_run`). Files (in ``<run dir>/report/``):

- ``clip_<name>.png``: RMSE and max vertex error per frame of each clip (and each ``poses:<name>`` set of
  ``evaluate.poses``; ``<name>`` made file-safe, at most 64 characters, distinct per set:
  :func:`~torchrig.report.plots.file_stems`), converted rig and LBS-only refit against the source, % of the
  bbox diagonal;
- ``clip_errors.json``: those curves as numbers (``{set: {"fps", "converted": {"rmse_pct", "max_pct"},
  "LBS-only": {...}}}``); the LBS-only refit is not part of the export, so a re-evaluation from the run
  directory's files keeps the curves the conversion recorded;
- ``rom.png``: each joint's limits, the range the training poses sample and the clips' range;
- ``viewer.html`` + ``viewer/`` + ``vendor/`` (:mod:`torchrig.report.viewer`);
- ``index.html``: the self-contained page (:mod:`torchrig.report.html`).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from torchrig.errors import RunError
from torchrig.evaluate import vertex_errors
from torchrig.report.html import render_html, write_html
from torchrig.report.plots import file_stems, frame_errors, plot_clip_errors, plot_rom
from torchrig.report.viewer import write_viewer
from torchrig.safepath import read_json
from torchrig.sampling.rom import clip_ranges

__all__ = ["write_report", "is_sequence_set"]


def is_sequence_set(name: str) -> bool:
    """Pose sets plotted over time: animation clips and ``evaluate.poses`` sets."""
    return name.startswith(("clip:", "poses:"))


def _np(x) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def _recorded_curve(old: dict, name: str, frames: int, path: Path) -> dict | None:
    """The LBS-only curve ``clip_errors.json`` recorded for ``name`` (None when there is none), checked."""
    entry = old.get(name)
    if entry is None or (isinstance(entry, dict) and "LBS-only" not in entry):
        return None
    curve = entry.get("LBS-only") if isinstance(entry, dict) else None
    ok = isinstance(curve, dict) and all(
        isinstance(curve.get(k), list) and len(curve[k]) == frames
        and all(isinstance(x, int | float) and not isinstance(x, bool) for x in curve[k])
        for k in ("rmse_pct", "max_pct")
    )  # fmt: skip
    if not ok:
        raise RunError(f"{path}: {name}: LBS-only must hold rmse_pct and max_pct, {frames} numbers each")
    return {k: curve[k] for k in ("rmse_pct", "max_pct")}


def write_report(
    run_dir: str | Path,
    runtime,
    pose_sets: dict[str, tuple],
    source,
    baseline: Callable[[torch.Tensor], torch.Tensor] | None = None,
    train_poses: torch.Tensor | None = None,
    fps: float = 30.0,
    viewer: bool = True,
) -> Path:
    """Write ``run_dir/report/`` (module docstring); ``run_dir/metrics.json`` must exist. Returns index.html.

    Args:
        runtime: the exported rig (:class:`~torchrig.runtime.RuntimeRig`), deforming ``(Q, J, 4)`` numpy poses.
        pose_sets: ``{set name: (poses (Q, J, 4), source vertices (Q, V, 3))}`` (the pipeline's evaluation sets).
        source: the source rig (faces, rest mesh, bbox diagonal, skeleton).
        baseline: the LBS-only refit, ``poses -> vertices``; None keeps the recorded LBS-only curves.
        train_poses: ``(Q, J, 4)`` training poses, for the range-of-motion plot.
        fps: frames per second of the clips (``export.fps``).
    """
    run_dir = Path(run_dir)
    report = run_dir / "report"
    report.mkdir(parents=True, exist_ok=True)
    diag = source.bbox_diagonal()
    old_path, lim_path = report / "clip_errors.json", run_dir / "limits.json"
    # every file read is checked before anything is rewritten: a broken one leaves the old report as it was
    old = read_json(old_path, RunError) if old_path.is_file() else {}
    sequences = {name: sets for name, sets in pose_sets.items() if is_sequence_set(name)}
    recorded = (
        {}
        if baseline is not None
        else {n: _recorded_curve(old, n, len(p), old_path) for n, (p, _) in sequences.items()}
    )
    limits = read_json(lim_path, RunError) if lim_path.is_file() and train_poses is not None else None
    render_html(run_dir)  # metrics.json and limits.json have the structure the page needs
    curves, clips = {}, {}
    for f in report.glob("clip_*.png"):
        f.unlink()
    stems = file_stems(list(sequences))  # short, distinct file names
    for name, (poses, target) in sequences.items():
        converted = runtime.deform(_np(poses).astype(np.float32))
        c = {"fps": fps, "converted": frame_errors(converted, target, diag)}
        if baseline is not None:
            with torch.no_grad():
                c["LBS-only"] = frame_errors(baseline(poses), target, diag)
        elif recorded[name] is not None:
            c["LBS-only"] = recorded[name]
        curves[name] = c
        plot_clip_errors(report / f"clip_{stems[name]}.png", name, fps, {k: v for k, v in c.items() if k != "fps"})
        if name.startswith("clip:"):
            clips[name.split(":", 1)[1]] = (_np(target), vertex_errors(converted, target))
    old_path.write_text(json.dumps(curves))
    if limits is not None:
        sampled = clip_ranges(source.skeleton, {"train": train_poses})
        try:
            plot_rom(report / "rom.png", limits, {k: _np(v) for k, v in sampled.items()})
        except (AttributeError, KeyError, TypeError, ValueError, IndexError) as e:
            raise RunError(f"{lim_path}: not a torchrig limits file ({type(e).__name__}: {e})") from None
    if viewer:
        with torch.no_grad():
            rest = _np(source.rest_vertices())
        write_viewer(report, clips, _np(source.faces), rest, diag, fps)
    return write_html(run_dir)
