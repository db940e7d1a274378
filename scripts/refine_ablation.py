#!/usr/bin/env python
"""Refine ablation on a finished run's fit: the same SSDS fit and LASSO controller, several refine settings.

    python scripts/refine_ablation.py RUN_DIR "method='masked'" "method='joint',learn_pattern=True,l1=1e-2" ...

Each argument is a set of ``RefineConfig`` fields (Python keyword syntax). The fit is restored from
``RUN_DIR/checkpoints/state.pt``, the controller refitted with the run's config (deterministic), and
each refine's RMSE through the controller (``rig.deform(q, *controller(q))``) is printed for the
training poses and the held-out test poses (% of the bbox diagonal), with the controller's non-zeros.
"""

from __future__ import annotations

import ast
import sys
import time
from dataclasses import replace

import torch

from torchrig.config import load_config
from torchrig.fit.refine import refine
from torchrig.pipeline import load_source
from torchrig.rundir import load_checkpoint
from torchrig.stages import fit_controller, restore_fit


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

    def rmse(r, m, p, y):
        with torch.no_grad():
            return 100 * float(((r.deform(p, *m(p.to(torch.float32))) - y) ** 2).sum(-1).mean()) ** 0.5 / diag

    def report(name, r, m, seconds):
        tr, te = rmse(r, m, poses, targets), rmse(r, m, sets["test_poses"], sets["test_vertices"])
        nnz = int((m.effective_coef() != 0).sum())
        print(f"{name}: train {tr:.4f} test {te:.4f} nnz {nnz} {seconds:.1f}s", flush=True)

    print(run, "H", rig.num_helpers)
    report("no refine", rig, module, 0.0)
    for v in variants:
        t0 = time.time()
        r2, m2 = refine(rig, module, poses, targets, replace(cfg.refine, **v), bbox_diagonal=diag)
        report(str(v), r2, m2, time.time() - t0)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
