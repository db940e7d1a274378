#!/usr/bin/env python
"""Measure the default ``sampling.limits.margin`` of ``sampling.rom=clips`` (docs/design.md, "Range of motion").

    python scripts/measure_rom_margin.py [--margins 0 5 10 20 30] [--assets NAME ...] [key=value ...]

For each shared asset and margin it converts with ``sampling.rom=clips`` and evaluates, through the
runtime path, (a) the clips themselves and (b) "nearby" poses: every clip frame with each joint turned
by a seeded random rotation of up to ``--jitter`` degrees (a new animation like the given ones), handed
over as ``evaluate.poses``. Prints RMSE and max error in % of the bbox diagonal per margin. Trailing
``key=value`` overrides apply after the script's own settings (the smoke test makes the runs tiny).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

import torch

from torchrig.config import load_config
from torchrig.io.gltf import load_gltf
from torchrig.pipeline import convert
from torchrig.report.posesets import save_pose_sets
from torchrig.rotations import quat_multiply

ROOT = Path(__file__).resolve().parent.parent
ASSETS = ["RiggedSimple.glb", "SimpleSkin.gltf"]
SMALL = ["sampling.budget=120", "sampling.per_joint=12", "sampling.test_poses=50", "fit.max_helpers=2",
         "refine.iterations=100", "run.progress=false", "evaluate.image=false"]  # fmt: skip


def jittered(source, degrees: float, seed: int = 7) -> torch.Tensor:
    """Every clip frame ``(T, J, 4)`` with each joint turned by a random axis and an angle in [0, degrees]."""
    g = torch.Generator().manual_seed(seed)
    frames = torch.cat([c.double() for c in source.animations.values()])
    axis = torch.nn.functional.normalize(torch.randn(*frames.shape[:2], 3, generator=g, dtype=torch.float64), dim=-1)
    ang = torch.rand(*frames.shape[:2], 1, generator=g, dtype=torch.float64) * math.radians(degrees)
    d = torch.cat([axis * torch.sin(ang / 2), torch.cos(ang / 2)], dim=-1)
    return quat_multiply(frames, d)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--margins", type=float, nargs="+", default=[0, 5, 10, 20, 30])
    p.add_argument("--jitter", type=float, default=10.0, help="max extra rotation of the nearby poses (degrees)")
    p.add_argument("--assets", nargs="+", default=ASSETS, help=f"assets of tests/assets (default {' '.join(ASSETS)})")
    p.add_argument("overrides", nargs="*", help="section.key=value config overrides")
    args = p.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="rom_margin_"))
    print(f"{'asset':<18}{'margin':>7}{'clip RMSE %':>13}{'clip max %':>12}{'nearby RMSE %':>15}{'nearby max %':>14}")
    for asset in args.assets:
        path = ROOT / "tests" / "assets" / asset
        src = load_gltf(path, "dqs", dtype=torch.float64)
        poses = jittered(src, args.jitter)
        with torch.no_grad():
            verts = src.deform(poses)
        near = tmp / f"{path.stem}_near.npz"
        save_pose_sets(near, {"near": (poses.numpy(), verts.numpy())})
        for m in args.margins:
            cfg = load_config(None, ["source.kind=gltf", f"source.path={path}", "sampling.rom=clips",
                                     f"sampling.limits.margin={m}", f"evaluate.poses={near}",
                                     f"run.dir={tmp / f'{path.stem}_{m:g}'}", *SMALL, *args.overrides])  # fmt: skip
            sets = json.loads((convert(cfg) / "metrics.json").read_text())["sets"]
            clip = next(v for k, v in sets.items() if k.startswith("clip:"))
            n = sets["poses:near"]
            print(f"{asset:<18}{m:>7g}{clip['rmse_pct']:>13.4f}{clip['max_pct']:>12.3f}{n['rmse_pct']:>15.4f}"
                  f"{n['max_pct']:>14.3f}", flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
