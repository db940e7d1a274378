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
import time
from collections.abc import Callable, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from torchrig import stages
from torchrig.chain import ChainCallbacks, Resume, convert_in_memory
from torchrig.config import TrainConfig, load_config
from torchrig.deformers.base import Deformer
from torchrig.errors import RunError
from torchrig.evaluate import format_table
from torchrig.fit.summary import with_controller_loss
from torchrig.messages import collect_warnings
from torchrig.monitor import TrainMonitor
from torchrig.report import write_report
from torchrig.report.posesets import load_pose_sets
from torchrig.rundir import Checkpoints as _Checkpoints
from torchrig.rundir import check_sets, load_checkpoint, open_run, resolve_run_dir
from torchrig.runtime import RuntimeRig
from torchrig.safepath import printable_lines, refuse_links
from torchrig.sampling.rom import record_rom
from torchrig.stages import PoseSets, runtime_metrics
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
#: the run's log in its directory: the torchrig log of the conversion and every warning raised, each in full
LOG_FILE = "convert.log"


def load_source(cfg: TrainConfig) -> Deformer:
    """The source rig the config names, in ``run.dtype`` on ``run.device`` (:func:`torchrig.stages.load_source`)."""
    return stages.load_source(cfg.source, device=cfg.run.device, dtype=cfg.run.dtype)


def build_pose_sets(cfg: TrainConfig, source: Deformer) -> dict:
    """The sampling stage's pose sets as the checkpoint's dict (:meth:`torchrig.stages.PoseSets.to_state`)."""
    return stages.sample(source, cfg.sampling, cfg.run.seed, controller=cfg.controller).to_state()


def evaluation_sets(source: Deformer, sets: dict) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """``{"train", "test", "clip:<name>"...}`` -> ``(poses (Q, J, 4), vertices (Q, V, 3))`` of a checkpoint's sets."""
    return stages.evaluation_sets(source, PoseSets.from_state(sets))


@dataclass
class FinishedRun:
    """A finished run's files, loaded: its ``cfg``, the ``source`` rig, the checkpoint's pose ``sets`` (dict),
    the evaluation ``pose_sets`` ``{name: (poses (Q, J, 4), vertices (Q, V, 3))}`` (those of the checkpoint plus
    ``evaluate.poses``), the exported ``runtime`` rig (``export/rig.glb`` + ``export/controller.onnx``) and the
    checkpoint's ``fit_state`` (the SSDS fitter's ``state_dict()``; None when the checkpoint holds no fit)."""

    cfg: TrainConfig
    source: Deformer
    sets: dict
    pose_sets: dict[str, tuple[torch.Tensor, torch.Tensor]]
    runtime: Any
    fit_state: dict | None = None

    @property
    def pose_set_values(self) -> PoseSets:
        """The checkpoint's pose sets as :class:`torchrig.stages.PoseSets`."""
        return PoseSets.from_state(self.sets)

    def fit(self) -> stages.FitResult:
        """The run's SSDS fit, restored from the checkpoint without fitting again.

        Raises:
            RunError: the checkpoint holds no fit.
        """
        if self.fit_state is None:
            raise RunError("this run's checkpoints/state.pt holds no fit ('fit')")
        return stages.restore_fit(self.cfg.fit_config(), self.fit_state)

    def resume(self) -> Resume:
        """The run's pose sets and fit as a :class:`torchrig.chain.Resume`: the chain continues after the fit."""
        return Resume(self.pose_set_values, self.fit_state, self.fit_state is not None)


