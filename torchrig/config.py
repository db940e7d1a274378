"""The conversion's config: :class:`TrainConfig`, assembled from the components' own config dataclasses.

One YAML file, one section per stage. Each component owns its section's dataclass, its defaults and
its ``validate(key)``; this module only assembles them and adds the sections that belong to no
component (``run``, ``source``, ``sampling``, ``export``, ``evaluate``):

- ``run``: :class:`RunConfig` (the pipeline), ``source``: :class:`SourceConfig`
  (:func:`torchrig.stages.load_source`), ``sampling``: :class:`SamplingConfig` (:func:`torchrig.stages.sample`);
- ``fit``: :class:`torchrig.fit.ssds_config.SSDSConfig` (the SSDS fitter);
- ``controller``: :class:`torchrig.controller.ControllerConfig` (the LASSO controller);
- ``refine``: :class:`torchrig.refine.RefineConfig` (the refine stage);
- ``export``: :class:`ExportConfig`, ``evaluate``: :class:`EvaluateConfig` (:mod:`torchrig.stages`).

``load_config(path, ["fit.max_helpers=2", ...])`` reads the YAML, applies ``key=value`` overrides
(values parsed as YAML), rejects unknown keys and wrong types, and validates the whole config
(:meth:`TrainConfig.validate`: every section's ranges, and the checks across sections), each error a
:class:`ConfigError` naming the key, the expected and the actual value. The resolved config is saved as
``config.yaml`` in the run directory and is enough to rerun.

Precision and device belong to the run (``run.dtype``, ``run.device``): they decide how the source is
loaded and where every stage computes. ``fit.dtype`` / ``fit.device`` in YAML files and overrides
are read as them: moved to ``run`` on loading (a disagreement with ``run`` is an
error); ``config.yaml`` writes them under ``run`` only.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import yaml

from torchrig.configtools import (
    ConfigError,
    apply_overrides,
    check_device,
    check_fields,
    from_dict,
    is_int,
    is_number,
    load_yaml,
    to_dict,
)
from torchrig.controller import ControllerConfig
from torchrig.demos import DEMOS
from torchrig.evaluate.config import EvaluateConfig
from torchrig.export.config import ExportConfig
from torchrig.fit.ssds_config import SSDSConfig
from torchrig.refine import RefineConfig
from torchrig.sampling.config import MAX_BUDGET, MAX_TEST_POSES, SamplingConfig
from torchrig.threads import THREADS_HELP, Threads, is_threads

__all__ = [
    "ConfigError",
    "RunConfig",
    "SourceConfig",
    "SamplingConfig",
    "SSDSConfig",
    "ControllerConfig",
    "RefineConfig",
    "ExportConfig",
    "EvaluateConfig",
    "TrainConfig",
    "MAX_BUDGET",
    "MAX_TEST_POSES",
    "load_config",
    "dump_config",
]

_SEED = (0, 2**63 - 1)
_LEGACY = {"fit.device": "run.device", "fit.dtype": "run.dtype"}  # read as the run's keys


@dataclass
class RunConfig:
    """Where and how the run happens.

    name: run name; output goes to ``runs/<name>/`` (default ``"run"``); one path component, not empty.
    dir: explicit output directory (overrides ``runs/<name>``), default None.
    overwrite: replace an existing run directory (default False: refuse).
    seed: global seed of sampling (default 0).
    device: ``"cpu"`` (default), ``"cuda"`` or ``"cuda:<index>"``: where the source is loaded and every stage
        computes (``fit.device`` is read as this key).
    dtype: ``"float32"`` (default) or ``"float64"``: precision of the source and the fit's stored state
        (``fit.dtype`` is read as this key).
    checkpoint_every: save a checkpoint every N fit rounds (default 1).
    checkpoint_seconds: at most one fit-round checkpoint per this many wall seconds (default 30; 0: every
        ``checkpoint_every``-th round). Each checkpoint rewrites the training targets with the fit state (about
        53 MB on the 6k-vertex quadruped, fsync'ed), so an interrupted fit loses at most this much work instead of
        every round paying for it. The checkpoints of finished stages are always written.
    progress: show progress bars (default True).
    num_threads: torch CPU threads of the stages without their own setting (sampling, controller, export,
        evaluate): ``"auto"`` (default: every idle core the process may use, :func:`torchrig.threads.resolve_threads`),
        a count, or 0 (torch's setting). ``fit.num_threads`` and ``refine.num_threads`` set their stages'.
    """

    name: str = "run"
    dir: str | None = None
    overwrite: bool = False
    seed: int = 0
    device: str = "cpu"
    dtype: Literal["float32", "float64"] = "float32"
    checkpoint_every: int = 1
    checkpoint_seconds: float = 30.0
    progress: bool = True
    num_threads: Threads = "auto"

    def validate(self, key: str = "run") -> None:
        name_ok = isinstance(self.name, str) and self.name not in ("", ".", "..") and not set("/\\") & set(self.name)
        check_fields(key, self, [
            ("name", name_ok, "a non-empty name without '/' or '\\\\' (not '.' or '..')"),
            ("dir", self.dir is None or (isinstance(self.dir, str) and self.dir.strip() != ""), "null or a path"),
            ("seed", is_int(self.seed, *_SEED), "an integer in [0, 2^63)"),
            ("dtype", self.dtype in ("float32", "float64"), "'float32' or 'float64'"),
            ("checkpoint_every", is_int(self.checkpoint_every, 1), "an integer >= 1 (fit rounds between checkpoints)"),
            ("checkpoint_seconds", is_number(self.checkpoint_seconds, 0), "a number >= 0 (seconds; 0: every round)"),
            ("num_threads", is_threads(self.num_threads), THREADS_HELP),
        ])  # fmt: skip
        check_device(f"{key}.device", self.device)


@dataclass
class SourceConfig:
    """The source rig.

    kind: ``"demo"`` (built in), ``"gltf"`` (a skinned .glb/.gltf), ``"npz"`` (baked samples) or ``"blender"``
        (a .blend, or .fbx/.glb/.gltf through Blender's importers, evaluated live by Blender: the optional extra
        ``torchrig[blender]``; :mod:`torchrig.io.blender`).
    demo: demo name for ``kind=demo`` (see ``torchrig.demos.DEMOS``), default ``"cylinder"``.
    path: asset path for gltf/npz; relative paths are resolved against the config file's folder.
    deformer: how a glTF asset deforms: ``"lbs"``, ``"dqs"`` (default) or ``"delta_mush"``.
    delta_mush_iterations, delta_mush_step: Delta Mush smoothing (defaults 10, 0.5; in [0, 1000], (0, 1]).
    mesh: the glTF's skinned mesh node(s) to convert, by node or mesh name: one name or a list (default None:
        every skinned mesh node; they must share one skeleton). For ``kind=blender``: mesh object name(s)
        (default: every mesh with an Armature modifier on the armature).
    armature: for ``kind=blender``, the armature object (default None: the only one in the scene).
    units: units of the asset, reported in rig.json (default ``"asset units"``).
    sha256: expected SHA-256 of the file at ``path``, checked on load when set (a run's ``config.yaml`` sets it).
    """

    kind: Literal["demo", "gltf", "npz", "blender"] = "demo"
    demo: str = "cylinder"
    path: str | None = None
    deformer: Literal["lbs", "dqs", "delta_mush"] = "dqs"
    delta_mush_iterations: int = 10
    delta_mush_step: float = 0.5
    mesh: str | list[str] | None = None
    armature: str | None = None
    units: str = "asset units"
    sha256: str | None = None

    def validate(self, key: str = "source") -> None:
        if self.kind in ("gltf", "npz", "blender") and not self.path:
            raise ConfigError(f"{key}.path is required for {key}.kind={self.kind!r}, got {self.path!r}")
        if self.kind == "demo":
            check_fields(key, self, [("demo", self.demo in DEMOS, f"one of {sorted(DEMOS)}")])
        check_fields(key, self, [
            ("delta_mush_iterations", is_int(self.delta_mush_iterations, 0, 1000), "an integer in [0, 1000]"),
            ("delta_mush_step", is_number(self.delta_mush_step, 0, 1, lo_open=True), "in (0, 1]"),
        ])  # fmt: skip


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

    def validate(self) -> None:
        """Check every section (its ``validate(key)``) and the rules across sections; raise :class:`ConfigError`.

        Called by :func:`load_config` and by :func:`torchrig.pipeline.convert` before any work starts.
        """
        for name in ("run", "source", "sampling", "fit", "controller", "refine", "export", "evaluate"):
            getattr(self, name).validate(name)
        default = SSDSConfig()
        for k in ("device", "dtype"):  # fit.device / fit.dtype are read as the run's (module docstring)
            v, run_v = getattr(self.fit, k), getattr(self.run, k)
            if v != getattr(default, k) and v != run_v:
                raise ConfigError(f"fit.{k} is {v!r} but run.{k} is {run_v!r}: set run.{k} (fit.{k} is read as it)")
        if self.sampling.test_seed == self.run.seed:
            raise ConfigError(
                f"sampling.test_seed must differ from run.seed ({self.run.seed}) so the test poses are held out, "
                f"got {self.sampling.test_seed}"
            )
        if self.fit.init_weights == "dependency" and self.sampling.method == "random":
            raise ConfigError("fit.init_weights must not be 'dependency' with sampling.method='random' (random poses "
                              "give no dependency matrix), got 'dependency'")  # fmt: skip
        if not isinstance(self.resume, bool):
            raise ConfigError(f"resume must be true or false, got {self.resume!r}")

    def fit_config(self) -> SSDSConfig:
        """The ``fit`` section with the run's device and precision filled in: what the fit stage uses."""
        return replace(self.fit, device=self.run.device, dtype=self.run.dtype)


def _move_legacy_keys(data: dict, where: str) -> dict[str, str]:
    """Move ``fit.device`` / ``fit.dtype`` to ``run`` in the raw mapping; returns ``{new key: old key}`` moved."""
    moved: dict[str, str] = {}
    fit = data.get("fit")
    if not isinstance(fit, dict) or not any(old.split(".")[1] in fit for old in _LEGACY):
        return moved
    fit = data["fit"] = dict(fit)
    run = data.get("run", {})
    if not isinstance(run, dict):
        return moved  # from_dict reports the bad 'run' section
    run = data["run"] = dict(run)
    for old, new in _LEGACY.items():
        k = old.split(".")[1]
        if k in fit:
            v = fit.pop(k)
            if k in run and run[k] != v:
                raise ConfigError(f"{where}: {old}={v!r} (read as {new}) disagrees with {new}={run[k]!r}")
            run[k] = v
            moved[new] = old
    return moved


def load_config(path: str | Path | None, overrides: Sequence[str] = ()) -> TrainConfig:
    """Read a config file (or the defaults when ``path`` is None), apply overrides, validate the result.

    Relative ``source.path`` values are made absolute against the config file's folder. ``fit.device`` /
    ``fit.dtype`` are read as ``run.device`` / ``run.dtype`` (module docstring).

    Raises:
        ConfigError: an unknown key, a wrong type, or a value out of range; the message names the file
            (or ``defaults``), the key, the expected and the actual value.
    """
    where = str(path) if path is not None else "defaults"
    data = load_yaml(path) if path is not None else {}
    data = apply_overrides(data, overrides, TrainConfig)
    moved = _move_legacy_keys(data, where)
    try:
        cfg: TrainConfig = from_dict(TrainConfig, data, where=where)  # validates (TrainConfig.validate)
    except ConfigError as e:
        notes = [f"{old} is read as {new}" for new, old in moved.items() if new in str(e)]
        if notes:
            raise ConfigError(f"{e} ({'; '.join(notes)})") from None
        raise
    if cfg.source.path and path is not None and not Path(cfg.source.path).is_absolute():
        cfg.source.path = str((Path(path).resolve().parent / cfg.source.path).resolve())
    if cfg.evaluate.poses and path is not None and not Path(cfg.evaluate.poses).is_absolute():
        cfg.evaluate.poses = str((Path(path).resolve().parent / cfg.evaluate.poses).resolve())
    return cfg


def dump_config(cfg: TrainConfig) -> str:
    """The resolved config as YAML (``load_config`` of it gives the same config)."""
    data = to_dict(cfg)
    for old in _LEGACY:  # owned by run (module docstring)
        data["fit"].pop(old.split(".")[1], None)
    return yaml.safe_dump(data, sort_keys=False)
