"""The conversion's stages, one function each, with typed inputs and outputs (docs/design.md section 1).

::

    load_source(SourceConfig)                 -> Deformer
    sample(source, SamplingConfig, seed)      -> PoseSets        (TrainingPoses + held-out poses; budget sized by
                                                                  the controller's features under budget: auto)
    fit(source, TrainingPoses, SSDSConfig)    -> FitResult       (rig + per-pose helper motion)
    fit_controller(poses, skeleton, FitResult's rig and motion, ControllerConfig) -> ControllerModule
    refine(Converted, TrainingPoses, RefineConfig)               -> Converted (rig + controller)
    export(folder, source, Converted, ExportConfig, units)       -> source info (rig.glb, controller.onnx, rig.json)
    evaluate(folder, source, PoseSets, Converted, ...)           -> the metrics.json report

:func:`torchrig.pipeline.convert` calls them in this order, with checkpoints between them; the benchmark
(:mod:`torchrig.bench`) composes the same functions. Each stage takes its own section of the config (the
dataclass its component owns), never the whole :class:`~torchrig.config.TrainConfig`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from torchrig import sampling
from torchrig.config import SourceConfig
from torchrig.configtools import ConfigError
from torchrig.controller import ControllerConfig, ControllerModule, LassoController
from torchrig.controller.features import num_features
from torchrig.deformers.base import Deformer
from torchrig.deformers.blender import load_blender
from torchrig.demos import make_demo
from torchrig.errors import RunError
from torchrig.evaluate.config import EvaluateConfig
from torchrig.evaluate.metrics import error_metrics
from torchrig.evaluate.render import render_error_png
from torchrig.export.bundle import write_export
from torchrig.export.config import ExportConfig
from torchrig.fit.ssds import SSDSConfig, SSDSFitter
from torchrig.io.gltf import load_gltf
from torchrig.io.npz import load_baked
from torchrig.portable import check_sha256, portable_source_info
from torchrig.refine import RefineConfig
from torchrig.refine import refine as refine_rig
from torchrig.report.posesets import load_pose_sets
from torchrig.rig import ConvertedRig
from torchrig.runtime import RuntimeRig
from torchrig.sampling import random_poses
from torchrig.sampling.config import SamplingConfig
from torchrig.skeleton import Skeleton

__all__ = [
    "TrainingPoses",
    "PoseSets",
    "HelperMotion",
    "FitResult",
    "Converted",
    "load_source",
    "training_budget",
    "sample_training",
    "sample_test",
    "sample",
    "clip_sets",
    "evaluation_sets",
    "check_enough_poses",
    "fit",
    "restore_fit",
    "fit_controller",
    "refine",
    "predict",
    "error_table",
    "export",
    "runtime_metrics",
    "lbs_baseline",
    "evaluate",
]

PoseSet = tuple[Tensor, Tensor]  # (poses (Q, J, 4), source vertices (Q, V, 3))


# ============================================================================================ values
@dataclass
class TrainingPoses:
    """What the fit trains on: ``poses (Q, J, 4)``, the source's ``vertices (Q, V, 3)``, the sampling's
    ``dependency (V, J)`` (None for random or baked poses) and ``kind`` (``two_step``, ``random``, ``baked``).

    The field names are also the keys of the benchmark's stored pose sets (``TrainingPoses(**d)``).
    """

    poses: Tensor
    vertices: Tensor
    dependency: Tensor | None = None
    kind: str = "two_step"


@dataclass
class PoseSets:
    """The training poses and the held-out ones: ``test_poses (Qt, J, 4)``, ``test_vertices (Qt, V, 3)``."""

    train: TrainingPoses
    test_poses: Tensor
    test_vertices: Tensor

    def to_state(self) -> dict:
        """The checkpoint's ``sets`` dict (``train_poses``, ``train_vertices``, ``test_poses``, ...)."""
        t = self.train
        return {"train_poses": t.poses, "train_vertices": t.vertices, "test_poses": self.test_poses,
                "test_vertices": self.test_vertices, "dependency": t.dependency, "kind": t.kind}  # fmt: skip

    @classmethod
    def from_state(cls, d: dict) -> PoseSets:
        """Inverse of :meth:`to_state`."""
        train = TrainingPoses(d["train_poses"], d["train_vertices"], d["dependency"], d["kind"])
        return cls(train, d["test_poses"], d["test_vertices"])


