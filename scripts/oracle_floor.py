#!/usr/bin/env python
"""The per-pose floor of the model class: the SSDS fit run on the held-out poses themselves (no controller).

    OMP_NUM_THREADS=1 PYTHONPATH=. python scripts/oracle_floor.py RUN_DIR [fit.key=value ...]

Reads the run's config and pose sets (``RUN_DIR/config.yaml``, ``RUN_DIR/checkpoints/state.pt``) and fits SSDS
(the run's ``fit`` section: H helpers, K influences, overrides applied) directly to

- ``test``: the 200 held-out poses only, with a free per-pose helper transform for each of them: the error of
  that fit on those poses is what LBS + H helpers + K influences can reach on them when the controller is
  perfect and nothing has to generalise (neither the weights nor the controller);
- ``train+test``: the training poses and the held-out ones together, reported on the held-out ones (weights shared
  with the training poses, the held-out helper transforms still free per pose);

and prints each one's RMSE on the held-out poses in % of the bbox diagonal, beside the run's own held-out RMSE
through the controller (``metrics.json``). SSDS is a local (block-coordinate) method, so each number is what this
fitter reaches, an upper bound of the model class's true floor, not the floor itself: with helpers that start local
and grow (``fit.helper_growth``) the same H = 8 biped DQS fit reached 0.073 % per pose on its training poses where
the fixed reach had stopped at 0.136 %, and refine and the re-solves can take a pipeline's held-out RMSE below this
number (docs/benchmarks.md, "Measurements behind the defaults").
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

from torchrig.errors import TorchrigError
from torchrig.pipeline import load_finished_run
from torchrig.stages import TrainingPoses, fit


def main(argv: list[str]) -> int:
    torch.set_num_threads(1)
    run, overrides = Path(argv[0]), argv[1:]
    try:
        finished = load_finished_run(run, overrides=overrides)
    except TorchrigError as e:  # not a finished run directory, a bad override: one clear line
        print(f"error: {e}", file=sys.stderr)
        return 2
    cfg, src, sets = finished.cfg, finished.source, finished.pose_set_values
    diag = src.bbox_diagonal()
    tp, ty = sets.test_poses, sets.test_vertices
    fit_cfg = cfg.fit_config()
    metrics = json.loads((run / "metrics.json").read_text()) if (run / "metrics.json").is_file() else {}
    if "sets" in metrics:
        print(f"{run.name}: the run's held-out RMSE through the controller "
              f"{100 * metrics['sets']['test']['rmse'] / metrics['bbox_diagonal']:.4f} %")  # fmt: skip
    print(f"fit: H={fit_cfg.max_helpers} K={fit_cfg.max_influences} overrides {overrides}", flush=True)
    for name, poses, verts in [
        ("test", tp, ty),
        ("train+test", torch.cat([sets.train.poses, tp]), torch.cat([sets.train.vertices, ty])),
    ]:
        t0 = time.process_time()
        res = fit(src, TrainingPoses(poses, verts, None, "random"), replace(fit_cfg, init_weights="auto"))
        n = tp.shape[0]
        with torch.no_grad():
            rec = res.fitter.reconstruct()[-n:]
        rmse = 100 * float(((rec.double() - ty.double()) ** 2).sum(-1).mean().sqrt()) / diag
        print(f"oracle on {name} ({poses.shape[0]} poses, {res.rig.num_helpers} helpers, stop "
              f"{res.fitter.stop_reason_}): held-out per-pose RMSE {rmse:.4f} % ({time.process_time() - t0:.0f} CPU s)",
              flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
