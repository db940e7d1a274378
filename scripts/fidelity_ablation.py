#!/usr/bin/env python
"""Refine variants on a finished run's fit, measured on every pose set (train, held-out test, each clip).

    OMP_NUM_THREADS=1 PYTHONPATH=. python scripts/fidelity_ablation.py RUN_DIR "iterations=1500" "lr=3e-3" ...

Like ``scripts/refine_ablation.py`` (same SSDS fit restored from ``RUN_DIR/checkpoints/state.pt``, the controller
refitted with the run's config, deterministic), but each row also reports the source's animation clips, the sets
of ``metrics.json``. Each argument is a set of ``RefineConfig`` fields (Python keyword syntax) changed from the
run's ``refine`` section; ``""`` is the run's own refine. Two extra keys: ``pre_resolve=True`` re-solves every
vertex's weights by top-K NNLS against the skeleton and the *controller-predicted* helper transforms on the training
poses before refine (:func:`torchrig.baselines.resolve.resolve_weights`, the strongest peer's step), and
``post_resolve=True`` after it. RMSE through the controller, % of the bbox diagonal.
"""

from __future__ import annotations

import ast
import sys
import time
from dataclasses import replace

import torch

from torchrig.baselines.resolve import resolve_weights
from torchrig.config import load_config
from torchrig.fit.refine import refine
from torchrig.pipeline import load_source
from torchrig.rundir import load_checkpoint
from torchrig.stages import Converted, clip_sets, error_table, fit_controller, restore_fit


def _fields(text: str) -> dict:
    call = ast.parse(f"dict({text})", mode="eval").body
    return {k.arg: ast.literal_eval(k.value) for k in call.keywords}


def main(argv: list[str]) -> int:
    torch.set_num_threads(1)
    run, variants = argv[0], [_fields(a) for a in argv[1:]]
    cfg = load_config(f"{run}/config.yaml")
    src = load_source(cfg)
    diag = src.bbox_diagonal()
    state = load_checkpoint(f"{run}/checkpoints/state.pt")  # weights_only=True: plain data, never code
    sets = state["sets"]
    poses, targets = sets["train_poses"], sets["train_vertices"]
    fitted = restore_fit(cfg.fit_config(), state["fit"])
    rig = fitted.rig
    module = fit_controller(poses, src.skeleton, rig, fitted.motion, cfg.controller)
    pose_sets = {"train": (poses, targets), "test": (sets["test_poses"], sets["test_vertices"]), **clip_sets(src)}

    def resolve(r, m):
        with torch.no_grad():
            bones = r.bone_transforms(poses, *(x.to(r.bind_vertices) for x in m(poses.to(torch.float32))))
        res = resolve_weights(r.bind_vertices, r.faces, bones, targets, r.weight_indices, r.weight_values,
                              max_influences=r.max_influences)  # fmt: skip
        print(f"  resolve: train {100 * res.rmse_before / diag:.4f} -> {100 * res.rmse_after / diag:.4f}, "
              f"{res.changed} vertices changed", flush=True)  # fmt: skip
        return replace(r, weight_indices=res.weight_indices, weight_values=res.weight_values.to(r.weight_values))

    def report(name, r, m, seconds):
        table = error_table(Converted(r, m), pose_sets, diag)
        cols = " ".join(f"{k} {v['rmse_pct']:.4f}" for k, v in table.items())
        print(f"{name}: {cols} nnz {int((m.effective_coef() != 0).sum())} {seconds:.1f}s", flush=True)

    print(run, "H", rig.num_helpers, "SSDS train %", f"{fitted.history[-1]['rmse_pct_bbox']:.4f}", flush=True)
    report("no refine", rig, module, 0.0)
    for v in variants:
        t0 = time.process_time()
        v = dict(v)
        pre, post = v.pop("pre_resolve", False), v.pop("post_resolve", False)
        r2 = resolve(rig, module) if pre else rig
        r2, m2 = refine(r2, module, poses, targets, replace(cfg.refine, **v), bbox_diagonal=diag)
        if post:
            r2 = resolve(r2, m2)
        name = str(v) + (" pre_resolve" if pre else "") + (" post_resolve" if post else "")
        report(name, r2, m2, time.process_time() - t0)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