@dataclass
class HelperMotion:
    """Per-pose helper local TRS: ``translation (Q, H, 3)``, ``rotation (Q, H, 4)`` xyzw, ``scale (Q, H, 3)``."""

    translation: Tensor
    rotation: Tensor
    scale: Tensor


@dataclass
class FitResult:
    """The SSDS fit: ``rig`` (weights over J + H bones), the per-pose helper ``motion`` of the training poses,
    ``history`` (one dict per round), ``stage_seconds``; ``fitter`` keeps the :class:`SSDSFitter` for its
    ``state_dict()`` (checkpoints) and diagnostics. ``lbs_rig`` is the fit's rig just before its first helper
    went in, where that is exactly what the same fit with ``max_helpers=0`` returns (:func:`lbs_baseline`), else
    None."""

    rig: ConvertedRig
    motion: HelperMotion
    history: list[dict]
    stage_seconds: dict[str, float]
    fitter: SSDSFitter = field(repr=False)
    lbs_rig: ConvertedRig | None = None

    @classmethod
    def of(cls, fitter: SSDSFitter) -> FitResult:
        m = HelperMotion(fitter.helper_translation_, fitter.helper_rotation_, fitter.helper_scale_)
        lbs = fitter.lbs_rig_ if _same_as_lbs_only(fitter.config, fitter.rig_.skeleton.num_joints) else None
        return cls(fitter.rig_, m, fitter.history_, dict(fitter.stage_seconds_), fitter, lbs)


def _same_as_lbs_only(cfg: SSDSConfig, num_joints: int) -> bool:
    """Whether the fit's rounds before its first insertion are those of the fit with ``max_helpers=0``: a fixed
    helper budget (``auto`` holds poses back) and the same weight candidates per vertex."""
    if cfg.max_helpers == "auto":
        return False
    K = cfg.max_influences
    return bool(cfg.candidates) or min(num_joints + cfg.helper_budget(), 2 * K) == min(num_joints, 2 * K)


@dataclass
class Converted:
    """A converted rig: LBS + helpers ``rig`` driven by the controller ``module`` (None: no controller)."""

    rig: ConvertedRig
    module: ControllerModule | None


# ============================================================================================ stages
@dataclass
class Evaluation:
    """The evaluate stage's result: ``report`` (the evaluation part of metrics.json), the pose sets
    ``{name: (poses (Q, J, 4), source vertices (Q, V, 3))}``, the exported ``runtime`` rig, and the
    LBS-only ``baseline`` rig (None without ``evaluate.baseline``)."""

    report: dict
    pose_sets: dict[str, PoseSet]
    runtime: Any
    baseline: ConvertedRig | None


def load_source(cfg: SourceConfig, device: str = "cpu", dtype: str = "float32") -> Deformer:
    """Build the source rig ``cfg`` names (a demo, a glTF asset, baked samples or a Blender file) in ``dtype`` on
    ``device``.

    Raises:
        RunError: ``source.path`` does not exist; GltfError / NpzError / BlenderError: the file is not a valid asset.
    """
    dt = getattr(torch, dtype)
    if cfg.kind == "demo":
        src = make_demo(cfg.demo, dtype=dt)
    else:
        path = Path(cfg.path)
        if not path.is_file():
            raise RunError(f"source.path: file not found: {path}")
        check_sha256(path, cfg.sha256)  # a run's config.yaml records the file's SHA-256
        if cfg.kind == "blender":  # Blender evaluates the file's own rig (source.deformer does not apply)
            src = load_blender(path, armature=cfg.armature, mesh=cfg.mesh, dtype=dt)
        elif cfg.kind == "gltf":
            kwargs = {"mesh": cfg.mesh}
            if cfg.deformer == "delta_mush":
                kwargs.update(iterations=cfg.delta_mush_iterations, step=cfg.delta_mush_step)
            src = load_gltf(path, deformer=cfg.deformer, **kwargs).to(dt)
        else:
            src = load_baked(path).to(dt)
    return src.to(device)


