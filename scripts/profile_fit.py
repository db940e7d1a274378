"""Time the SSDS fit per stage and per round on character-sized cases, beside Dem Bones (skeleton locked).

Cases: ``muscle_leg`` (the demo: 20 joints, 508 vertices) and ``snake24`` (synthetic: a 24-joint chain,
a closed tube of ~2k vertices, Delta Mush on smooth LBS weights), each with ``--poses`` random in-limit
poses. Prints one JSON line per (case, H, method) with the wall time of the fit, the fitter's stage
seconds, the per-round seconds and the training RMSE; ``--profile`` adds the top cProfile entries.

    PYTHONPATH=$PWD OMP_NUM_THREADS=1 python scripts/profile_fit.py --cases snake24 --helpers 4 8 --dembones
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import pstats
import sys
import time

import numpy as np
import torch

from torchrig import demos
from torchrig.baselines.dembones import fit_dembones
from torchrig.deformers.delta_mush import DeltaMushDeformer
from torchrig.demo_meshes import segment_weights, tube
from torchrig.demos import _line, _skeleton
from torchrig.fit import SSDSConfig, SSDSFitter
from torchrig.sampling import random_poses
from torchrig.skinned_mesh import SkinnedMesh


def snake24(dtype: torch.dtype = torch.float64):
    """A 24-joint chain along x (length 6), a closed tube of radius 0.2 (~2k vertices), Delta Mush on LBS."""
    J, length = 24, 6.0
    v, f = tube(_line([0, 0, 0], [length, 0, 0], 80), 0.2, sections=24, caps=3)
    pos = np.stack([np.linspace(0, length, J + 1)[:-1], np.zeros(J), np.zeros(J)], 1)
    ends = np.concatenate([pos[1:], [[length, 0, 0]]])
    names = [f"j{i:02d}" for i in range(J)]
    sk = _skeleton(names, [-1] + list(range(J - 1)), pos, {n: (40.0, -20.0, 20.0) for n in names})
    idx, val = segment_weights(v, pos, ends, sigma=0.05)
    mesh = SkinnedMesh(sk, v, f, weight_indices=idx, weight_values=val)
    return DeltaMushDeformer(mesh, name="snake24", iterations=10, step=0.5).to(dtype)


def make_case(name: str, poses: int, seed: int = 0):
    src = snake24() if name == "snake24" else demos.make_demo(name, dtype=torch.float64)
    P = random_poses(src.skeleton, poses, seed).to(src.bind_vertices)
    with torch.no_grad():
        Y = src.deform(P)
    return src, P, Y


def run_ssds(src, P, Y, helpers: int, profile: bool, max_rounds: int | None, **fit) -> dict:
    kw = {"max_helpers": helpers, **fit}
    if max_rounds:
        kw["max_rounds"] = max_rounds
    cfg = SSDSConfig(**kw)
    prof = cProfile.Profile() if profile else None
    t0 = time.perf_counter()
    if prof:
        prof.enable()
    fitter = SSDSFitter(cfg).fit(src, P.float(), Y.float())
    if prof:
        prof.disable()
    wall = time.perf_counter() - t0
    h = fitter.history_
    out = {
        "method": "ssds" + "".join(f" {k}={v}" for k, v in fit.items()),
        "fit_seconds": round(wall, 3),
        "stages": {k: round(v, 3) for k, v in fitter.stage_seconds_.items()},
        "rounds": len(h),
        "helpers": h[-1]["helpers"],
        "round_seconds": [round(x["seconds"], 3) for x in h],
        "train_rmse_pct": round(h[-1]["rmse_pct_bbox"], 5),
        "stop": h[-1].get("stop", ""),
    }
    if prof:
        s = io.StringIO()
        pstats.Stats(prof, stream=s).sort_stats("tottime").print_stats(18)
        out["profile"] = s.getvalue().splitlines()[6:]
    return out


def run_dembones(src, P, Y, helpers: int) -> dict:
    with torch.no_grad():
        m = src.skin_transforms(P)
    t0 = time.perf_counter()
    res = fit_dembones(src.bind_vertices, src.faces, m, Y, num_helpers=helpers, max_influences=4)
    wall = time.perf_counter() - t0
    return {
        "method": "dembones",
        "fit_seconds": round(wall, 3),
        "solver_seconds": round(res.solver_seconds, 3),
        "train_rmse_pct": round(100.0 * res.train_rmse / float(src.bbox_diagonal()), 5),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+", default=["muscle_leg", "snake24"])
    ap.add_argument("--helpers", nargs="+", type=int, default=[4, 8])
    ap.add_argument("--poses", type=int, default=700)
    ap.add_argument("--max-rounds", type=int, default=0, help="override fit.max_rounds (0: the default)")
    ap.add_argument("--dembones", action="store_true", help="also time Dem Bones (skeleton locked) on the same data")
    ap.add_argument("--profile", action="store_true", help="cProfile the SSDS fit (top 18 by own time)")
    ap.add_argument("--label", default="")
    ap.add_argument("--helper-optimizers", nargs="+", default=[], help="fit.helper_optimizer values to compare")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    for name in a.cases:
        src, P, Y = make_case(name, a.poses)
        info = {"case": name, "V": src.num_vertices, "J": src.num_joints, "Q": int(P.shape[0]), "label": a.label}
        for H in a.helpers:
            opts = [{"helper_optimizer": o} for o in a.helper_optimizers] or [{}]
            rows = [run_ssds(src, P, Y, H, a.profile, a.max_rounds, **o) for o in opts]
            if a.dembones:
                rows.append(run_dembones(src, P, Y, H))
            for r in rows:
                print(json.dumps({**info, "H": H, **r}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
