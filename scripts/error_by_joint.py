#!/usr/bin/env python
"""Where a finished run's held-out error sits: its squared error per joint region, and the helpers each region has.

    python scripts/error_by_joint.py RUN_DIR [--set test] [--top 16]

Deforms the pose set (default ``test``, the held-out random poses; or a clip, ``clip:<name>``) through the exported
runtime rig (``export/rig.glb`` + ``export/controller.onnx``, :class:`torchrig.runtime.RuntimeRig`), takes each
vertex's squared error summed over the poses, and sums it over the joint each vertex depends on most in the source's
skin weights (the vertex's largest weight). Prints, for the ``--top`` regions with the most error: the share of the
whole squared error, the region's vertex count, its RMSE in % of the bbox diagonal and how many of the run's helpers
have that joint as their parent (``metrics.json``). A region with a large share and no helper is where the next
helper would go.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from torchrig.errors import TorchrigError
from torchrig.pipeline import load_finished_run


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--set", default="test", help="pose set: test (default), train or clip:<name>")
    parser.add_argument("--top", type=int, default=16, help="regions to print (default 16; 0: all)")
    args = parser.parse_args(argv)
    try:
        run = load_finished_run(args.run_dir)
    except TorchrigError as e:  # not a finished run directory: one clear line
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.set not in run.pose_sets:
        have = ", ".join(sorted(run.pose_sets))
        print(f"error: {args.run_dir}: no pose set {args.set!r}; this run has {have}", file=sys.stderr)
        return 2
    poses, targets = run.pose_sets[args.set]
    pred = run.runtime.deform(poses.detach().cpu().numpy())
    y = targets.detach().cpu().numpy().astype(np.float64)
    src = run.source
    if src.weight_indices is None:
        print(f"error: {args.run_dir}: the source has no skin weights to assign vertices to joints", file=sys.stderr)
        return 2
    idx, w = src.weight_indices.cpu().numpy(), src.weight_values.cpu().numpy()
    dominant = idx[np.arange(idx.shape[0]), w.argmax(1)]  # (V,) the joint of each vertex's largest weight
    sse = ((pred - y) ** 2).sum(-1).sum(0)  # (V,) summed over the poses
    names = list(src.skeleton.names)
    metrics = json.loads((args.run_dir / "metrics.json").read_text())
    parents = [h["parent_index"] for h in metrics.get("fit", {}).get("helpers", [])]
    diag, total, n = float(src.bbox_diagonal()), float(sse.sum()), poses.shape[0]
    print(f"{args.run_dir.name}: {args.set} ({n} poses), RMSE {100 * np.sqrt(total / (n * len(sse))) / diag:.4f} % "
          f"of the bbox diagonal, {len(parents)} helpers")  # fmt: skip
    print("| joint region | share of squared error % | vertices | RMSE % | helpers |")
    print("|---|---:|---:|---:|---:|")
    joint_sse = np.bincount(dominant, weights=sse, minlength=len(names))  # (J,) summed over each joint's vertices
    count = np.bincount(dominant, minlength=len(names))
    rows = [
        (
            float(joint_sse[j]),
            name,
            int(count[j]),
            100 * np.sqrt(joint_sse[j] / (n * count[j])) / diag,
            parents.count(j),
        )
        for j, name in enumerate(names)
        if count[j]
    ]
    rows.sort(key=lambda r: -r[0])
    for e, name, vertices, rmse, helpers in rows[: args.top or None]:
        print(f"| {name} | {100 * e / max(total, 1e-300):.1f} | {vertices} | {rmse:.4f} | {helpers} |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
