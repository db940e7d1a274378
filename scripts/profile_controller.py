#!/usr/bin/env python
"""Time (CPU seconds, one thread) and profile the controller stage of a finished run, on its own data.

    OMP_NUM_THREADS=1 python scripts/profile_controller.py runs/quadruped_dqs [controller.KEY=VALUE ...]
        [--top 14] [--baseline-commit REV]

Loads the run (:func:`torchrig.pipeline.load_finished_run`: its fit and training poses from ``checkpoints/state.pt``),
then runs :func:`torchrig.stages.fit_controller` with the run's ``controller`` config (and the given overrides),
timed, and prints the held-out RMSE through that controller before refine (% of the bbox diagonal); then once
more under cProfile (``--top`` rows; 0: no profile). With ``--baseline-commit`` the stage also runs, in the same
process and first, with the LASSO solver (``torchrig/controller/lasso.py``, ``lasso_newton.py``) of that git
revision, and the two controllers are compared (largest coefficient difference, same zero pattern).
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import sys
import time
from pathlib import Path

import torch

from torchrig import controller as controller_mod
from torchrig import stages
from torchrig.errors import TorchrigError
from torchrig.pipeline import load_finished_run


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir", type=Path, help="a finished run directory")
    parser.add_argument("--top", type=int, default=14, help="profile rows to print (default 14; 0: no profile)")
    parser.add_argument("--baseline-commit", default=None, help="also time the LASSO solver of this git revision")
    parser.add_argument("overrides", nargs="*", help="controller.KEY=VALUE overrides of the run's config")
    args = parser.parse_args(argv)
    try:
        run = load_finished_run(args.run_dir, overrides=args.overrides)
        fit = run.fit()
    except TorchrigError as e:  # not a finished run directory, a bad override: one clear line
        print(f"error: {e}", file=sys.stderr)
        return 2
    cfg, sets, source = run.cfg, run.pose_set_values, run.source
    torch.set_num_threads(1)
    Q, J, H = sets.train.poses.shape[0], source.num_joints, fit.rig.num_helpers
    test = {"test": (sets.test_poses, sets.test_vertices)}

    def stage():
        return stages.fit_controller(sets.train.poses, source.skeleton, fit.rig, fit.motion, cfg.controller)

    def timed(label: str):
        t0 = time.process_time()
        module = stage()
        seconds = time.process_time() - t0
        rmse = stages.error_table(stages.Converted(fit.rig, module), test, source.bbox_diagonal())["test"]["rmse_pct"]
        print(f"{args.run_dir.name} [{label}]: controller stage {seconds:.2f} CPU s ({Q} poses, {J} joints, "
              f"{H} helpers), held-out RMSE before refine {rmse:.4f} %")  # fmt: skip
        return module, seconds, rmse

    base = None
    if args.baseline_commit:
        from torchrig.bench.controller_timing import load_baseline  # lazy: only for --baseline-commit

        current = controller_mod.lasso_cv
        controller_mod.lasso_cv = load_baseline(args.baseline_commit).lasso_cv
        try:
            base = timed(args.baseline_commit)
        finally:
            controller_mod.lasso_cv = current
    new = timed("this tree")
    if base is not None:
        cb, cn = base[0].effective_coef(), new[0].effective_coef()
        print(f"baseline vs this tree: {base[1]:.2f} -> {new[1]:.2f} CPU s ({base[1] / new[1]:.1f}x), held-out RMSE "
              f"{base[2]:.4f} -> {new[2]:.4f} %; same zero pattern: {torch.equal(cb == 0, cn == 0)}; "
              f"max |coef diff| {float((cb - cn).abs().max()):.1e}")  # fmt: skip
    if args.top > 0:
        prof = cProfile.Profile()
        prof.enable()
        stage()
        prof.disable()
        pstats.Stats(prof).sort_stats("cumulative").print_stats(args.top)
    return 0


if __name__ == "__main__":
    sys.exit(main())
