#!/usr/bin/env python
"""The SSDS fit alone, with config overrides, on a finished run's training poses: its per-pose training RMSE.

    OMP_NUM_THREADS=1 PYTHONPATH=. python scripts/fit_sweep.py RUN_DIR [fit.key=value ...]

Reads the run's config (``RUN_DIR/config.yaml``, the overrides applied) and its training poses
(``RUN_DIR/checkpoints/state.pt``), fits SSDS to them (no controller, no refine) and prints one JSON line: the
overrides, the per-pose training RMSE in % of the bbox diagonal (the fitted rig with its fitted per-pose helper
transforms: what the fit itself reaches), its CPU seconds, each helper's parent joint, the training RMSE before
each insertion and at the end (``rmse_at_insertions``: the fit's own history, over the fitted vertices, where a
seam's coincident copies count once), the held-back RMSE through the stand-in controller at each converged helper
count (``heldback_rmse_pct``, :mod:`torchrig.fit.heldback`), the number of rounds and, for a source with skin weights,
the share of the squared error on the vertices of each joint (a vertex counted on the joint it follows most; the
eight largest, ``sse_share_by_joint``). One fit per call, so a sweep is a shell loop and every row is one command.
The run's ``config.yaml`` holds every setting the run had (its defaults included), so give the settings being
compared explicitly. What a fit change does through the whole pipeline is a separate ``scripts/train.py`` run: the
per-pose fit is only where the pipeline starts.
"""

from __future__ import annotations

import json
import sys
import time

import torch

from torchrig.errors import TorchrigError
from torchrig.pipeline import load_finished_run
from torchrig.stages import fit


def main(argv: list[str]) -> int:
    if not argv or argv[0].startswith("-"):
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    try:
        run = load_finished_run(argv[0], overrides=argv[1:])
    except TorchrigError as e:  # not a finished run directory, a bad override: one clear line
        print(f"error: {e}", file=sys.stderr)
        return 2
    cfg, src, overrides = run.cfg, run.source, argv[1:]
    train = run.pose_set_values.train
    targets = train.vertices
    t0 = time.process_time()
    res = fit(src, train, cfg.fit_config())
    cpu = time.process_time() - t0
    with torch.no_grad():
        err = res.fitter.reconstruct().double() - targets.double()
    rmse = 100 * float((err**2).sum(-1).mean().sqrt()) / src.bbox_diagonal()
    hist = res.fitter.history_
    names = src.skeleton.names
    share = {}
    if src.weight_indices is not None:  # where the error is: each vertex's SSE on the joint it follows most
        vertex_sse = (err**2).sum((0, 2))
        dominant = src.weight_indices.gather(1, src.weight_values.argmax(1, keepdim=True))[:, 0]
        by_joint = torch.zeros(len(names), dtype=torch.float64).index_add_(0, dominant, vertex_sse)
        by_joint = by_joint / by_joint.sum().clamp(min=1e-300)
        share = {names[j]: round(float(by_joint[j]), 3) for j in by_joint.argsort(descending=True)[:8].tolist()}
    print(json.dumps({
        "overrides": overrides,
        "train_per_pose_rmse_pct": round(rmse, 4),
        "cpu_s": round(cpu, 1),
        "helper_parents": [names[p] for p in res.rig.helper_parents.tolist()],
        "rmse_at_insertions": [round(h["rmse_pct_bbox"], 4) for h in hist if "seed_vertex" in h]
        + [round(hist[-1]["rmse_pct_bbox"], 4)],
        "heldback_rmse_pct": [round(h["heldback_rmse_pct"], 5) for h in hist if "heldback_rmse_pct" in h],
        "rounds": len(hist),
        "sse_share_by_joint": share,
    }), flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
