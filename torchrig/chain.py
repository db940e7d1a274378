"""The conversion in memory, written once: range of motion + sampling -> SSDS fit -> controller -> refine.

:func:`convert_in_memory` runs the stages of :mod:`torchrig.stages` in order on a source rig and returns the
converted rig. Every caller that converts runs it: the pipeline (:func:`torchrig.pipeline.convert` adds the run
directory, checkpoints, TensorBoard, export and evaluation), the benchmark (:mod:`torchrig.bench.methods`) and the
scripts that vary one stage (``scripts/bench_insertion.py``, ``scripts/fidelity_ablation.py``).

What a caller does between stages goes into a :class:`ChainCallbacks` (every method does nothing by default), as
Dem Bones calls back at the end of each iteration: time a stage, save a checkpoint, read the peak memory so far.
A :class:`Resume` gives what an earlier, interrupted run already computed (its pose sets, its fit).
"""

from __future__ import annotations

from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass

from torchrig import stages
from torchrig.config import TrainConfig
from torchrig.deformers.base import Deformer
from torchrig.fit.ssds import SSDSFitter
from torchrig.fit.summary import fit_summary
from torchrig.rig import ConvertedRig
from torchrig.sampling.rom import set_rom
from torchrig.sanity import check_lbs_refit, check_rest_pose
from torchrig.stages import Converted, FitResult, PoseSets

__all__ = ["ChainCallbacks", "Resume", "ChainResult", "convert_in_memory", "STAGES"]

#: the chain's stages, in order (the names :meth:`ChainCallbacks.stage` is called with)
STAGES = ("sampling", "fit", "controller", "refine")


class ChainCallbacks:
    """Called by :func:`convert_in_memory` around and between its stages; override what you need."""

    def stage(self, name: str) -> AbstractContextManager[None]:
        """A context around each stage that runs (a name of :data:`STAGES`), e.g. to time it."""
        return nullcontext()

    def on_rom(self, table: dict) -> None:
        """The range of motion was set (``table``: :func:`torchrig.sampling.rom.limits_table`)."""

    def on_sampled(self, sets: PoseSets) -> None:
        """The pose sets were sampled (inside the ``sampling`` stage; not called when :class:`Resume` gave them)."""

    def on_fit_round(self, fitter: SSDSFitter, info: dict) -> None:
        """A round of the SSDS fit ended (``info``: that round's history entry)."""

    def on_fitted(self, fit: FitResult, restored: bool) -> None:
        """The fit is done (inside the ``fit`` stage); ``restored``: it came from :attr:`Resume.fit_state`."""


@dataclass
class Resume:
    """What an interrupted run already has: its pose ``sets``, and a fitter ``state_dict()`` in ``fit_state``
    (a finished fit when ``fit_done``, restored without fitting; otherwise the fit continues from it)."""

    sets: PoseSets | None = None
    fit_state: dict | None = None
    fit_done: bool = False


@dataclass
class ChainResult:
    """The chain's outputs: the pose ``sets``, the fit's ``history`` (one dict per round) and ``fit_stage_seconds``,
    the rig after the controller stage (``controlled``) and the final rig (``converted``: after refine, or
    ``controlled`` itself when refine did not run, ``refined`` False)."""

    sets: PoseSets
    fit_history: list[dict]
    fit_stage_seconds: dict[str, float]
    controlled: Converted
    converted: Converted
    refined: bool
    fit_summary: dict  # the fit section of metrics.json, without the controller's loss (torchrig.fit.summary)
    lbs_rig: ConvertedRig | None  # the fit before its first helper, where that is the LBS-only fit (FitResult.lbs_rig)


def convert_in_memory(
    source: Deformer,
    cfg: TrainConfig,
    callbacks: ChainCallbacks | None = None,
    resume: Resume | None = None,
    refine: bool | None = None,
    tb=None,
) -> ChainResult:
    """Convert ``source`` as ``cfg`` says, in memory: range of motion and sampling (the sample stage), SSDS fit,
    LASSO controller, refine.

    Args:
        source: the source rig; its skeleton's limits are set to ``cfg.sampling``'s range of motion.
        cfg: the whole config (each stage reads its own section).
        callbacks: what to run between stages (:class:`ChainCallbacks`).
        resume: pose sets and fit state of an interrupted run (:class:`Resume`).
        refine: run the refine stage (default ``cfg.refine.enabled``); a rig without helpers is never refined.
        tb: a TensorBoard ``SummaryWriter`` for the refine stage's curves (None: none).

    Raises:
        RunError: too few training poses; ConfigError / FitDivergedError from the fit (:func:`torchrig.stages.fit`);
        InconsistentSourceError: the source is not what its skinning says (:mod:`torchrig.sanity`).
    """
    cb = callbacks or ChainCallbacks()
    resume = resume or Resume()
    check_rest_pose(source)  # a bind mesh that is not the source's rest mesh fails here (torchrig.sanity)
    # 1. sample: the range of motion, then the training poses (two-step) and the held-out poses
    cb.on_rom(set_rom(cfg.sampling, source))
    with cb.stage("sampling"):
        sets = resume.sets
        if sets is None:
            sets = stages.sample(source, cfg.sampling, cfg.run.seed, controller=cfg.controller)
            cb.on_sampled(sets)
    train = sets.train
    stages.check_enough_poses(train, source, cfg.controller, cfg.fit.helper_budget())
    # 2. SSDS fit: weights + per-pose helper transforms, helpers inserted one by one
    with cb.stage("fit"):
        if resume.fit_done and resume.fit_state is not None:
            fit = stages.restore_fit(cfg.fit_config(), resume.fit_state)
        else:
            fit = stages.fit(source, train, cfg.fit_config(), [cb.on_fit_round], resume.fit_state)
        cb.on_fitted(fit, restored=resume.fit_done and resume.fit_state is not None)
    check_lbs_refit(fit.history, source, train.vertices)  # targets the skeleton cannot explain fail here
    history, stage_seconds = fit.history, dict(fit.stage_seconds)
    # 3. controller: LASSO from pose features to each helper's local TRS
    with cb.stage("controller"):
        module = stages.fit_controller(train.poses, source.skeleton, fit.rig, fit.motion, cfg.controller)
    controlled = Converted(fit.rig, module)
    summary, lbs_rig = fit_summary(fit.fitter, train.vertices, source.bbox_diagonal(), None), fit.lbs_rig
    del fit  # the fitter's per-pose state is not needed any more (the peak memory of refine)
    # 4. refine: weights and controller end to end, through the controller
    converted = controlled
    do_refine = cfg.refine.enabled if refine is None else refine
    if do_refine and controlled.rig.num_helpers > 0:
        with cb.stage("refine"):
            converted = stages.refine(controlled, train, cfg.refine, tb=tb, bbox_diagonal=source.bbox_diagonal())
    return ChainResult(
        sets, history, stage_seconds, controlled, converted, converted is not controlled, summary, lbs_rig
    )
