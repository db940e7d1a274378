#!/usr/bin/env python
"""Time (CPU seconds, one thread) and profile the controller stage of a finished run, on its own data.

    OMP_NUM_THREADS=1 python scripts/profile_controller.py runs/quadruped_dqs [controller.KEY=VALUE ...] [--top 14]

Rebuilds the run's fit from ``checkpoints/state.pt`` (plain data, ``weights_only=True``) and its training poses,
then runs :func:`torchrig.stages.fit_controller` with the run's ``controller`` config (and the given overrides)
under cProfile, and prints the held-out RMSE through that controller before refine (% of the bbox diagonal).
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import sys
import time
from pathlib import Path

import torch

from torchrig import stages
from torchrig.config import load_config
from torchrig.rundir import load_checkpoint


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir", type=Path, help="a finished run directory")
    parser.add_argument("--top", type=int, default=14, help="profile rows to print (default 14)")
    parser.add_argument("overrides", nargs="*", help="controller.KEY=VALUE overrides of the run's config")
    args = parser.parse_args(argv)
    cfg = load_config(args.run_dir / "config.yaml", args.overrides)
    state = load_checkpoint(args.run_dir / "checkpoints" / "state.pt")
    fit = stages.restore_fit(cfg.fit_config(), state["fit"])
    sets = stages.PoseSets.from_state(state["sets"])
    source = stages.load_source(cfg.source, dtype=cfg.run.dtype)
    torch.set_num_threads(1)
    prof = cProfile.Profile()
    t0 = time.process_time()
    prof.enable()
    module = stages.fit_controller(sets.train.poses, source.skeleton, fit.rig, fit.motion, cfg.controller)
    prof.disable()
    seconds = time.process_time() - t0
    Q, J, H = sets.train.poses.shape[0], source.num_joints, fit.rig.num_helpers
    test = {"test": (sets.test_poses, sets.test_vertices)}
    rmse = stages.error_table(stages.Converted(fit.rig, module), test, source.bbox_diagonal())["test"]["rmse_pct"]
    print(
        f"{args.run_dir.name}: controller stage {seconds:.2f} CPU s ({Q} poses, {J} joints, {H} helpers), "
        f"held-out RMSE before refine {rmse:.4f} %"
    )
    pstats.Stats(prof).sort_stats("cumulative").print_stats(args.top)
    return 0


if __name__ == "__main__":
    sys.exit(main())