def training_budget(source: Deformer, cfg: SamplingConfig, controller: ControllerConfig | None = None) -> int:
    """The number of training poses: ``cfg.budget``, or under ``"auto"`` enough for the pose features of
    ``controller`` (default settings if None) on the source's skeleton (:meth:`SamplingConfig.resolve_budget`)."""
    c = ControllerConfig() if controller is None else controller
    return cfg.resolve_budget(num_features(source.num_joints, c.degree, c.interactions, source.skeleton.parents))


def sample_training(
    source: Deformer,
    cfg: SamplingConfig,
    seed: int,
    method: str | None = None,
    *,
    controller: ControllerConfig | None = None,
) -> TrainingPoses:
    """:func:`training_budget` training poses of an evaluable source by ``method`` (default ``cfg.method``): two-step
    selection (:func:`torchrig.sampling.select_poses`) or random (:func:`torchrig.sampling.random_sampling`);
    ``controller`` sizes ``sampling.budget: auto``."""
    budget = training_budget(source, cfg, controller)
    if (method or cfg.method) == "two_step":
        res = sampling.select_poses(source, budget, seed=seed, n_per_joint=cfg.per_joint)
    else:
        res = sampling.random_sampling(source, budget, seed=seed)
    return TrainingPoses(res.poses, res.vertices, res.dependency, res.kind)


def sample_test(source: Deformer, cfg: SamplingConfig, n: int | None = None) -> PoseSet:
    """``n`` (default ``cfg.test_poses``) held-out random in-limit poses (seed ``cfg.test_seed``) and their meshes."""
    poses = random_poses(source.skeleton, cfg.test_poses if n is None else int(n), seed=cfg.test_seed)
    poses = poses.to(source.bind_vertices)
    with torch.no_grad():
        return poses, source.deform(poses)


def sample(source: Deformer, cfg: SamplingConfig, seed: int, *, controller: ControllerConfig | None = None) -> PoseSets:
    """The sampling stage: training poses and held-out poses (a baked source's stored poses, split); ``controller``
    sizes ``sampling.budget: auto`` (:func:`training_budget`)."""
    if not source.evaluable:  # baked: split the stored poses, every k-th one held out
        Q = source.poses.shape[0]
        step = max(2, round(1.0 / cfg.baked_test_fraction))
        test = torch.arange(Q) % step == step - 1
        if int((~test).sum()) < 2 or int(test.sum()) < 1:
            raise RunError(f"source {source.name!r}: {Q} baked poses are too few to split into train and test")
        train = TrainingPoses(source.poses[~test], source.vertices[~test], None, "baked")
        return PoseSets(train, source.poses[test], source.vertices[test])
    train = sample_training(source, cfg, seed, controller=controller)
    return PoseSets(train, *sample_test(source, cfg))


def clip_sets(source: Deformer) -> dict[str, PoseSet]:
    """``{"clip:<name>": (poses, source vertices)}`` of the source's animation clips (none for a baked rig)."""
    out = {}
    if source.evaluable:  # a baked rig cannot deform its clips
        for name, clip in source.animations.items():
            clip = clip.to(source.bind_vertices)
            with torch.no_grad():
                out[f"clip:{name}"] = (clip, source.deform(clip))
    return out


