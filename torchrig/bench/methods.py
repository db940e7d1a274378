"""The methods the benchmark compares, each producing a runtime rig (LBS + helpers + controller).

=====================  ===========================================================================
row                    what it is
=====================  ===========================================================================
``lbs``                LBS only: the skeleton's weights re-fitted, no helpers (SSDS with ``H = 0``;
                       what Maya's Bake Deformer gives)
``rigid``              rigid helpers (scale fixed to 1, Mukai I3D 2015): SSDS with
                       ``rigid_helpers=True`` + LASSO controller
``rigid_refined``      the same after refine, reported only if the refined controller still predicts
                       scale 1 (an anchored controller, the default, cannot move it: its scale
                       coefficients are zero and masked, its intercept frozen)
``nonrigid``           torchrig's non-rigid helpers: SSDS + LASSO controller, before refine
``nonrigid_refined``   the same after the end-to-end refine stage (torchrig's final method)
``dembones``           Dem Bones (py-dem-bones) solving rigid helpers with the skeleton locked, on the
                       same training poses, + the same LASSO controller fitted to its helper transforms
``dembones_resolved``  the same + one top-K NNLS re-solve of all weights against the skeleton and the
                       controller's *predicted* helper transforms on the training poses
                       (:func:`torchrig.refine.weight_solve.resolve_weights`): the strongest peer
=====================  ===========================================================================

A *method* (``lbs``, ``rigid``, ``nonrigid``, ``dembones``) is one fit; ``rigid`` and ``nonrigid`` yield
two rows (before and after refine). Every row is evaluated on held-out poses **through its controller**
(never with per-pose fitted helper transforms): :func:`torchrig.stages.predict`.

torchrig's methods run the conversion's own chain (:func:`torchrig.chain.convert_in_memory`) on the case's
stored pose sets with the case's config (``fit.max_helpers``, ``fit.rigid_helpers`` set per method); Dem Bones
replaces the fit stage and reuses the controller stage (:func:`torchrig.stages.fit_controller`).
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass, field, replace

import torch
from torch import Tensor

from torchrig import stages
from torchrig.chain import ChainCallbacks, Resume, convert_in_memory
from torchrig.stages import Converted, HelperMotion, PoseSets, TrainingPoses, predict

__all__ = [
    "METHODS",
    "ROW_LABELS",
    "Result",
    "run_method",
    "predict",
    "evaluate_rows",
    "fit_controller",
]

#: method -> the rows it produces
METHODS: dict[str, tuple[str, ...]] = {
    "lbs": ("lbs",),
    "rigid": ("rigid", "rigid_refined"),
    "nonrigid": ("nonrigid", "nonrigid_refined"),
    "dembones": ("dembones", "dembones_resolved"),
}

ROW_LABELS = {
    "lbs": "LBS only (weights re-fitted)",
    "rigid": "rigid helpers (I3D 2015)",
    "rigid_refined": "rigid helpers + refine",
    "nonrigid": "non-rigid helpers",
    "nonrigid_refined": "non-rigid helpers + refine",
    "dembones": "Dem Bones + LASSO",
    "dembones_resolved": "Dem Bones + LASSO + NNLS re-solve",
}


@dataclass
class Result:
    """One row: a converted rig and the cost of producing it.

    Attributes:
        row: row key (see :data:`ROW_LABELS`).
        rig: the :class:`torchrig.rig.ConvertedRig`.
        module: its :class:`torchrig.controller.ControllerModule` (None for Dem Bones without helpers).
        seconds: wall seconds per stage that produced this row (``fit``, ``controller``, ``refine``, ...).
        detail: extra numbers (fit sub-stages, training RMSE of the per-pose fit, rounds, ...).
    """

    row: str
    rig: object
    module: object | None
    seconds: dict[str, float]
    detail: dict = field(default_factory=dict)

    @property
    def helpers(self) -> int:
        return int(self.rig.num_helpers)

    @property
    def influences(self) -> int:
        return int(self.rig.max_influences)


def fit_controller(cfg, poses: Tensor, skeleton, t: Tensor, q: Tensor, s: Tensor, rig):
    """The controller stage (:func:`torchrig.stages.fit_controller`, ``cfg.controller``) on per-pose helper TRS
    ``(Q, H, 3|4|3)``, timed. Returns ``(ControllerModule (float32), seconds)``."""
    t0 = time.perf_counter()
    module = stages.fit_controller(poses, skeleton, rig, HelperMotion(t, q, s), cfg.controller)
    return module, time.perf_counter() - t0


def _noop(stage: str) -> None:
    pass


class _Timed(ChainCallbacks):
    """Wall seconds of each chain stage that runs, and ``probe(stage)`` at its end (the peak memory so far)."""

    def __init__(self, probe):
        self.seconds: dict[str, float] = {}
        self.probe = probe

    @contextmanager
    def stage(self, name: str):
        t0 = time.perf_counter()
        yield
        if name != "sampling":  # the case's pose sets are given (prepared once per case): nothing to time
            self.seconds[name] = time.perf_counter() - t0
            self.probe(name)


def _torchrig(source, train: dict, cfg, helpers: int, rigid: bool, names: tuple[str, ...], probe) -> list[Result]:
    """The conversion's chain (:func:`torchrig.chain.convert_in_memory`) on the case's pose sets with ``H = helpers``
    (refine when ``names`` has a second row): one Result per name."""
    cfg = replace(cfg, fit=replace(cfg.fit, max_helpers=int(helpers), rigid_helpers=bool(rigid)))
    train = TrainingPoses(**train)  # the held-out sets are the case's, evaluated apart (evaluate_rows)
    sets = PoseSets(train, train.poses[:0], train.vertices[:0])
    timed = _Timed(probe)
    chain = convert_in_memory(source, cfg, timed, Resume(sets=sets), refine=len(names) > 1)
    history = chain.fit_history
    last = history[-1] if history else {}
    detail = {
        "fit_stages": chain.fit_stage_seconds,
        "rounds": len(history),
        "fit_train_rmse_pct": last.get("rmse_pct_bbox", float("nan")),
        "rmse_per_helper_count": _rmse_per_count(history),
    }
    rig, module = chain.controlled.rig, chain.controlled.module
    before = {k: v for k, v in timed.seconds.items() if k != "refine"}
    if rig.num_helpers == 0:  # nothing to refine (the pipeline skips refine too)
        return [Result(n, rig, module, before, detail) for n in names]
    rows = [Result(names[0], rig, module, before, detail)]
    if chain.refined:
        r_rig, r_module = chain.converted.rig, chain.converted.module
        r_detail = dict(detail)
        if rigid:  # a rigid rig must stay rigid: refine may train the scale intercepts of a centred controller
            with torch.no_grad():
                dev = float((r_module(sets.train.poses.to(r_rig.bind_vertices))[2] - 1.0).abs().max())
            r_detail["max_scale_deviation"] = dev
            if dev > 1e-5:
                detail["rigid_refine_skipped"] = f"refine moved a helper scale by {dev:.3g} (not rigid any more)"
                return rows
        rows.append(Result(names[1], r_rig, r_module, dict(timed.seconds), r_detail))
    return rows


def _rmse_per_count(history: list[dict]) -> dict[int, float]:
    """Training RMSE % of the per-pose fit at the last round of each helper count."""
    out: dict[int, float] = {}
    for h in history:
        out[int(h["helpers"])] = float(h["rmse_pct_bbox"])
    return out


def _dembones(source, train: dict, cfg, helpers: int, probe) -> list[Result]:
    from torchrig.baselines.dembones import fit_dembones, to_converted_rig  # lazy: scipy, only for this peer

    poses, targets = train["poses"], train["vertices"]
    with torch.no_grad():
        m = source.skin_transforms(poses.to(source.bind_vertices))
    t0, c0 = time.perf_counter(), time.process_time()
    res = fit_dembones(
        source.bind_vertices, source.faces, m, targets, num_helpers=int(helpers),
        max_influences=cfg.fit.max_influences,
    )  # fmt: skip
    fit_s, cpu = time.perf_counter() - t0, {"fit": time.process_time() - c0}
    probe("fit")
    t0, c0 = time.perf_counter(), time.process_time()
    rig, t, q, s = to_converted_rig(res, source.mesh, poses)
    convert_s, cpu["convert"] = time.perf_counter() - t0, time.process_time() - c0
    detail = {
        "cpu_seconds": cpu,  # process CPU seconds per stage (every thread of the process: with one thread, its work)
        "solver_seconds": res.solver_seconds,
        "fit_train_rmse_pct": 100.0 * res.train_rmse / float(source.bbox_diagonal()),
        "rmse_history": list(res.rmse_history),
        "helper_parents": [source.skeleton.names[int(j)] for j in rig.helper_parents],
    }
    seconds = {"fit": fit_s, "convert": convert_s}
    module = None
    if rig.num_helpers:
        c0 = time.process_time()
        module, seconds["controller"] = fit_controller(cfg, poses, source.skeleton, t, q, s, rig)
        cpu["controller"] = time.process_time() - c0
        probe("controller")
    rows = [Result("dembones", rig, module, seconds, detail)]
    rows.append(_resolved(rig, module, poses, targets, cfg, seconds, detail, float(source.bbox_diagonal())))
    probe("resolve")
    return rows


def _resolved(rig, module, poses: Tensor, targets: Tensor, cfg, seconds: dict, detail: dict, diag: float) -> Result:
    """``dembones_resolved``: the weights re-solved by top-K NNLS against the controller's predicted helpers."""
    from torchrig.refine.weight_solve import resolve_weights  # lazy: scipy, only for this peer

    t0, c0 = time.perf_counter(), time.process_time()
    p = poses.to(rig.bind_vertices)
    with torch.no_grad():  # without helpers (H = 0) the skeleton's transforms alone
        m = rig.bone_transforms(p) if module is None else rig.bone_transforms(p, *(x.to(p) for x in module(p)))
    res = resolve_weights(rig.bind_vertices, rig.faces, m, targets, rig.weight_indices, rig.weight_values,
                          max_influences=cfg.fit.max_influences)  # fmt: skip
    new = replace(rig, weight_indices=res.weight_indices, weight_values=res.weight_values.to(rig.weight_values))
    r_detail = dict(detail, resolve_changed=res.changed, resolve_seconds=res.seconds,
                    resolve_train_rmse_pct_before=100.0 * res.rmse_before / diag,
                    resolve_train_rmse_pct_after=100.0 * res.rmse_after / diag,
                    cpu_seconds=dict(detail.get("cpu_seconds", {}), resolve=time.process_time() - c0))  # fmt: skip
    return Result("dembones_resolved", new, module, dict(seconds, resolve=time.perf_counter() - t0), r_detail)


