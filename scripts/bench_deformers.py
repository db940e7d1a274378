#!/usr/bin/env python
"""Time every built-in demo rig's ``deform`` on random in-limit poses (one batched call per repeat).

    python scripts/bench_deformers.py [--poses 256] [--repeats 3] [--dtype float32] [--threads N] [--demos NAME ...]

Prints the machine (CPU model, ``nproc``, torch threads, load average) and a Markdown table: per
demo the deformer, vertices, joints, the best and median wall time of ``deform(poses)`` over the
repeats (after one warm-up call) and the time per pose. Poses are drawn uniformly inside each joint's
limits (swing cone + twist), seeded, so every run times the same work.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time

import torch

from torchrig import rotations as R
from torchrig.demos import DEMOS, make_demo


def random_limited_poses(skeleton, n: int, seed: int = 0) -> torch.Tensor:
    """``n`` random poses ``(n, J, 4)`` inside ``skeleton.limits`` (swing in the cone, twist in range)."""
    g = torch.Generator().manual_seed(seed)
    lim, J, dt = skeleton.limits, skeleton.num_joints, skeleton.dtype
    axis = lim.twist_axis.expand(n, J, 3)
    d = torch.randn(n, J, 3, generator=g, dtype=torch.float64).to(dt)
    d = d - (d * axis).sum(-1, keepdim=True) * axis  # a swing axis perpendicular to the twist axis
    swing = R.axis_angle_to_quat(d, torch.rand(n, J, generator=g, dtype=torch.float64).to(dt) * lim.swing)
    u = torch.rand(n, J, generator=g, dtype=torch.float64).to(dt)
    twist = R.axis_angle_to_quat(axis, lim.twist_min + u * (lim.twist_max - lim.twist_min))
    return skeleton.from_relative(R.quat_multiply(swing, twist))


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def extras(d) -> str:
    parts = []
    for attr, label in [("helpers", "helpers"), ("correctives", "correctives"), ("muscles", "muscles")]:
        n = len(getattr(d, attr, None) or [])
        if n:
            parts.append(f"{n} {label if n > 1 else label[:-1]}")
    return ", ".join(parts) or "-"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--poses", type=int, default=256, help="poses per deform call (default 256)")
    parser.add_argument("--repeats", type=int, default=3, help="timed calls per demo (default 3)")
    parser.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    parser.add_argument("--demos", nargs="*", default=list(DEMOS), help=f"subset of {list(DEMOS)}")
    parser.add_argument("--threads", type=int, default=0, help="torch intra-op threads (default: torch's choice)")
    args = parser.parse_args(argv)
    unknown = sorted(set(args.demos) - set(DEMOS))
    if unknown:
        parser.error(f"unknown demos {unknown}; valid names are {sorted(DEMOS)}")
    dtype = getattr(torch, args.dtype)
    if args.threads > 0:
        torch.set_num_threads(args.threads)

    print(f"CPU: {cpu_model()}; nproc: {os.cpu_count()}; torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(f"load average before: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"command: python scripts/bench_deformers.py {' '.join(argv if argv is not None else sys.argv[1:])}")
    print()
    print("| demo | deformer | extras | V | J | best (s) | median (s) | ms / pose |")
    print("|---|---|---|---:|---:|---:|---:|---:|")
    for name in args.demos:
        d = make_demo(name, dtype=dtype)
        poses = random_limited_poses(d.skeleton, args.poses, seed=0)
        with torch.no_grad():
            out = d.deform(poses)  # warm-up (and a sanity check)
            if not torch.isfinite(out).all():
                raise RuntimeError(f"{name}: non-finite vertices")
            times = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                d.deform(poses)
                times.append(time.perf_counter() - t0)
        best, med = min(times), statistics.median(times)
        print(
            f"| {name} | {type(d).__name__} | {extras(d)} | {d.num_vertices} | {d.num_joints} "
            f"| {best:.3f} | {med:.3f} | {1000 * best / args.poses:.2f} |",
            flush=True,
        )
    print()
    print(f"load average after: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