def evaluation_sets(source: Deformer, sets: PoseSets) -> dict[str, PoseSet]:
    """``{"train", "test", "clip:<name>"...}`` -> ``(poses (Q, J, 4), source vertices (Q, V, 3))``."""
    t = sets.train
    return {"train": (t.poses, t.vertices), "test": (sets.test_poses, sets.test_vertices), **clip_sets(source)}


def check_enough_poses(train: TrainingPoses, source: Deformer, cfg: ControllerConfig, max_helpers: int) -> None:
    """RunError unless there are at least 2 training poses and, with helpers, more than the controller's features."""
    if train.poses.shape[0] < 2:
        raise RunError(f"{train.poses.shape[0]} training pose: the fit and the controller need at least 2")
    P = num_features(source.num_joints, cfg.degree, cfg.interactions, source.skeleton.parents)
    if train.poses.shape[0] < P + 1 and max_helpers > 0:
        raise RunError(
            f"{train.poses.shape[0]} training poses are fewer than the controller's {P} pose features (+1): "
            f"raise sampling.budget to at least {P + 1}, or lower controller.degree / use controller.interactions=joint"
        )


def fit(
    source: Deformer,
    train: TrainingPoses,
    cfg: SSDSConfig,
    callbacks: Sequence[Callable[[SSDSFitter, dict], None]] = (),
    resume_state: dict | None = None,
) -> FitResult:
    """The SSDS fit (weights + per-pose helper transforms, helpers inserted one by one) on ``train``.

    ``callbacks`` are called after every round (``f(fitter, info)``); ``resume_state`` (a fitter
    ``state_dict()``) continues an interrupted fit.

    Raises:
        ConfigError: ``fit.init_weights`` asks for skin weights or a dependency matrix the inputs lack.
        FitDivergedError: the fit diverged.
    """
    if cfg.init_weights == "source" and source.weight_indices is None:
        raise ConfigError(f"fit.init_weights is 'source' but the source rig {source.name!r} has no skin weights; "
                          "use 'auto' or 'proximity'")  # fmt: skip
    if cfg.init_weights == "dependency" and train.dependency is None:
        raise ConfigError(f"fit.init_weights is 'dependency' but {train.kind} training poses give no dependency "
                          "matrix; use 'auto' or sampling.method=two_step")  # fmt: skip
    fitter = SSDSFitter(cfg, callbacks=list(callbacks))
    fitter.fit(source, train.poses, train.vertices, dependency=train.dependency, resume_state=resume_state)
    return FitResult.of(fitter)


def restore_fit(cfg: SSDSConfig, state: dict) -> FitResult:
    """A finished fit from its ``state_dict()`` (a checkpoint), without fitting again."""
    fitter = SSDSFitter(cfg, callbacks=[])
    fitter.load_state_dict(state)
    return FitResult.of(fitter)


def fit_controller(
    poses: Tensor, skeleton: Skeleton, rig: ConvertedRig, motion: HelperMotion, cfg: ControllerConfig
) -> ControllerModule:
    """The controller stage: a LASSO map from the poses ``(Q, J, 4)`` to the helpers' ``motion``; float32 module."""
    controller = LassoController(cfg)
    controller.fit(
        poses, skeleton, motion.translation, motion.rotation, motion.scale,
        rig.helper_rest_translation, rig.helper_rest_rotation, rig.helper_rest_scale, helper_names=rig.helper_names,
    )  # fmt: skip
    return controller.to_module()


def refine(
    converted: Converted, train: TrainingPoses, cfg: RefineConfig, tb=None, bbox_diagonal: float = 1.0
) -> Converted:
    """The refine stage: weights and controller end to end through the controller (:func:`torchrig.refine.refine`).

    A rig without helpers (or without a controller) is returned as it is. ``cfg.enabled`` is the caller's
    decision (the pipeline skips the stage when it is False).
    """
    if converted.module is None or converted.rig.num_helpers == 0:
        return converted
    rig, module = refine_rig(
        converted.rig, converted.module, train.poses, train.vertices, cfg, tb=tb, bbox_diagonal=bbox_diagonal
    )
    return Converted(rig, module)


