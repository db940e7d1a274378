"""The conversion's config schema (one YAML file, sections below) and its loader.

Every field has a type and a default; ``load_config(path, ["fit.max_helpers=2", ...])`` reads the
YAML, applies ``key=value`` overrides (values parsed as YAML), and rejects unknown keys and wrong
types with an error naming the key. The resolved config is saved as ``config.yaml`` in the run
directory and is enough to rerun.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import yaml

from torchrig.configtools import ConfigError, apply_overrides, from_dict, load_yaml, to_dict
from torchrig.fit.ssds import SSDSConfig

__all__ = [
    "ConfigError",
    "RunConfig",
    "SourceConfig",
    "SamplingConfig",
    "ControllerConfig",
    "RefineConfig",
    "ExportConfig",
    "EvaluateConfig",
    "TrainConfig",
    "load_config",
    "dump_config",
]


@dataclass
class RunConfig:
    """Where and how the run happens.

    name: run name; output goes to ``runs/<name>/`` (default ``"run"``).
    dir: explicit output directory (overrides ``runs/<name>``), default None.
    overwrite: replace an existing run directory (default False: refuse).
    seed: global seed of sampling (default 0). Precision and device are ``fit.dtype`` / ``fit.device``.
    checkpoint_every: save a checkpoint every N fit rounds (default 1).
    progress: show progress bars (default True).
    """

    name: str = "run"
    dir: str | None = None
    overwrite: bool = False
    seed: int = 0
    checkpoint_every: int = 1
    progress: bool = True


@dataclass
class SourceConfig:
    """The source rig.

    kind: ``"demo"`` (built in), ``"gltf"`` (a skinned .glb/.gltf) or ``"npz"`` (baked samples).
    demo: demo name for ``kind=demo`` (see ``torchrig.demos.DEMOS``), default ``"cylinder"``.
    path: asset path for gltf/npz; relative paths are resolved against the config file's folder.
    deformer: how a glTF asset deforms: ``"lbs"``, ``"dqs"`` (default) or ``"delta_mush"``.
    delta_mush_iterations, delta_mush_step: Delta Mush smoothing (defaults 10, 0.5).
    mesh: node name of the skinned mesh when a glTF has several (default None).
    units: units of the asset, reported in rig.json (default ``"asset units"``).
    """

    kind: Literal["demo", "gltf", "npz"] = "demo"
    demo: str = "cylinder"
    path: str | None = None
    deformer: Literal["lbs", "dqs", "delta_mush"] = "dqs"
    delta_mush_iterations: int = 10
    delta_mush_step: float = 0.5
    mesh: str | None = None
    units: str = "asset units"

    def validate(self) -> None:
        if self.kind in ("gltf", "npz") and not self.path:
            raise ValueError(f"source.path is required for source.kind={self.kind!r}")


@dataclass
class SamplingConfig:
    """Training and held-out poses.

    method: ``"two_step"`` (per-joint grid + selection, default) or ``"random"`` (baseline).
    budget: number of training poses (default 300).
    per_joint: per-joint grid samples in step 1 (default 24).
    test_poses: random held-out poses inside the limits (default 200).
    test_seed: seed of the held-out poses; must differ from ``run.seed`` (default 1234).
    baked_test_fraction: for baked sources, share of stored poses held out (default 0.2).
    """

    method: Literal["two_step", "random"] = "two_step"
    budget: int = 300
    per_joint: int = 24
    test_poses: int = 200
    test_seed: int = 1234
    baked_test_fraction: float = 0.2

    def validate(self) -> None:
        if self.budget < 1:
            raise ValueError(f"sampling.budget must be >= 1, got {self.budget}")
        if not 0.0 < self.baked_test_fraction < 1.0:
            raise ValueError(f"sampling.baked_test_fraction must be in (0, 1), got {self.baked_test_fraction}")


@dataclass
class ControllerConfig:
    """The LASSO controller (see :class:`torchrig.controller.LassoController`).

    alpha: L1 strength on standardised data, or ``"cv"`` for K-fold cross-validation (default).
    degree: polynomial degree of the pose features (default 2, as in the paper).
    interactions: ``"joint"`` (products within a joint, default), ``"parent"`` (also joint x parent) or ``"all"``.
    fit_intercept: center features and targets (scikit-learn's default) instead of anchoring the fit at
        rest. Default False: anchored, the rest pose gives exactly the rest mesh (refine keeps it so), and
        real animation clips, which stay near rest, fit far better (RiggedSimple's clip: 0.17% -> 0.03%
        RMSE of the bbox diagonal) for a small cost on extreme random poses.
    max_iter, tol: solver limits (defaults 5000, 1e-6).
    """

    alpha: float | str = "cv"
    degree: int = 2
    interactions: Literal["joint", "parent", "all"] = "joint"
    fit_intercept: bool = False
    max_iter: int = 5000
    tol: float = 1e-6

    def validate(self) -> None:
        if isinstance(self.alpha, str) and self.alpha != "cv":
            raise ValueError(f"controller.alpha must be a number or 'cv', got {self.alpha!r}")
        if isinstance(self.alpha, float) and self.alpha < 0:
            raise ValueError(f"controller.alpha must be >= 0, got {self.alpha}")
        if self.degree < 1:
            raise ValueError(f"controller.degree must be >= 1, got {self.degree}")


@dataclass
class RefineConfig:
    """End-to-end refinement of weights and controller through the controller.

    enabled: run it (default True).
    iterations: optimiser steps (default 500).
    lr: Adam learning rate (default 1e-2).
    batch_poses: training poses per step, a seeded random minibatch (default 64; 0 = all poses).
    num_threads: torch CPU threads while refining (default 1, faster on small shared machines; 0 = torch's).
    method: ``"masked"`` (weights on the fixed supports, coefficients inside the LASSO pattern) or
        ``"joint"`` (:mod:`torchrig.fit.joint`: supports re-selected between phases, helper binds
        trained, and with ``learn_pattern`` every coefficient trained with an L1 proximal step) (default
        ``"joint"``: held-out RMSE 0.88-0.99x ``"masked"``'s on cylinder, psd_arm and muscle_leg,
        1.004x on big_arm, docs/benchmarks.md).
    l1: joint: L1 weight of the controller coefficients, relative to the starting training loss (default 1e-3).
    phases: joint: phases, each a wide stage (softmax over the candidates) then a top-K stage (default 1;
        3 was worse on cylinder: each phase restarts the learning-rate schedule).
    candidates_extra: joint: candidate bones per vertex beyond its K, from its mesh neighbours' supports
        (default 0: the supports stay fixed; 4 gained 0.7-2 % held-out RMSE on muscle_leg and cylinder but
        lost 11 % on the small RiggedSimple/DQS run, docs/benchmarks.md).
    candidate_rings: joint: mesh rings searched for those candidates (default 2).
    train_bind: joint: train the helpers' bind (rest) transforms (default True).
    learn_pattern: joint: learn the controller's sparsity pattern by the L1 proximal step (default False:
        keep the LASSO pattern and train the coefficients inside it; learning it over-fitted muscle_leg).
    debias: joint: the last stage re-fits the learned coefficient pattern without L1 (default True).
    """

    enabled: bool = True
    iterations: int = 500
    lr: float = 1e-2
    batch_poses: int = 64
    num_threads: int = 1
    method: str = "joint"
    l1: float = 1e-3
    phases: int = 1
    candidates_extra: int = 0
    candidate_rings: int = 2
    train_bind: bool = True
    learn_pattern: bool = False
    debias: bool = True


@dataclass
class ExportConfig:
    """Export: bake_animations writes the source's clips into rig.glb (default True); fps (default 30)."""

    bake_animations: bool = True
    fps: float = 30.0


@dataclass
class EvaluateConfig:
    """Evaluation: baseline fits the LBS-only rig for comparison (default True); image writes a PNG."""

    baseline: bool = True
    image: bool = True


@dataclass
class TrainConfig:
    """The whole conversion. ``resume: true`` continues an interrupted run from its checkpoints."""

    run: RunConfig = field(default_factory=RunConfig)
    source: SourceConfig = field(default_factory=SourceConfig)
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    fit: SSDSConfig = field(default_factory=SSDSConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    export: ExportConfig = field(default_factory=ExportConfig)
    evaluate: EvaluateConfig = field(default_factory=EvaluateConfig)
    resume: bool = False


def load_config(path: str | Path | None, overrides: Sequence[str] = ()) -> TrainConfig:
    """Read a config file (or the defaults when ``path`` is None) and apply overrides.

    Relative ``source.path`` values are made absolute against the config file's folder.
    """
    where = str(path) if path is not None else "defaults"
    data = load_yaml(path) if path is not None else {}
    data = apply_overrides(data, overrides, TrainConfig)
    cfg: TrainConfig = from_dict(TrainConfig, data, where=where)
    if cfg.source.path and path is not None and not Path(cfg.source.path).is_absolute():
        cfg.source.path = str((Path(path).resolve().parent / cfg.source.path).resolve())
    return cfg


def dump_config(cfg: TrainConfig) -> str:
    """The resolved config as YAML (``load_config`` of it gives the same config)."""
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)
