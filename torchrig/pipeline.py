"""The whole conversion, top to bottom: source -> sampling -> SSDS fit -> controller -> refine -> export -> evaluate.

Read :func:`convert` and :func:`_run` from top to bottom: they are the method, one call per stage of
:mod:`torchrig.stages` (where each stage is implemented, with its typed inputs and outputs). The config is
validated as a whole first. The run writes into ``<run dir>.partial`` and renames that to the run
directory only when every stage has succeeded, so a run directory is never half-written.
A run killed mid-way keeps ``<run dir>.partial/checkpoints``; ``resume=true`` continues from there. The
run directory's creation, lock, resume checks, final rename and checkpoints are in :mod:`torchrig.rundir`.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from torchrig import stages
from torchrig.config import TrainConfig, load_config
from torchrig.deformers.base import Deformer
from torchrig.errors import RunError
from torchrig.evaluate import format_table
from torchrig.monitor import TrainMonitor
from torchrig.report import write_report
from torchrig.report.posesets import load_pose_sets
from torchrig.rundir import Checkpoints as _Checkpoints
from torchrig.rundir import load_checkpoint, open_run, resolve_run_dir
from torchrig.runtime import RuntimeRig
from torchrig.sampling.rom import apply_rom
from torchrig.stages import Converted, PoseSets, runtime_metrics
from torchrig.threads import cpu_threads
from torchrig.timing import StageTimer

__all__ = [
    "RunError",
    "convert",
    "load_source",
    "resolve_run_dir",
    "build_pose_sets",
    "evaluation_sets",
    "runtime_metrics",
    "evaluate_run",
    "report_from_run",
    "FinishedRun",
    "load_finished_run",
]

log = logging.getLogger("torchrig")


def load_source(cfg: TrainConfig) -> Deformer:
    """The source rig the config names, in ``run.dtype`` on ``run.device`` (:func:`torchrig.stages.load_source`)."""
    return stages.load_source(cfg.source, device=cfg.run.device, dtype=cfg.run.dtype)


def build_pose_sets(cfg: TrainConfig, source: Deformer) -> dict:
    """The sampling stage's pose sets as the checkpoint's dict (:meth:`torchrig.stages.PoseSets.to_state`)."""
    return stages.sample(source, cfg.sampling, cfg.run.seed).to_state()


def evaluation_sets(source: Deformer, sets: dict) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """``{"train", "test", "clip:<name>"...}`` -> ``(poses (Q, J, 4), vertices (Q, V, 3))`` of a checkpoint's sets."""
    return stages.evaluation_sets(source, PoseSets.from_state(sets))


@dataclass
class FinishedRun:
    """A finished run's files, loaded: its ``cfg``, the ``source`` rig, the checkpoint's pose ``sets`` (dict),
    the evaluation ``pose_sets`` ``{name: (poses (Q, J, 4), vertices (Q, V, 3))}`` (those of the checkpoint plus
    ``evaluate.poses``) and the exported ``runtime`` rig (``export/rig.glb`` + ``export/controller.onnx``)."""

    cfg: TrainConfig
    source: Deformer
    sets: dict
    pose_sets: dict[str, tuple[torch.Tensor, torch.Tensor]]
    runtime: Any


def load_finished_run(
    run_dir: str | Path, also_required: tuple[str, ...] = (), overrides: Sequence[str] = ()
) -> FinishedRun:
    """Load a finished run from its files: the source rig named by ``config.yaml`` (with ``overrides``, ``key=value``
    config overrides, applied), the pose sets saved in ``checkpoints/state.pt``, and the exported ``rig.glb`` +
    ``controller.onnx``.

    Raises:
        RunError: a required file (those above, then ``also_required``) is missing, or the checkpoint has no sets.
    """
    run_dir = Path(run_dir)
    required = ("config.yaml", *also_required, "checkpoints/state.pt", "export/rig.glb", "export/controller.onnx")
    for f in required:
        if not (run_dir / f).is_file():
            raise RunError(f"{run_dir} is not a finished run directory: {f} is missing")
    cfg = load_config(run_dir / "config.yaml", overrides)
    source = load_source(cfg)
    state = load_checkpoint(run_dir / "checkpoints" / "state.pt")  # weights_only=True: plain data, never code
    if "sets" not in state:
        raise RunError(f"{run_dir / 'checkpoints' / 'state.pt'}: no 'sets' (pose sets) in this checkpoint")
    pose_sets = evaluation_sets(source, state["sets"])
    pose_sets.update(load_pose_sets(cfg.evaluate.poses, source))
    return FinishedRun(cfg, source, state["sets"], pose_sets, RuntimeRig(run_dir / "export"))