def load_finished_run(
    run_dir: str | Path, also_required: tuple[str, ...] = (), overrides: Sequence[str] = ()
) -> FinishedRun:
    """Load a finished run from its files: the source rig named by ``config.yaml`` (with ``overrides``, ``key=value``
    config overrides, applied), the pose sets and the fit saved in ``checkpoints/state.pt``, and the exported
    ``rig.glb`` + ``controller.onnx``.

    Raises:
        RunError: a required file (those above, then ``also_required``) is missing, the checkpoint has no valid
            sets, or the folder holds a symbolic link (a run directory holds none: :mod:`torchrig.safepath`).
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunError(f"{run_dir} is not a finished run directory: no such folder")
    refuse_links(run_dir, "run directory", RunError)
    required = ("config.yaml", *also_required, "checkpoints/state.pt", "export/rig.glb", "export/controller.onnx")
    for f in required:
        if not (run_dir / f).is_file():
            raise RunError(f"{run_dir} is not a finished run directory: {f} is missing")
    cfg = load_config(run_dir / "config.yaml", overrides)
    source = load_source(cfg)
    path = run_dir / "checkpoints" / "state.pt"
    state = load_checkpoint(path)  # weights_only=True: plain data, never code
    sets = check_sets(state, path, source.num_joints, source.num_vertices)
    pose_sets = evaluation_sets(source, sets)
    pose_sets.update(load_pose_sets(cfg.evaluate.poses, source))
    return FinishedRun(cfg, source, sets, pose_sets, RuntimeRig(run_dir / "export"), state.get("fit"))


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


@contextmanager
def _log_to(path: Path):
    """The ``torchrig`` logger also writes to ``path`` (INFO and above) for the block (its level lowered to INFO
    meanwhile when it was higher; the console's handlers keep their own levels)."""
    handler = logging.FileHandler(path, encoding="utf-8")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s", "%H:%M:%S"))
    handler.setLevel(logging.INFO)
    level = log.level
    if log.getEffectiveLevel() > logging.INFO:
        log.setLevel(logging.INFO)
    log.addHandler(handler)
    try:
        yield
    finally:
        log.removeHandler(handler)
        log.setLevel(level)
        handler.close()


def convert(cfg: TrainConfig, on_round: Callable[[dict], None] | None = None) -> Path:
    """Run the whole conversion the config describes; returns the finished run directory.

    Raises:
        RunError / ConfigError / data errors with a clear message; a fresh run's partial directory is
        removed (it is kept when the process is interrupted, or when a ``resume=true`` run fails).
    """
    cfg.validate()  # the whole config, before anything is created
    run = open_run(cfg)  # checks, locks and prepares <run dir>.partial (torchrig.rundir)
    try:
        # the run's log and every warning in convert.log; the console gets one line per kind of warning
        with _log_to(run.work / LOG_FILE), collect_warnings(run.work / LOG_FILE):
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
        # 2-5. sample (range of motion included), SSDS fit, controller, refine: the chain, checkpointed between stages
        monitor = TrainMonitor(tb, diag, source.faces, progress=cfg.run.progress, on_round=on_round)
        sets = None
        if "sets" in ckpt.state:  # a resumed run's pose sets, checked against the source
            sets = PoseSets.from_state(check_sets(ckpt.state, ckpt.path, source.num_joints, source.num_vertices))
        resume = Resume(sets, ckpt.state.get("fit"), bool(ckpt.state.get("fit_done")))
        callbacks = _RunCallbacks(cfg, work, tb, ckpt, timer, monitor)
        chain = convert_in_memory(source, cfg, callbacks, resume, tb=tb)
        sets, converted = chain.sets, chain.converted
        train = sets.train
        held_out = {"train": (train.poses, train.vertices), "test": (sets.test_poses, sets.test_vertices)}
        before = stages.error_table(chain.controlled, held_out, diag)
        # refine selects its best iterate on held-back *training* poses; the test poses are only reported
        after_test = stages.error_table(converted, {"test": held_out["test"]}, diag)["test"]
        if after_test["rmse"] > before["test"]["rmse"] * (1 + 1e-6):
            log.warning("refine raised held-out RMSE (%.4g -> %.4g)", before["test"]["rmse"], after_test["rmse"])

        # 6. export: rig.glb + controller.onnx + rig.json
        with timer.stage("export"):
            source_info = stages.export(work / "export", source, converted, cfg.export, cfg.source.units)

        # 7. evaluate through the runtime path (rig.glb + controller.onnx alone), beside the fit's LBS-only rig
        with timer.stage("evaluate"):
            ev = stages.evaluate(work, source, sets, converted, cfg.evaluate, cfg.fit_config(), chain.lbs_rig)
        summary = with_controller_loss(chain.fit_summary, before["train"]["rmse_pct"])
        report = {"source": source_info, "units": cfg.source.units, **ev.report, "before_refine": before,
                  "fit": summary, "fit_history": chain.fit_history, "fit_seconds": timer.wall(_FIT_SECONDS),
                  "timing": timer.to_dict()}  # fmt: skip
        (work / "metrics.json").write_text(json.dumps(report, indent=2))  # the report page reads it
        # 8. report/: per-clip error plots, the HTML page and the viewer (torchrig.report)
        with timer.stage("report"):
            baseline = ev.baseline.deform if ev.baseline is not None else None
            write_report(work, ev.runtime, ev.pose_sets, source, baseline, train.poses, cfg.export.fps)
        report["timing"] = timer.to_dict()  # now with the report's own seconds
        (work / "metrics.json").write_text(json.dumps(report, indent=2))
        _print_report(source.name, report)
        print(timer.summary())
    finally:
        tb.close()


class _RunCallbacks(ChainCallbacks):
    """The pipeline between the chain's stages: stage timing, ``limits.json``, checkpoints, the fit's monitor."""

    def __init__(self, cfg: TrainConfig, work: Path, tb, ckpt: _Checkpoints, timer: StageTimer, monitor: TrainMonitor):
        self.cfg, self.work, self.tb, self.ckpt, self.timer, self.monitor = cfg, work, tb, ckpt, timer, monitor
        self._saved_at = time.monotonic()  # the last checkpoint (run.checkpoint_seconds apart during the fit)

    def stage(self, name: str):
        return self.timer.stage(name)

    def on_rom(self, table: dict) -> None:
        record_rom(table, self.work, self.tb)  # sampling.rom / sampling.limits -> limits.json, TensorBoard

    def on_sampled(self, sets: PoseSets) -> None:
        self.ckpt.save(sets=sets.to_state(), timing=self.timer.to_dict())
        self._saved_at = time.monotonic()

    def on_fit_round(self, fitter, info: dict) -> None:
        run = self.cfg.run
        due = time.monotonic() - self._saved_at >= run.checkpoint_seconds
        if info["round"] % run.checkpoint_every == 0 and due:
            self.ckpt.save(fit=fitter.state_dict(), timing=self.timer.to_dict())
            self._saved_at = time.monotonic()
        self.monitor.on_round(fitter, info)

    def on_fitted(self, fit, restored: bool) -> None:
        if not restored:
            self.ckpt.save(fit=fit.fitter.state_dict(), fit_done=True, timing=self.timer.to_dict())
        self.monitor.close()
        log.info("fit: %d helpers, training RMSE %.3f%% of bbox", fit.rig.num_helpers, fit.history[-1]["rmse_pct_bbox"])


def _print_report(name: str, report: dict) -> None:
    title = f"{name}: {report['helpers']} helpers, K={report['influences']} (runtime path: rig.glb + controller.onnx)"
    print(printable_lines(format_table(report["sets"], title=title)))  # clip names from the asset
    if "baseline_lbs" in report:
        print(printable_lines(format_table(report["baseline_lbs"], title="LBS-only baseline (no helpers)")))
