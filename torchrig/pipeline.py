"""The whole conversion, top to bottom: source -> sampling -> SSDS fit -> controller -> refine -> export -> evaluate.

Read :func:`convert` from top to bottom: it is the method. It writes into ``<run dir>.partial`` and renames
that to the run directory only when every stage has succeeded, so a run directory is never half-written.
A run killed mid-way keeps ``<run dir>.partial/checkpoints``; ``resume=true`` continues from there.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

import torch

from torchrig.config import TrainConfig
from torchrig.deformers.base import Deformer
from torchrig.errors import TorchrigError
from torchrig.portable import check_sha256, portable_config, portable_source_info

__all__ = [
    "RunError",
    "convert",
    "load_source",
    "resolve_run_dir",
    "build_pose_sets",
    "evaluation_sets",
    "runtime_metrics",
    "evaluate_run",
]

log = logging.getLogger("torchrig")


class RunError(TorchrigError, RuntimeError):
    """The run cannot start or cannot go on; the message says why and what to do."""


def resolve_run_dir(cfg: TrainConfig) -> Path:
    """``run.dir`` if set, else ``runs/<run.name>`` (relative to the working directory)."""
    return Path(cfg.run.dir) if cfg.run.dir else Path("runs") / cfg.run.name


def load_source(cfg: TrainConfig) -> Deformer:
    """Build the source rig the config names (a demo, a glTF asset or baked samples)."""
    s = cfg.source
    dtype = getattr(torch, cfg.fit.dtype)
    if s.kind == "demo":
        from torchrig.demos import make_demo

        src = make_demo(s.demo, dtype=dtype)
    else:
        path = Path(s.path)
        if not path.is_file():
            raise RunError(f"source.path: file not found: {path}")
        check_sha256(path, s.sha256)
        if s.kind == "gltf":
            from torchrig.io.gltf import load_gltf

            kwargs = {"mesh": s.mesh}
            if s.deformer == "delta_mush":
                kwargs.update(iterations=s.delta_mush_iterations, step=s.delta_mush_step)
            src = load_gltf(path, deformer=s.deformer, **kwargs).to(dtype)
        else:
            from torchrig.io.npz import load_baked

            src = load_baked(path).to(dtype)
    return src.to(cfg.fit.device)


def build_pose_sets(cfg: TrainConfig, source: Deformer) -> dict:
    """Training poses (two-step or random sampling, or a baked rig's stored poses) and held-out poses.

    Returns ``{"train_poses", "train_vertices", "test_poses", "test_vertices", "dependency", "kind"}``.
    """
    from torchrig import sampling

    sc = cfg.sampling
    if not source.evaluable:  # baked: split the stored poses, every k-th one held out
        Q = source.poses.shape[0]
        step = max(2, round(1.0 / sc.baked_test_fraction))
        test = torch.arange(Q) % step == step - 1
        if int((~test).sum()) < 2 or int(test.sum()) < 1:
            raise RunError(f"source {source.name!r}: {Q} baked poses are too few to split into train and test")
        return {
            "train_poses": source.poses[~test],
            "train_vertices": source.vertices[~test],
            "test_poses": source.poses[test],
            "test_vertices": source.vertices[test],
            "dependency": None,
            "kind": "baked",
        }
    if sc.method == "two_step":
        res = sampling.select_poses(source, sc.budget, seed=cfg.run.seed, n_per_joint=sc.per_joint)
    else:
        res = sampling.random_sampling(source, sc.budget, seed=cfg.run.seed)
    if sc.test_seed == cfg.run.seed:
        raise RunError(f"sampling.test_seed ({sc.test_seed}) must differ from run.seed so test poses are held out")
    test_poses = sampling.random_poses(source.skeleton, sc.test_poses, seed=sc.test_seed).to(res.poses)
    with torch.no_grad():
        test_vertices = source.deform(test_poses)
    return {
        "train_poses": res.poses,
        "train_vertices": res.vertices,
        "test_poses": test_poses,
        "test_vertices": test_vertices,
        "dependency": res.dependency,
        "kind": res.kind,
    }


def evaluation_sets(source: Deformer, sets: dict) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """``{"train", "test", "clip:<name>"...}`` -> ``(poses (Q, J, 4), source vertices (Q, V, 3))``."""
    out = {"train": (sets["train_poses"], sets["train_vertices"]), "test": (sets["test_poses"], sets["test_vertices"])}
    if source.evaluable:  # a baked rig cannot deform its clips
        for name, clip in source.animations.items():
            clip = clip.to(sets["train_poses"])
            with torch.no_grad():
                out[f"clip:{name}"] = (clip, source.deform(clip))
    return out


def runtime_metrics(runtime, pose_sets: dict, bbox_diagonal: float) -> dict[str, dict]:
    """Error metrics of the exported rig (``RuntimeRig``: rig.glb + controller.onnx) on every pose set."""
    from torchrig.evaluate import error_metrics

    influences = int((runtime.weight_values > 0).sum(1).max())  # most non-zero weights on one vertex
    out = {}
    for name, (poses, targets) in pose_sets.items():
        m = error_metrics(runtime.deform(poses.detach().cpu().numpy()), targets, bbox_diagonal)
        m.update(helpers=runtime.num_helpers, influences=influences)
        out[name] = m
    return out


def evaluate_run(run_dir: str | Path) -> dict[str, dict]:
    """Re-evaluate a finished run from its files: the source rig named by ``config.yaml``, the pose sets
    saved in ``checkpoints/state.pt``, and the exported ``rig.glb`` + ``controller.onnx``."""
    from torchrig.config import load_config
    from torchrig.report.posesets import load_pose_sets
    from torchrig.runtime import RuntimeRig

    run_dir = Path(run_dir)
    for f in ("config.yaml", "checkpoints/state.pt", "export/rig.glb", "export/controller.onnx"):
        if not (run_dir / f).is_file():
            raise RunError(f"{run_dir} is not a finished run directory: {f} is missing")
    cfg = load_config(run_dir / "config.yaml")
    source = load_source(cfg)
    sets = torch.load(run_dir / "checkpoints" / "state.pt", weights_only=False)["sets"]
    pose_sets = evaluation_sets(source, sets)
    pose_sets.update(load_pose_sets(cfg.evaluate.poses, source))
    return runtime_metrics(RuntimeRig(run_dir / "export"), pose_sets, source.bbox_diagonal())


class _Checkpoints:
    """``checkpoints/state.pt``: a plain dict, written atomically, one key per finished stage."""

    def __init__(self, folder: Path) -> None:
        self.path = folder / "state.pt"
        folder.mkdir(parents=True, exist_ok=True)
        self.state: dict = torch.load(self.path, weights_only=False) if self.path.exists() else {}

    def save(self, **items) -> None:
        self.state.update(items)
        tmp = self.path.with_suffix(".tmp")
        torch.save(self.state, tmp)
        tmp.replace(self.path)


@contextmanager
def _stage(name: str, seconds: dict, tb, step: int):
    t0 = time.perf_counter()
    log.info("stage %s ...", name)
    yield
    seconds[name] = seconds.get(name, 0.0) + time.perf_counter() - t0
    tb.add_scalar(f"time/{name}_seconds", seconds[name], step)
    log.info("stage %s done in %.2f s", name, seconds[name])


def convert(cfg: TrainConfig, on_round: Callable[[dict], None] | None = None) -> Path:
    """Run the whole conversion the config describes; returns the finished run directory.

    Raises:
        RunError / ConfigError / data errors with a clear message; the partial directory is removed
        (it is kept only when the process is interrupted, for ``resume=true``).
    """
    final = resolve_run_dir(cfg)
    work = final.with_name(final.name + ".partial")
    if final.exists() and not cfg.run.overwrite:
        raise RunError(f"run directory {final} exists; choose another run.name or set run.overwrite=true")
    if cfg.resume and not (work / "checkpoints" / "state.pt").exists():
        raise RunError(f"resume=true but there is nothing to resume in {work}")
    if not cfg.resume and work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True, exist_ok=True)
    (work / "config.yaml").write_text(portable_config(cfg, work))
    try:
        _run(cfg, work, on_round)
    except KeyboardInterrupt:
        log.error("interrupted: the run's state is kept in %s; rerun with resume=true to continue", work)
        raise
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    if final.exists():  # run.overwrite: swap in the new directory, then drop the old one
        old = final.with_name(final.name + ".old")
        shutil.rmtree(old, ignore_errors=True)
        final.rename(old)
        work.rename(final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        work.rename(final)
    return final


def _run(cfg: TrainConfig, work: Path, on_round: Callable[[dict], None] | None) -> None:
    from torch.utils.tensorboard import SummaryWriter

    from torchrig.controller import LassoController
    from torchrig.evaluate import error_metrics, format_table, render_error_png
    from torchrig.export.bundle import write_export
    from torchrig.fit.refine import refine
    from torchrig.fit.ssds import SSDSFitter
    from torchrig.monitor import TrainMonitor
    from torchrig.report import write_report
    from torchrig.report.posesets import load_pose_sets
    from torchrig.runtime import RuntimeRig
    from torchrig.sampling.rom import apply_rom

    torch.manual_seed(cfg.run.seed)
    ckpt = _Checkpoints(work / "checkpoints")
    seconds: dict[str, float] = dict(ckpt.state.get("seconds", {}))
    tb = SummaryWriter(str(work / "tb"))
    try:
        # 1. source rig --------------------------------------------------------------------------
        source = load_source(cfg)
        diag = source.bbox_diagonal()
        log.info(
            "source %s: %d vertices, %d joints, bbox diagonal %.4g",
            source.name,
            source.num_vertices,
            source.num_joints,
            diag,
        )
        apply_rom(cfg.sampling, source, work, tb)  # sampling.rom / sampling.limits -> limits.json, TensorBoard

        # 2. sampling: training poses (two-step) and held-out poses ------------------------------
        with _stage("sampling", seconds, tb, 0):
            if "sets" in ckpt.state:
                sets = ckpt.state["sets"]
            else:
                sets = build_pose_sets(cfg, source)
                ckpt.save(sets=sets, seconds=seconds)
        poses, targets = sets["train_poses"], sets["train_vertices"]
        _check_enough_poses(cfg, source, poses)

        # 3. SSDS fit: weights + per-pose helper transforms, helpers inserted one by one ---------
        monitor = TrainMonitor(tb, diag, source.faces, progress=cfg.run.progress, on_round=on_round)

        def checkpoint(fitter, info):
            if info["round"] % cfg.run.checkpoint_every == 0:
                ckpt.save(fit=fitter.state_dict(), seconds=seconds)

        with _stage("fit", seconds, tb, 0):
            fitter = SSDSFitter(cfg.fit, callbacks=[checkpoint, monitor.on_round])
            if ckpt.state.get("fit_done"):
                fitter.load_state_dict(ckpt.state["fit"])
            else:
                fitter.fit(source, poses, targets, dependency=sets["dependency"], resume_state=ckpt.state.get("fit"))
                ckpt.save(fit=fitter.state_dict(), fit_done=True, seconds=seconds)
        monitor.close()
        rig = fitter.rig_
        log.info("fit: %d helpers, training RMSE %.3f%% of bbox", rig.num_helpers, fitter.history_[-1]["rmse_pct_bbox"])

        # 4. controller: LASSO from pose features to each helper's local TRS --------------------
        with _stage("controller", seconds, tb, 0):
            controller = LassoController(
                alpha=cfg.controller.alpha,
                degree=cfg.controller.degree,
                interactions=cfg.controller.interactions,
                fit_intercept=cfg.controller.fit_intercept,
                max_iter=cfg.controller.max_iter,
                tol=cfg.controller.tol,
            )
            controller.fit(
                poses,
                source.skeleton,
                fitter.helper_translation_,
                fitter.helper_rotation_,
                fitter.helper_scale_,
                rig.helper_rest_translation,
                rig.helper_rest_rotation,
                rig.helper_rest_scale,
                helper_names=rig.helper_names,
            )
            module = controller.to_module()

        def through_controller(r, m, p):
            with torch.no_grad():
                return r.deform(p, *m(p))

        before = {
            "train": error_metrics(through_controller(rig, module, poses), targets, diag),
            "test": error_metrics(through_controller(rig, module, sets["test_poses"]), sets["test_vertices"], diag),
        }

        # 5. refine: weights and controller end to end, through the controller ------------------
        if cfg.refine.enabled and rig.num_helpers > 0:
            with _stage("refine", seconds, tb, 0):
                rig, module = refine(rig, module, poses, targets, cfg.refine, tb=tb, bbox_diagonal=diag)
        # refine selects its best iterate on held-back *training* poses; the test poses are only reported
        after_test = error_metrics(through_controller(rig, module, sets["test_poses"]), sets["test_vertices"], diag)
        if after_test["rmse"] > before["test"]["rmse"] * (1 + 1e-6):
            log.warning("refine raised held-out RMSE (%.4g -> %.4g)", before["test"]["rmse"], after_test["rmse"])

        # 6. export: rig.glb + controller.onnx + rig.json ----------------------------------------
        with _stage("export", seconds, tb, 0):
            animations = {}
            if cfg.export.bake_animations:
                for name, clip in source.animations.items():
                    with torch.no_grad():
                        t, q, s = module(clip.to(poses))
                    times = torch.arange(clip.shape[0], dtype=torch.float64) / cfg.export.fps
                    animations[name] = {
                        "times": times,
                        "rotations": clip,
                        "helper_translation": t,
                        "helper_rotation": q,
                        "helper_scale": s,
                    }
            source_info = dict(getattr(source, "source_info", {"kind": type(source).__name__}))
            source_info = portable_source_info({**source_info, "name": source.name, "deformer": type(source).__name__})
            write_export(
                work / "export", rig, module, source=source_info, units=cfg.source.units, animations=animations
            )

        # 7. evaluate through the runtime path (rig.glb + controller.onnx alone) -----------------
        with _stage("evaluate", seconds, tb, 0):
            runtime = RuntimeRig(work / "export")
            pose_sets = evaluation_sets(source, sets)
            pose_sets.update(load_pose_sets(cfg.evaluate.poses, source))
            metrics = runtime_metrics(runtime, pose_sets, diag)
            report = {
                "source": source_info,
                "units": cfg.source.units,
                "bbox_diagonal": diag,
                "num_vertices": source.num_vertices,
                "num_joints": source.num_joints,
                "helpers": rig.num_helpers,
                "influences": rig.max_influences,
                "sampling": sets["kind"],
                "sets": metrics,
                "before_refine": before,
                "fit_history": fitter.history_,
            }
            if cfg.evaluate.baseline:
                base = SSDSFitter(_no_helpers(cfg.fit), callbacks=[])
                base.fit(source, poses, targets, dependency=sets["dependency"])
                report["baseline_lbs"] = {
                    name: error_metrics(base.rig_.deform(p), y, diag) for name, (p, y) in pose_sets.items()
                }
            if cfg.evaluate.image:
                worst = metrics["test"]["worst_pose"]
                p = sets["test_poses"][worst : worst + 1]
                converted = runtime.deform(p.cpu().numpy())[0]
                render_error_png(
                    work / "worst_pose.png",
                    sets["test_vertices"][worst],
                    converted,
                    source.faces,
                    source.rest_vertices(),
                    title=f"{source.name}: worst held-out pose #{worst}",
                    unit_scale=diag / 100.0,
                    unit_label="vertex error, % of bbox diagonal",
                )
        report["fit_seconds"] = dict(seconds)
        (work / "metrics.json").write_text(json.dumps(report, indent=2))
        write_report(
            work, runtime, pose_sets, source, base.rig_.deform if cfg.evaluate.baseline else None, poses, cfg.export.fps
        )
        print(
            format_table(
                metrics,
                title=f"{source.name}: {rig.num_helpers} helpers, K={rig.max_influences} "
                f"(runtime path: rig.glb + controller.onnx)",
            )
        )
        if "baseline_lbs" in report:
            print(format_table(report["baseline_lbs"], title="LBS-only baseline (no helpers)"))
    finally:
        tb.close()


def _no_helpers(fit_cfg):
    from dataclasses import replace

    return replace(fit_cfg, max_helpers=0)


def _check_enough_poses(cfg: TrainConfig, source: Deformer, poses: torch.Tensor) -> None:
    from torchrig.features import num_features

    P = num_features(source.num_joints, cfg.controller.degree, cfg.controller.interactions, source.skeleton.parents)
    if poses.shape[0] < P + 1 and cfg.fit.max_helpers > 0:
        raise RunError(
            f"{poses.shape[0]} training poses are fewer than the controller's {P} pose features (+1): "
            f"raise sampling.budget to at least {P + 1}, or lower controller.degree / use controller.interactions=joint"
        )