def evaluate_run(run_dir: str | Path) -> dict[str, dict]:
    """Re-evaluate a finished run from its files (:func:`load_finished_run`): metrics per pose set."""
    run = load_finished_run(run_dir)
    return runtime_metrics(run.runtime, run.pose_sets, run.source.bbox_diagonal())


def report_from_run(run_dir: str | Path) -> tuple[dict, Path]:
    """Re-evaluate a finished run from its files and rebuild its report: ``(metrics per set, index.html)``.

    The source rig is the one ``config.yaml`` names (its copy in ``source/``, checked by SHA-256), the pose
    sets those of ``checkpoints/state.pt`` plus ``evaluate.poses``, the rig ``export/rig.glb`` +
    ``export/controller.onnx``. ``metrics.json`` is left as the conversion wrote it.
    """
    run = load_finished_run(run_dir, also_required=("metrics.json",))
    metrics = runtime_metrics(run.runtime, run.pose_sets, run.source.bbox_diagonal())
    index = write_report(
        Path(run_dir), run.runtime, run.pose_sets, run.source, None, run.sets["train_poses"], run.cfg.export.fps
    )
    return metrics, index


#: the stages whose wall seconds ``metrics.json`` ``fit_seconds`` lists (``timing`` has every timed stage)
_FIT_SECONDS = ("sampling", "fit", "controller", "refine", "export", "evaluate")


def convert(cfg: TrainConfig, on_round: Callable[[dict], None] | None = None) -> Path:
    """Run the whole conversion the config describes; returns the finished run directory.

    Raises:
        RunError / ConfigError / data errors with a clear message; a fresh run's partial directory is
        removed (it is kept when the process is interrupted, or when a ``resume=true`` run fails).
    """
    cfg.validate()  # the whole config, before anything is created
    run = open_run(cfg)  # checks, locks and prepares <run dir>.partial (torchrig.rundir)
    try:
        with cpu_threads(cfg.run.num_threads, cfg.run.device):  # fit and refine set their own inside
            _run(cfg, run.work, on_round)
    except KeyboardInterrupt:
        log.error("interrupted: the run's state is kept in %s; rerun with resume=true to continue", run.work)
        run.release()
        raise
    except BaseException:
        run.fail()  # a fresh run's partial directory is removed; a resumed run's is kept
        raise
    return run.finish()


