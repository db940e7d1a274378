"""Build the benchmark's Blender rigs (``.blend`` files) that ``configs/blender_*.yaml`` convert.

    python scripts/build_blender_rigs.py [--out runs/blender_rigs] [--only biped_dqs cesiumman_pv_cs ...]

For each procedural character of :mod:`torchrig.demo_characters` (biped, quadruped): ``<c>_dqs.blend`` (the
Armature modifier with *Preserve Volume*: Blender's dual-quaternion skinning, the same rig as the demo
``<c>_dqs``) and ``<c>_pv_cs.blend`` (Preserve Volume + a Corrective Smooth modifier, Blender's Delta Mush,
10 iterations); the characters' clips become actions. ``cesiumman_pv_cs.blend``: CesiumMan
(``/work/shared/assets/CesiumMan.glb``, or ``--cesiumman PATH``) imported by Blender's glTF importer, with
Preserve Volume and Corrective Smooth. Needs the extra ``torchrig[blender]``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from torchrig.demo_characters import Body, biped_body, quadruped_body
from torchrig.errors import TorchrigError
from torchrig.io.blender_build import build_blend, import_to_blend

CESIUMMAN = Path("/work/shared/assets/CesiumMan.glb")
SMOOTH = 10  # Corrective Smooth iterations
BODIES = {"biped": biped_body, "quadruped": quadruped_body}
RIGS = [f"{c}_{v}" for c in BODIES for v in ("dqs", "pv_cs")] + ["cesiumman_pv_cs"]


def build_character(body: Body, path: Path, corrective_smooth: int | None) -> Path:
    """A demo character as a ``.blend``: bones from its joints (head = joint, tail = bone end), its weights as
    vertex groups, Preserve Volume, optional Corrective Smooth, its clips as actions (armature axes)."""
    V, J = body.vertices.shape[0], len(body.names)
    dense = np.zeros((V, J))
    np.put_along_axis(dense, body.weight_indices, body.weight_values, axis=1)
    return build_blend(
        path,
        vertices=body.vertices,
        faces=body.faces,
        bone_names=body.names,
        heads=body.positions,
        tails=body.ends,
        parents=body.parents,
        weights=dense,
        preserve_volume=True,
        corrective_smooth=corrective_smooth,
        actions={k: v.numpy() for k, v in body.clips.items()},
        action_axes="armature",
        name=path.stem,
    )


def build(name: str, out: Path, cesiumman: Path) -> Path:
    """Build the rig ``name`` (one of :data:`RIGS`) into ``out/<name>.blend``."""
    path = out / f"{name}.blend"
    if name == "cesiumman_pv_cs":
        return import_to_blend(cesiumman, path, preserve_volume=True, corrective_smooth=SMOOTH)
    character, variant = name.split("_", 1)
    return build_character(BODIES[character](), path, SMOOTH if variant == "pv_cs" else None)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("runs/blender_rigs"), help="output folder (runs/blender_rigs)")
    p.add_argument("--only", nargs="+", choices=RIGS, help="build only these rigs (default: all)")
    p.add_argument("--cesiumman", type=Path, default=CESIUMMAN, help=f"CesiumMan's .glb ({CESIUMMAN})")
    args = p.parse_args(argv)
    try:
        for name in args.only or RIGS:
            print(f"built {build(name, args.out, args.cesiumman)}")
    except TorchrigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
