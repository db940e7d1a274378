"""Build the benchmark's Blender rigs (``.blend`` files) that ``configs/blender_*.yaml`` convert.

    python scripts/build_blender_rigs.py [--out runs/blender_rigs] [--only biped_dqs cesiumman_pv_cs ...]

The rigs are :data:`torchrig.io.blender_build.BENCH_RIGS` (:func:`~torchrig.io.blender_build.build_bench_rig`):
for each procedural character (biped, quadruped) ``<c>_dqs.blend`` (Preserve Volume, Blender's dual-quaternion
skinning) and ``<c>_pv_cs.blend`` (Preserve Volume + Corrective Smooth, Blender's Delta Mush, 10 iterations), the
characters' clips as actions; ``cesiumman_pv_cs.blend``: CesiumMan (``tests/assets/CesiumMan.glb``, or
``--cesiumman PATH``) imported by Blender's glTF importer, with Preserve Volume and Corrective Smooth (Pin
Boundaries). The benchmark builds a missing one itself (``scripts/bench.py --versus blender_cesiumman_pv_cs``).
Needs the extra ``torchrig[blender]``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from torchrig.errors import TorchrigError
from torchrig.io.blender_build import BENCH_RIGS, CESIUMMAN, build_bench_rig


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("runs/blender_rigs"), help="output folder (runs/blender_rigs)")
    p.add_argument("--only", nargs="+", choices=BENCH_RIGS, help="build only these rigs (default: all)")
    p.add_argument("--cesiumman", type=Path, default=CESIUMMAN, help=f"CesiumMan's .glb ({CESIUMMAN})")
    args = p.parse_args(argv)
    try:
        args.out.mkdir(parents=True, exist_ok=True)
        for name in args.only or BENCH_RIGS:
            print(f"built {build_bench_rig(name, args.out / f'{name}.blend', args.cesiumman)}")
    except TorchrigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
