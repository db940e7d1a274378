#!/usr/bin/env python
"""Refine variants on a finished run's fit, measured on every pose set (train, held-out test, each clip).

    OMP_NUM_THREADS=1 PYTHONPATH=. python scripts/fidelity_ablation.py RUN_DIR "resolve='none'" "iterations=1500" ...

The fit is restored from ``RUN_DIR/checkpoints/state.pt`` and the controller refitted with the run's config
(deterministic), so every row starts from the same SSDS fit and LASSO controller. Each argument is a set of
``RefineConfig`` fields (Python keyword syntax) changed from the run's ``refine`` section (``""`` is the run's own
refine; ``resolve=...`` chooses the NNLS weight re-solves around it). Each row prints the RMSE through the
controller (% of the bbox diagonal) on the training poses, the held-out test poses and the source's animation clips
(the sets of ``metrics.json``), the controller's non-zeros and the refine's CPU seconds. (It replaces the earlier
``scripts/refine_ablation.py``, which printed the train and test columns only.)
"""

from __future__ import annotations

import ast
import sys
import time
from dataclasses import replace

import torch

from torchrig.config import load_config
from torchrig.pipeline import load_source
from torchrig.refine import refine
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

    def report(name, r, m, seconds):
        table = error_table(Converted(r, m), pose_sets, diag)
        cols = " ".join(f"{k} {v['rmse_pct']:.4f}" for k, v in table.items())
        print(f"{name}: {cols} nnz {int((m.effective_coef() != 0).sum())} {seconds:.1f}s", flush=True)

    print(run, "H", rig.num_helpers, "SSDS train %", f"{fitted.history[-1]['rmse_pct_bbox']:.4f}", flush=True)
    report("no refine", rig, module, 0.0)
    for v in variants:
        t0 = time.process_time()
        r2, m2 = refine(rig, module, poses, targets, replace(cfg.refine, **v), bbox_diagonal=diag)
        report(str(v), r2, m2, time.process_time() - t0)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
