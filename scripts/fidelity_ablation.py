#!/usr/bin/env python
"""Refine variants on a finished run's fit, measured on every pose set (train, held-out test, each clip).

    OMP_NUM_THREADS=1 PYTHONPATH=. python scripts/fidelity_ablation.py RUN_DIR "resolve='none'" "iterations=1500" ...

The run's chain (:func:`torchrig.chain.convert_in_memory`) continues from its checkpoint: the fit is restored
from ``RUN_DIR/checkpoints/state.pt`` and the controller refitted with the run's config (deterministic), so every
row starts from the same SSDS fit and LASSO controller. Each argument is a set of ``RefineConfig`` fields (Python
keyword syntax) changed from the run's ``refine`` section (``""`` is the run's own refine; ``resolve=...`` chooses
the NNLS weight re-solves around it). Each row prints the RMSE through the controller (% of the bbox diagonal) on
the run's evaluation sets (those of ``metrics.json``), the controller's non-zeros and the refine's CPU seconds.
"""

from __future__ import annotations

import argparse
import ast
import sys
import time
from dataclasses import replace

import torch

from torchrig import stages
from torchrig.chain import convert_in_memory
from torchrig.errors import TorchrigError
from torchrig.pipeline import load_finished_run


def _fields(text: str) -> dict:
    call = ast.parse(f"dict({text})", mode="eval").body
    return {k.arg: ast.literal_eval(k.value) for k in call.keywords}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir", help="a finished run directory")
    parser.add_argument("variants", nargs="*", help="RefineConfig fields in Python keyword syntax, one row each")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    try:
        run = load_finished_run(args.run_dir)
        variants = [_fields(a) for a in args.variants]
    except (TorchrigError, SyntaxError, ValueError) as e:  # not a finished run, a variant that is not keywords
        print(f"error: {e}", file=sys.stderr)
        return 2
    diag = run.source.bbox_diagonal()
    chain = convert_in_memory(run.source, run.cfg, resume=run.resume(), refine=False)
    controlled, train = chain.controlled, chain.sets.train

    def report(name: str, converted: stages.Converted, seconds: float) -> None:
        table = stages.error_table(converted, run.pose_sets, diag)
        cols = " ".join(f"{k} {v['rmse_pct']:.4f}" for k, v in table.items())
        nnz = int((converted.module.effective_coef() != 0).sum())
        print(f"{name}: {cols} nnz {nnz} {seconds:.1f}s", flush=True)

    fit_rmse = chain.fit_history[-1]["rmse_pct_bbox"]
    print(args.run_dir, "H", controlled.rig.num_helpers, "SSDS train %", f"{fit_rmse:.4f}", flush=True)
    report("no refine", controlled, 0.0)
    for v in variants:
        t0 = time.process_time()
        refined = stages.refine(controlled, train, replace(run.cfg.refine, **v), bbox_diagonal=diag)
        report(str(v), refined, time.process_time() - t0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
