"""Benchmark cases and their pose sets.

A case is a source rig plus the conversion settings of its config in ``configs/`` (sampling budget,
helper budget, controller, refine): the five demo rigs, and the three shared assets and the two built-in
characters (biped, quadruped), each as a DQS and as a Delta Mush source. Every method of a case is
trained and evaluated on the *same* pose sets, computed once by :func:`prepare_sets` and stored in the
benchmark's work directory:

- ``two_step``: the pipeline's training poses (:func:`torchrig.stages.sample_training`, two-step selection);
- ``random``: uniformly random in-limit poses of the same budget, with the same seed as ``two_step``
  (the sampling ablation; the same stage with ``method="random"``);
- ``eval``: held-out random in-limit poses (:func:`torchrig.stages.sample_test`, ``sampling.test_seed``,
  different from the training seed) and every animation clip of the source (:func:`torchrig.stages.clip_sets`),
  with the source's deformations.

The Blender-source cases (:data:`BLENDER_CASES`: ``configs/blender_*_pv_cs.yaml``, rigs evaluated by Blender
itself) are in no default list, so that a plain benchmark needs no ``bpy``; they are named explicitly
(``scripts/bench.py --versus blender_cesiumman_pv_cs``, ``--blender``). Their ``.blend`` is built on demand
(:func:`ensure_source`, :func:`torchrig.io.blender_build.build_bench_rig`) where the config's ``source.path``
points, when no file is there.

A ``convert`` job's run stores its own pose sets in the same format instead (:func:`store_run_sets`), so
that the peer of the side-by-side comparison trains on the very poses the conversion selected.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, fields
from pathlib import Path

import torch

import torchrig
from torchrig import stages
from torchrig.config import load_config
from torchrig.pipeline import load_source

__all__ = [
    "Case",
    "CASES",
    "CHARACTER_CASES",
    "BLENDER_CASES",
    "BLENDER_CHARACTER_CASES",
    "ensure_source",
    "get_case",
    "configs_dir",
    "case_config",
    "prepare_sets",
    "store_run_sets",
    "load_sets",
    "set_path",
]


@dataclass(frozen=True)
class Case:
    """One benchmark case.

    Attributes:
        name: case name (also the file stem of its pose sets).
        config: YAML file in ``configs/`` the conversion settings come from.
        overrides: ``key=value`` overrides applied to that config (e.g. another deformer).
        helpers: helper budget ``H`` of the helper methods (default: the config's ``fit.max_helpers``).
        lbs_source: the source itself is plain LBS (LBS-only is already exact; helpers cannot help).
        description: one line for the report.
        blender_rig: the Blender rig (:data:`torchrig.io.blender_build.BENCH_RIGS`) built at the config's
            ``source.path`` when that file is missing (None: the source is a shipped file or a demo).
    """

    name: str
    config: str
    overrides: tuple[str, ...] = ()
    helpers: int | None = None
    lbs_source: bool = False
    description: str = ""
    blender_rig: str | None = None


CASES: dict[str, Case] = {
    c.name: c
    for c in [
        Case(
            "branched",
            "branched.yaml",
            helpers=2,
            lbs_source=True,
            description="Y-shaped tube, 6 joints, plain LBS source",
        ),
        Case("cylinder", "cylinder.yaml", description="bulging cylinder, 3 joints, LBS + a sliding rigid helper"),
        Case("psd_arm", "psd_arm.yaml", description="arm, 3 joints, LBS + 5 pose-space correctives"),
        Case("muscle_leg", "muscle_leg.yaml", description="leg + foot + toes, 20 joints, 11 virtual muscles"),
        Case("big_arm", "big_arm.yaml", description="16k-vertex arm, 4 joints, one big muscle (the speed case)"),
        Case("simpleskin_dqs", "simpleskin_dqs.yaml", description="SimpleSkin.gltf (10 vertices, 2 joints), DQS"),
        Case(
            "simpleskin_deltamush",
            "simpleskin_dqs.yaml",
            ("source.deformer=delta_mush",),
            description="SimpleSkin.gltf, Delta Mush",
        ),
        Case("riggedsimple_dqs", "riggedsimple_dqs.yaml", description="RiggedSimple.glb (160 vertices, 2 joints), DQS"),
        Case("riggedsimple_deltamush", "riggedsimple_deltamush.yaml", description="RiggedSimple.glb, Delta Mush"),
        Case("biped_dqs", "biped_dqs.yaml", description="built-in biped character (7.4k vertices, 24 joints), DQS"),
        Case("biped_deltamush", "biped_deltamush.yaml", description="the biped, Delta Mush"),
        Case("quadruped_dqs", "quadruped_dqs.yaml", description="built-in quadruped (6.4k vertices, 26 joints), DQS"),
        Case("quadruped_deltamush", "quadruped_deltamush.yaml", description="the quadruped, Delta Mush"),
        Case(
            "quadruped_small_deltamush",
            "quadruped_small_deltamush.yaml",
            description="the quadruped meshed coarser (1.7k vertices, 26 joints), Delta Mush",
        ),
        Case("cesiumman_dqs", "cesiumman_dqs.yaml", description="CesiumMan.glb (3,273 vertices, 19 joints), DQS"),
        Case("cesiumman_deltamush", "cesiumman_deltamush.yaml", description="CesiumMan.glb, Delta Mush"),
    ]  # fmt: skip
}


#: the multi-joint character cases (the side-by-side comparison's default)
CHARACTER_CASES = (
    "biped_dqs",
    "biped_deltamush",
    "quadruped_dqs",
    "quadruped_deltamush",
    "cesiumman_dqs",
    "cesiumman_deltamush",
    "quadruped_small_deltamush",
)


#: the Blender-source cases (Blender evaluates the rig; need ``bpy``): in no default list
BLENDER_CASES: dict[str, Case] = {
    c.name: c
    for c in [
        Case(
            "blender_cesiumman_pv_cs",
            "blender_cesiumman_pv_cs.yaml",
            blender_rig="cesiumman_pv_cs",
            description="CesiumMan imported into Blender, Preserve Volume + Corrective Smooth",
        ),
        Case(
            "blender_biped_pv_cs",
            "blender_biped_pv_cs.yaml",
            blender_rig="biped_pv_cs",
            description="the biped built in Blender, Preserve Volume + Corrective Smooth",
        ),
        Case(
            "blender_quadruped_pv_cs",
            "blender_quadruped_pv_cs.yaml",
            blender_rig="quadruped_pv_cs",
            description="the quadruped built in Blender, Preserve Volume + Corrective Smooth",
        ),
    ]  # fmt: skip
}

#: the Blender-source cases of ``scripts/bench.py --blender`` (the side-by-side comparison)
BLENDER_CHARACTER_CASES = tuple(BLENDER_CASES)


def get_case(name: str) -> Case:
    """The case called ``name`` (:data:`CASES` or :data:`BLENDER_CASES`); a KeyError listing the valid names
    otherwise."""
    found = CASES.get(name) or BLENDER_CASES.get(name)
    if found is None:
        valid = ", ".join([*CASES, *BLENDER_CASES])
        raise KeyError(f"unknown benchmark case {name!r}; valid cases: {valid}")
    return found


def ensure_source(case: Case, cfg) -> bool:
    """Build the case's Blender rig at ``cfg.source.path`` when the case has one and no file is there.

    Returns:
        True when it built the file.

    Raises:
        torchrig.io.blender.BlenderError: no Blender (``bpy``), or the rig cannot be built.
    """
    if case.blender_rig is None or Path(cfg.source.path).is_file():
        return False
    from torchrig.io.blender_build import build_bench_rig  # lazy: only a Blender case needs it

    path = Path(cfg.source.path)
    path.parent.mkdir(parents=True, exist_ok=True)
    build_bench_rig(case.blender_rig, path)
    return True


def configs_dir() -> Path:
    """The checkout's ``configs/`` folder (the benchmark runs from a torchrig checkout)."""
    d = Path(torchrig.__file__).resolve().parent.parent / "configs"
    if not d.is_dir():
        raise FileNotFoundError(f"the benchmark needs torchrig's configs/ folder; not found at {d}")
    return d


def case_config(case: Case, overrides: tuple[str, ...] = ()):
    """The case's :class:`torchrig.config.TrainConfig` (its YAML, the case's overrides, then ``overrides``)."""
    cfg = load_config(configs_dir() / case.config, [*case.overrides, "run.progress=false", *overrides])
    if case.helpers is not None:
        cfg.fit.max_helpers = case.helpers
    return cfg


def set_path(work: Path, case: str, kind: str) -> Path:
    """File of a case's pose set ``kind`` (``two_step``, ``random`` or ``eval``) in the work directory."""
    return Path(work) / "sets" / f"{case}.{kind}.pt"


def prepare_sets(case: Case, cfg, work: Path, test_poses: int | None = None) -> dict:
    """Compute and store the case's pose sets (see the module docstring); returns timings and sizes.

    Args:
        case: the case; cfg: its config (:func:`case_config`); work: the work directory.
        test_poses: number of held-out random poses (default ``cfg.sampling.test_poses``).

    Returns:
        ``{"two_step_seconds", "random_seconds", "train_poses", "test_poses", "clips", "vertices",
        "joints", "bbox_diagonal"}``.
    """
    cfg.validate()  # the whole config (the held-out seed differs from the training seed, among others)
    source = load_source(cfg)
    diag = float(source.bbox_diagonal())
    out = Path(work) / "sets"
    out.mkdir(parents=True, exist_ok=True)
    info = {"vertices": source.num_vertices, "joints": source.num_joints, "bbox_diagonal": diag}
    for kind in ("two_step", "random"):
        t0 = time.perf_counter()
        train = stages.sample_training(source, cfg.sampling, cfg.run.seed, method=kind, controller=cfg.controller)
        info[f"{kind}_seconds"] = time.perf_counter() - t0
        torch.save({f.name: getattr(train, f.name) for f in fields(train)}, set_path(work, case.name, kind))
    sets = {"test": stages.sample_test(source, cfg.sampling, test_poses), **stages.clip_sets(source)}
    torch.save({"sets": sets, "bbox_diagonal": diag}, set_path(work, case.name, "eval"))
    info.update(train_poses=int(train.poses.shape[0]), test_poses=int(sets["test"][0].shape[0]), clips=len(sets) - 1)
    return info


def store_run_sets(work: Path, case: Case, cfg, sets: dict) -> dict:
    """Store a finished run's pose sets (its checkpoint's ``sets``) as the case's ``two_step`` and ``eval`` sets
    (the first run of a case), or compare them with the stored ones (later runs).

    Returns:
        ``{"same_train_poses", "max_abs_diff", "train_poses"}`` (and ``"wrote_sets": True`` when stored).
    """
    p_train = set_path(work, case.name, "two_step")
    n = int(sets["train_poses"].shape[0])
    if p_train.is_file():
        a, b = load_sets(work, case.name, "two_step")["poses"], sets["train_poses"]
        same = a.shape == b.shape and bool(torch.equal(a, b))
        diff = float((a - b).abs().max()) if a.shape == b.shape else float("inf")
        return {"same_train_poses": same, "max_abs_diff": diff, "train_poses": n}
    p_train.parent.mkdir(parents=True, exist_ok=True)
    source = load_source(cfg)
    ev = {"test": (sets["test_poses"], sets["test_vertices"]), **stages.clip_sets(source)}
    torch.save({"sets": ev, "bbox_diagonal": float(source.bbox_diagonal())}, set_path(work, case.name, "eval"))
    train = {"poses": sets["train_poses"], "vertices": sets["train_vertices"], "dependency": sets["dependency"],
             "kind": sets["kind"]}  # fmt: skip
    torch.save(train, p_train)
    return {"same_train_poses": True, "max_abs_diff": 0.0, "train_poses": n, "wrote_sets": True}


def load_sets(work: Path, case: str, kind: str) -> dict:
    """A stored pose set (see :func:`prepare_sets`); a FileNotFoundError saying to prepare it first."""
    p = set_path(work, case, kind)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: pose set not prepared (run the case's 'prepare' job first)")
    return torch.load(p, weights_only=True)
