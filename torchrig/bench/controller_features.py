"""Controller feature sets: the held-out error through the controller of each.

    python -m torchrig.bench.controller_features [--cases muscle_leg psd_arm cylinder] [--work runs/bench]

Per case: the case's pose sets (:func:`torchrig.bench.cases.prepare_sets`, computed into ``--work`` if
missing), one SSDS fit with the case's config (:func:`torchrig.stages.fit`: non-rigid helpers, no refine), then the
LASSO controller stage (:func:`torchrig.stages.fit_controller`)
with each feature set, its alpha chosen per target by 5-fold CV on the training poses
(the held-back poses; the pipeline's 1-SE rule), and the converted rig evaluated through each
controller on the held-out random poses. Feature sets (:mod:`torchrig.controller.features`):

- ``linear``: the 3J base features only (``interactions="none"``);
- ``joint d2`` (the default), ``joint d3``: monomials within a joint, degree 2 / 3;
- ``parent d2``, ``parent d3``: plus the mixed monomials of each joint and its parent.

Reported: held-out RMSE (% of the bbox diagonal) through the controller, the training-pose RMSE
through it, the number of features and of nonzero coefficients, and the controller fit time.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

from torchrig import stages
from torchrig.bench.cases import case_config, get_case, load_sets, prepare_sets, set_path
from torchrig.pipeline import load_source
from torchrig.stages import Converted, TrainingPoses

__all__ = ["FEATURE_SETS", "main"]

FEATURE_SETS = {
    "linear": dict(degree=1, interactions="none"),
    "joint d2": dict(degree=2, interactions="joint"),
    "joint d3": dict(degree=3, interactions="joint"),
    "parent d2": dict(degree=2, interactions="parent"),
    "parent d3": dict(degree=3, interactions="parent"),
}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cases", nargs="+", default=["muscle_leg", "psd_arm", "cylinder"])
    p.add_argument("--work", default="runs/bench")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    torch.set_num_threads(1)
    print("command: python -m torchrig.bench.controller_features " + " ".join(sys.argv[1:] if argv is None else argv))
    rows = []
    for name in args.cases:
        case = get_case(name)
        cfg = case_config(case)
        if not set_path(Path(args.work), name, "eval").is_file():
            prepare_sets(case, cfg, Path(args.work))
        src = load_source(cfg)
        train, ev = load_sets(args.work, name, "two_step"), load_sets(args.work, name, "eval")
        tp, ty = ev["sets"]["test"]
        t0 = time.perf_counter()
        train_poses = TrainingPoses(**train)
        fit = stages.fit(src, train_poses, cfg.fit_config())
        fit_s = time.perf_counter() - t0
        rig = fit.rig
        print(f"{name}: J={src.skeleton.num_joints} H={rig.num_helpers} Q={train['poses'].shape[0]} fit {fit_s:.1f} s")
        for label, opts in FEATURE_SETS.items():
            t0 = time.perf_counter()
            controller = replace(cfg.controller, **opts)
            module = stages.fit_controller(train_poses.poses, src.skeleton, rig, fit.motion, controller)
            secs = time.perf_counter() - t0
            errors = stages.error_table(Converted(rig, module), {"test": (tp, ty), "train": (train_poses.poses,
                                        train_poses.vertices)}, ev["bbox_diagonal"])  # fmt: skip
            held, tr = errors["test"]["rmse_pct"], errors["train"]["rmse_pct"]
            P, nonzero = module.num_features, int(module.mask.sum())
            rows.append((name, label, P, nonzero, held, tr, secs))
            print(f"  {label}: P={P} nonzero={nonzero} held-out {held:.4f}% train {tr:.4f}% ({secs:.2f} s)", flush=True)
    print("\n| case | features | P | nonzero coef | held-out RMSE % | train RMSE % | controller s |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]} | {r[3]} | {r[4]:.4f} | {r[5]:.4f} | {r[6]:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