def predict(rig: ConvertedRig, module: ControllerModule | None, poses: Tensor, chunk: int = 2_000_000) -> Tensor:
    """The converted rig's vertices ``(N, V, 3)`` for poses ``(N, J, 4)``, helpers driven by ``module``.

    Chunked over poses (about ``chunk`` (pose, vertex) pairs at a time); no autograd.
    """
    poses = poses.to(rig.bind_vertices)
    step = max(1, chunk // max(1, rig.bind_vertices.shape[0]))
    out = []
    with torch.no_grad():
        for a in range(0, poses.shape[0], step):
            p = poses[a : a + step]
            if module is None or rig.num_helpers == 0:
                out.append(rig.deform(p))
            else:  # the module's outputs in the rig's precision (a float32 controller on a float64 rig)
                out.append(rig.deform(p, *(x.to(rig.bind_vertices) for x in module(p))))
    return torch.cat(out, 0)


def error_table(
    converted: Converted, sets: dict[str, PoseSet], diag: float, meshes: Sequence[dict] | None = None
) -> dict[str, dict]:
    """``{set: error_metrics}`` of the converted rig (in memory, through its controller) on each pose set;
    with several ``meshes`` (``{"name", "vertex_offset", "vertex_count"}``, e.g. ``RuntimeRig.meshes``) also
    ``meshes: {name: metrics}`` per set, as :func:`runtime_metrics`."""
    rig, module = converted.rig, converted.module
    out = {}
    for name, (p, y) in sets.items():
        predicted = predict(rig, module, p)
        out[name] = error_metrics(predicted, y, diag)
        if meshes is not None and len(meshes) > 1:
            out[name]["meshes"] = _per_mesh(predicted, y, meshes, diag)
    return out


def _per_mesh(predicted, target, meshes: Sequence[dict], diag: float) -> dict[str, dict]:
    """``{mesh name: {"vertices", **error_metrics}}`` of ``(Q, V, 3)`` predictions on each mesh's rows."""

    def rows(x, m):
        return x[:, m["vertex_offset"] : m["vertex_offset"] + m["vertex_count"]]

    return {m["name"]: {"vertices": int(m["vertex_count"]), **error_metrics(rows(predicted, m), rows(target, m), diag)}
            for m in meshes}  # fmt: skip


def export(folder: Path, source: Deformer, converted: Converted, cfg: ExportConfig, units: str) -> dict:
    """The export stage: ``folder/{rig.glb, controller.onnx, rig.json}``, the source's clips baked when asked.

    Returns the ``source`` info written to rig.json (what was converted).
    """
    rig, module = converted.rig, converted.module
    animations = {}
    if cfg.bake_animations:
        for name, clip in source.animations.items():
            with torch.no_grad():
                t, q, s = module(clip.to(rig.bind_vertices))
            times = torch.arange(clip.shape[0], dtype=torch.float64) / cfg.fps
            animations[name] = {"times": times, "rotations": clip, "helper_translation": t,
                                "helper_rotation": q, "helper_scale": s}  # fmt: skip
    source_info = dict(getattr(source, "source_info", {"kind": type(source).__name__}))
    source_info = portable_source_info({**source_info, "name": source.name, "deformer": type(source).__name__})
    meshes = getattr(source, "meshes", None)  # a glTF source's meshes: one mesh node each in rig.glb
    write_export(Path(folder), rig, module, source=source_info, units=units, animations=animations, meshes=meshes)
    return source_info


def runtime_metrics(runtime, pose_sets: dict[str, PoseSet], bbox_diagonal: float) -> dict[str, dict]:
    """Error metrics of the exported rig (``RuntimeRig``: rig.glb + controller.onnx) on every pose set.

    The keys of each set describe the whole mesh. With several meshes in ``rig.glb``, ``meshes`` adds
    ``{name: metrics + "vertices"}`` per mesh (the same bbox diagonal for the % values): the overall
    RMSE² is the vertex-weighted mean of the per-mesh RMSE², the overall max the largest per-mesh max.
    """
    influences = int((runtime.weight_values > 0).sum(1).max())  # most non-zero weights on one vertex
    parts = list(getattr(runtime, "meshes", []))
    out = {}
    for name, (poses, targets) in pose_sets.items():
        predicted = runtime.deform(poses.detach().cpu().numpy())
        m = error_metrics(predicted, targets, bbox_diagonal)
        m.update(helpers=runtime.num_helpers, influences=influences)
        if len(parts) > 1:
            m["meshes"] = _per_mesh(predicted, targets, parts, bbox_diagonal)
        out[name] = m
    return out


def lbs_baseline(
    source: Deformer, train: TrainingPoses, fit_cfg: SSDSConfig, lbs_rig: ConvertedRig | None = None
) -> ConvertedRig:
    """The LBS-only rig (the fit with ``max_helpers=0``): ``lbs_rig``, the run's own fit before its first helper
    where that is the same fit (:attr:`FitResult.lbs_rig`), else fitted afresh on ``train``."""
    if lbs_rig is not None:
        return lbs_rig
    return fit(source, train, replace(fit_cfg, max_helpers=0)).rig


def evaluate(
    folder: Path,
    source: Deformer,
    sets: PoseSets,
    converted: Converted,
    cfg: EvaluateConfig,
    fit_cfg: SSDSConfig,
    lbs_rig: ConvertedRig | None = None,
) -> Evaluation:
    """The evaluate stage: the exported rig in ``folder/export`` through the runtime path on every pose set.

    With ``cfg.baseline`` also the LBS-only rig (the fit with ``max_helpers=0``: ``lbs_rig``, the run's own, where
    given, :func:`lbs_baseline`), with ``cfg.image`` the
    worst held-out pose as ``folder/worst_pose.png``. ``cfg.poses`` adds the named sets of an ``.npz``
    (``poses:<name>``). With several meshes in ``rig.glb`` every set (and the baseline's) also holds ``meshes``
    (per-mesh metrics, :func:`runtime_metrics`). Returns the evaluation part of the metrics.json report with
    what the HTML report uses.
    """
    diag = source.bbox_diagonal()
    runtime = RuntimeRig(Path(folder) / "export")
    pose_sets = evaluation_sets(source, sets)
    pose_sets.update(load_pose_sets(cfg.poses, source))  # evaluate.poses: extra named sets (poses:<name>)
    metrics = runtime_metrics(runtime, pose_sets, diag)
    rig = converted.rig
    report = {
        "bbox_diagonal": diag,
        "num_vertices": source.num_vertices,
        "num_joints": source.num_joints,
        "meshes": [
            {"name": p["name"], "vertices": int(p["vertex_count"]), "faces": int(p["face_count"])}
            for p in runtime.meshes
        ],
        "helpers": rig.num_helpers,
        "influences": rig.max_influences,
        "sampling": sets.train.kind,
        "sets": metrics,
    }
    baseline = None
    if cfg.baseline:
        baseline = lbs_baseline(source, sets.train, fit_cfg, lbs_rig)
        report["baseline_lbs"] = error_table(Converted(baseline, None), pose_sets, diag, runtime.meshes)
    if cfg.image:
        worst = metrics["test"]["worst_pose"]
        p = sets.test_poses[worst : worst + 1]
        render_error_png(
            Path(folder) / "worst_pose.png", sets.test_vertices[worst], runtime.deform(p.cpu().numpy())[0],
            source.faces, source.rest_vertices(), title=f"{source.name}: worst held-out pose #{worst}",
            unit_scale=diag / 100.0, unit_label="vertex error, % of bbox diagonal",
        )  # fmt: skip
    return Evaluation(report, pose_sets, runtime, baseline)