def run_method(method: str, source, train: dict, cfg, helpers: int, probe=None) -> list[Result]:
    """Fit ``method`` (a key of :data:`METHODS`) on the training set ``{"poses", "vertices", "dependency"}``.

    Args:
        method: ``lbs``, ``rigid``, ``nonrigid`` or ``dembones``.
        source: the source rig (skeleton, bind mesh, skin transforms; it is not asked to deform).
        train: training poses ``(Q, J, 4)``, vertices ``(Q, V, 3)``, optional dependency ``(V, J)``.
        cfg: the case's :class:`torchrig.config.TrainConfig` (fit, controller, refine settings).
        helpers: helper budget ``H`` (ignored by ``lbs``).
        probe: optional ``f(stage)`` called after each stage (``fit``, ``controller``, ``refine``), e.g. to
            read the process's peak memory so far.

    Returns:
        The method's rows (:data:`METHODS`), in order.
    """
    probe = probe or _noop
    if method in ("lbs", "rigid", "nonrigid"):
        h = 0 if method == "lbs" else helpers
        return _torchrig(source, train, cfg, h, rigid=method == "rigid", names=METHODS[method], probe=probe)
    if method == "dembones":
        return _dembones(source, train, cfg, helpers, probe)
    raise KeyError(f"unknown benchmark method {method!r}; valid methods: {', '.join(METHODS)}")


def evaluate_rows(results: list[Result], sets: dict[str, tuple[Tensor, Tensor]], diag: float) -> dict[str, dict]:
    """``{row: {set: error_metrics}}`` of each result on each pose set ``{name: (poses, vertices)}``."""
    return {r.row: stages.error_table(Converted(r.rig, r.module), sets, diag) for r in results}