def _run(cfg: TrainConfig, work: Path, on_round: Callable[[dict], None] | None) -> None:
    from torch.utils.tensorboard import SummaryWriter  # lazy: tensorboard (~0.4 s) only while converting

    torch.manual_seed(cfg.run.seed)
    ckpt = _Checkpoints(work / "checkpoints")
    tb = SummaryWriter(str(work / "tb"))
    timer = StageTimer(ckpt.state.get("timing"), cfg.run.device,
                       on_done=lambda name, wall, cpu: tb.add_scalar(f"time/{name}_seconds", wall, 0))  # fmt: skip
    try:
        # 1. source rig
        with timer.stage("source"):
            source = load_source(cfg)
        diag = source.bbox_diagonal()
        log.info("source %s: %d vertices, %d joints, bbox diagonal %.4g",
                 source.name, source.num_vertices, source.num_joints, diag)  # fmt: skip
        apply_rom(cfg.sampling, source, work, tb)  # sampling.rom / sampling.limits -> limits.json, TensorBoard

        # 2. sampling: training poses (two-step) and held-out poses
        with timer.stage("sampling"):
            if "sets" in ckpt.state:
                sets = PoseSets.from_state(ckpt.state["sets"])
            else:
                sets = stages.sample(source, cfg.sampling, cfg.run.seed)
                ckpt.save(sets=sets.to_state(), timing=timer.to_dict())
        train = sets.train
        stages.check_enough_poses(train, source, cfg.controller, cfg.fit.helper_budget())

        # 3. SSDS fit: weights + per-pose helper transforms, helpers inserted one by one
        monitor = TrainMonitor(tb, diag, source.faces, progress=cfg.run.progress, on_round=on_round)

        def checkpoint(fitter, info):
            if info["round"] % cfg.run.checkpoint_every == 0:
                ckpt.save(fit=fitter.state_dict(), timing=timer.to_dict())

        with timer.stage("fit"):
            if ckpt.state.get("fit_done"):
                fit = stages.restore_fit(cfg.fit_config(), ckpt.state["fit"])
            else:
                fit = stages.fit(source, train, cfg.fit_config(), [checkpoint, monitor.on_round], ckpt.state.get("fit"))
                ckpt.save(fit=fit.fitter.state_dict(), fit_done=True, timing=timer.to_dict())
        monitor.close()
        log.info("fit: %d helpers, training RMSE %.3f%% of bbox", fit.rig.num_helpers, fit.history[-1]["rmse_pct_bbox"])

        # 4. controller: LASSO from pose features to each helper's local TRS
        with timer.stage("controller"):
            module = stages.fit_controller(train.poses, source.skeleton, fit.rig, fit.motion, cfg.controller)
        converted = Converted(fit.rig, module)
        held_out = {"train": (train.poses, train.vertices), "test": (sets.test_poses, sets.test_vertices)}
        before = stages.error_table(converted, held_out, diag)

        # 5. refine: weights and controller end to end, through the controller
        if cfg.refine.enabled and converted.rig.num_helpers > 0:
            with timer.stage("refine"):
                converted = stages.refine(converted, train, cfg.refine, tb=tb, bbox_diagonal=diag)
        # refine selects its best iterate on held-back *training* poses; the test poses are only reported
        after_test = stages.error_table(converted, {"test": held_out["test"]}, diag)["test"]
        if after_test["rmse"] > before["test"]["rmse"] * (1 + 1e-6):
            log.warning("refine raised held-out RMSE (%.4g -> %.4g)", before["test"]["rmse"], after_test["rmse"])

        # 6. export: rig.glb + controller.onnx + rig.json
        with timer.stage("export"):
            source_info = stages.export(work / "export", source, converted, cfg.export, cfg.source.units)

        # 7. evaluate through the runtime path (rig.glb + controller.onnx alone)
        with timer.stage("evaluate"):
            ev = stages.evaluate(work, source, sets, converted, cfg.evaluate, cfg.fit_config(), fit)
        # 8. report/: per-clip error plots, the HTML page and the viewer (torchrig.report)
        report = {"source": source_info, "units": cfg.source.units, **ev.report, "before_refine": before,
                  "fit_history": fit.history, "fit_seconds": timer.wall(_FIT_SECONDS),
                  "timing": timer.to_dict()}  # fmt: skip
        (work / "metrics.json").write_text(json.dumps(report, indent=2))  # the report page reads it
        with timer.stage("report"):
            baseline = ev.baseline.deform if ev.baseline is not None else None
            write_report(work, ev.runtime, ev.pose_sets, source, baseline, train.poses, cfg.export.fps)
        report["timing"] = timer.to_dict()  # now with the report's own seconds
        (work / "metrics.json").write_text(json.dumps(report, indent=2))
        _print_report(source.name, report)
        print(timer.summary())
    finally:
        tb.close()


def _print_report(name: str, report: dict) -> None:
    title = f"{name}: {report['helpers']} helpers, K={report['influences']} (runtime path: rig.glb + controller.onnx)"
    print(format_table(report["sets"], title=title))
    if "baseline_lbs" in report:
        print(format_table(report["baseline_lbs"], title="LBS-only baseline (no helpers)"))
