#!/usr/bin/env python
"""Helper insertion benchmark: where the helpers go and the held-out error vs the helper count H.

    python scripts/bench_insertion.py --cases muscle_leg branched_dm --helpers 2 4 6 8 --candidates 1 6 \
        --out docs/insertion_error_vs_h.png [key=value overrides, e.g. refine.method=joint]

Per case, H and ``fit.insertion_candidates``: the conversion's chain in process
(:func:`torchrig.chain.convert_in_memory`: range of motion and sampling, SSDS fit, LASSO controller, refine)
and the RMSE through the controller (:func:`torchrig.stages.error_table`, the in-memory rig before export)
on the held-out random poses, in % of the bbox diagonal. Cases:
a config name under configs/, or ``branched_dm``: the branched demo's Y-shaped tube as a Delta Mush
source (a synthetic multi-limb case with non-rigid deformation). Prints a table, writes the rows as
JSON next to the PNG, and plots held-out RMSE vs H.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

from torchrig.chain import convert_in_memory
from torchrig.config import load_config
from torchrig.deformers.delta_mush import DeltaMushDeformer
from torchrig.demos import make_demo
from torchrig.pipeline import load_source
from torchrig.stages import error_table

ROOT = Path(__file__).resolve().parents[1]


def _source(case: str, cfg):
    if case != "branched_dm":
        return load_source(cfg)
    b = make_demo("branched", dtype=getattr(torch, cfg.run.dtype))
    return DeltaMushDeformer(b.mesh, name="branched_dm", iterations=10, step=0.5)


def run_case(case: str, helpers: int, candidates: int, overrides: list[str]) -> dict:
    config = ROOT / "configs" / ("branched.yaml" if case == "branched_dm" else f"{case}.yaml")
    cfg = load_config(config, overrides)
    cfg.fit = replace(cfg.fit, max_helpers=helpers, insertion_candidates=candidates)
    torch.manual_seed(cfg.run.seed)
    src = _source(case, cfg)
    t0 = time.perf_counter()
    chain = convert_in_memory(src, cfg)
    sets, rig = chain.sets, chain.converted.rig
    held_out = {"train": (sets.train.poses, sets.train.vertices), "test": (sets.test_poses, sets.test_vertices)}
    errors = error_table(chain.converted, held_out, src.bbox_diagonal())
    names = src.skeleton.names
    return {
        "case": case,
        "H": rig.num_helpers,
        "candidates": candidates,
        "parents": [names[int(p)] for p in rig.helper_parents],
        "fit_rmse_pct": chain.fit_history[-1]["rmse_pct_bbox"],
        "train_rmse_pct": errors["train"]["rmse_pct"],
        "test_rmse_pct": errors["test"]["rmse_pct"],
        "seconds": time.perf_counter() - t0,
    }


def plot(rows: list[dict], out: Path) -> None:
    import matplotlib  # lazy: matplotlib (~1 s) only where the plot is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = sorted({r["case"] for r in rows})
    fig, axes = plt.subplots(1, len(cases), figsize=(5 * len(cases), 4), squeeze=False)
    for ax, case in zip(axes[0], cases, strict=True):
        for cand in sorted({r["candidates"] for r in rows}):
            pts = sorted((r["H"], r["test_rmse_pct"]) for r in rows if r["case"] == case and r["candidates"] == cand)
            label = "worst vertex (candidates=1)" if cand == 1 else f"best of {cand} whole-body candidates"
            ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-", label=label)
        ax.set_title(f"{case}: torchrig, held-out random poses")
        ax.set_xlabel("helpers H")
        ax.set_ylabel("RMSE through the controller, % of bbox diagonal")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cases", nargs="+", default=["muscle_leg", "branched_dm"])
    parser.add_argument("--helpers", nargs="+", type=int, default=[2, 4, 6, 8])
    parser.add_argument("--candidates", nargs="+", type=int, default=[1, 6])
    parser.add_argument("--out", default=str(ROOT / "docs" / "insertion_error_vs_h.png"))
    parser.add_argument("overrides", nargs="*", help="section.key=value config overrides")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    rows = []
    print(f"{'case':<12} {'H':>2} {'cand':>4} {'fit %':>7} {'train %':>8} {'test %':>7} {'s':>5}  helper parents")
    for case in args.cases:
        for h in args.helpers:
            for cand in args.candidates:
                r = run_case(case, h, cand, args.overrides)
                rows.append(r)
                print(
                    f"{case:<12} {r['H']:>2} {cand:>4} {r['fit_rmse_pct']:>7.4f} {r['train_rmse_pct']:>8.4f} "
                    f"{r['test_rmse_pct']:>7.4f} {r['seconds']:>5.0f}  {', '.join(r['parents'])}",
                    flush=True,
                )
    out = Path(args.out)
    plot(rows, out)
    out.with_suffix(".json").write_text(json.dumps(rows, indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
