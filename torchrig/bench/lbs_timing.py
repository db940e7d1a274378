"""LBS kernel timing: the gather kernel against one GEMM (:mod:`torchrig.skinning`), one process, one thread.

    python -m torchrig.bench.lbs_timing [--quick]

1. ``torchrig.skinning``: :func:`~torchrig.skinning.lbs_gather` vs :func:`~torchrig.skinning.lbs_gemm` on
   random rigs (K = 4 influences) for V in {300, 2000, 16000}, B in {24, 40}, Q in {1, 4, 16, 400}
   (Q V <= 2000 x 400), float32 and float64; ms per call (median, round-robin) and the ratio.
2. Evaluation: :meth:`torchrig.rig.ConvertedRig.deform` of 400 poses of a 24-joint biped
   (:mod:`torchrig.bench.controller_timing`'s skeleton) with 8 helpers, 2000 vertices, K = 4, float32,
   with ``lbs`` forced to the gather kernel and as dispatched (``skinning.GEMM_MIN_POSES``: the GEMM here).

Prints Markdown tables; ``--quick`` is the smoke test's size (fewer sizes, shorter timings).
"""

from __future__ import annotations

import argparse
import sys

import torch

import torchrig.skinning as skinning
from torchrig.bench.controller_timing import BIPED_NAMES, character_case
from torchrig.bench.timing import round_robin
from torchrig.rig import ConvertedRig
from torchrig.rotations import quat_identity, random_quat
from torchrig.skinning import top_k_weights

__all__ = ["main"]


def _skin(V: int, B: int, K: int, dtype, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    v = torch.randn(V, 3, generator=g, dtype=torch.float64).to(dtype)
    idx, val = top_k_weights(torch.rand(V, B, generator=g, dtype=torch.float64) ** 4, K)
    return v, idx, val.to(dtype)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="fewer sizes, shorter timings")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    torch.set_num_threads(1)
    print("command: python -m torchrig.bench.lbs_timing " + " ".join(sys.argv[1:] if argv is None else argv))
    secs = 0.05 if args.quick else 0.3
    print("\n| dtype | V | B | Q | gather ms | GEMM ms | gather / GEMM | max rel. diff |")
    print("|---|---|---|---|---|---|---|---|")
    for dtype in (torch.float32, torch.float64):
        for V in (300, 2000) if args.quick else (300, 2000, 16000):
            for B in (24, 40):
                for Q in (1, 4, 16, 400):
                    if Q * V > 2000 * 400:
                        continue
                    v, idx, val = _skin(V, B, 4, dtype)
                    M = torch.randn(Q, B, 4, 4, generator=torch.Generator().manual_seed(1), dtype=dtype)
                    a, b = skinning.lbs_gather(v, M, idx, val), skinning.lbs_gemm(v, M, idx, val)
                    rel = float((a - b).abs().max() / a.abs().max())
                    args4 = (v, M, idx, val)
                    calls = {"gather": lambda a4=args4: skinning.lbs_gather(*a4),
                             "gemm": lambda a4=args4: skinning.lbs_gemm(*a4)}  # fmt: skip
                    t = round_robin(calls, min_rounds=3, min_seconds=secs)
                    tg, tm = t["gather"]["median"], t["gemm"]["median"]
                    print(f"| {str(dtype)[6:]} | {V} | {B} | {Q} | {1e3 * tg:.3f} | {1e3 * tm:.3f} | "
                          f"{tg / tm:.1f} | {rel:.1e} |")  # fmt: skip
    # 2. evaluation of 400 poses of a 24-joint character through ConvertedRig.deform
    sk = character_case(poses=2, helpers=1)[0].to(torch.float32)
    J, H, V, Q = len(BIPED_NAMES), 8, 2000, 400
    v, idx, val = _skin(V, J + H, 4, torch.float32, seed=2)
    g = torch.Generator().manual_seed(3)
    rig = ConvertedRig(
        skeleton=sk, bind_vertices=v, faces=torch.zeros(1, 3, dtype=torch.long),
        inverse_bind=torch.linalg.inv(sk.rest_globals()), mesh_transform=torch.eye(4),
        weight_indices=idx, weight_values=val, helper_parents=torch.randint(0, J, (H,), generator=g),
        helper_rest_translation=0.1 * torch.randn(H, 3, generator=g), helper_rest_rotation=quat_identity(H),
        helper_rest_scale=torch.ones(H, 3),
    )  # fmt: skip
    poses = random_quat(Q, J, generator=g)
    trs = (rig.helper_rest_translation.expand(Q, -1, -1), random_quat(Q, H, generator=g), torch.ones(Q, H, 3))

    def deform(force_gather: bool):
        keep = skinning.GEMM_MIN_POSES
        skinning.GEMM_MIN_POSES = 1 << 62 if force_gather else keep
        try:
            with torch.no_grad():
                return rig.deform(poses, *trs)
        finally:
            skinning.GEMM_MIN_POSES = keep

    rel = float((deform(True) - deform(False)).abs().max() / deform(True).abs().max())
    t = round_robin({"gather": lambda: deform(True), "gemm": lambda: deform(False)}, min_rounds=3, min_seconds=secs)
    tb, ta = t["gather"]["median"], t["gemm"]["median"]
    print(f"\nConvertedRig.deform, {Q} poses, J={J} + H={H} bones, V={V}, K=4, float32: gather {1e3 * tb:.1f} ms, "
          f"GEMM {1e3 * ta:.1f} ms ({tb / ta:.1f}x); max rel. diff {rel:.1e}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
