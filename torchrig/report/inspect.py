"""``torchrig inspect ASSET``: what a skinned glTF (or a baked ``.npz``, or a Blender file) holds, before converting.

Reported: the meshes (primitives, vertices), the skins (joint counts), the skinned mesh nodes, which of them
``torchrig convert`` reads together (one skeleton; or why they cannot be, naming the skins); per skinned mesh
node: the joint tree (parents), the animation clips (frames, duration), vertex and distinct-position counts
(glTF splits vertices at UV/normal seams: positions shared by several vertices), whether the bind
pose (inverse bind matrices) equals the nodes' rest pose (max distance of the bind mesh from the rest mesh,
% of the bbox diagonal) and, where not, how far the mesh re-bound at the rest pose (what converts) can be from
the asset's own skinning away from rest (:mod:`torchrig.io._gltf_rebind`), and how far each joint moves in the
clips (max swing, twist range, degrees, :func:`torchrig.sampling.rom.clip_ranges`) -- what ``sampling.rom=clips``
would start from.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from torchrig.configtools import ConfigError
from torchrig.deformers.blender import load_blender
from torchrig.errors import TorchrigError
from torchrig.gltf.reader import GltfFile, attributes, get, is_int
from torchrig.io.gltf import read_gltf
from torchrig.io.npz import load_baked
from torchrig.safepath import printable_lines
from torchrig.sampling.rom import clip_ranges

__all__ = ["inspect_asset", "format_inspection", "unreadable_reason"]

_DEG = 180.0 / math.pi


def _distinct(positions: np.ndarray, diag: float) -> int:
    """Number of distinct positions ``(V, 3)`` (equal within 1e-6 of the bbox diagonal)."""
    q = np.round(np.asarray(positions, dtype=np.float64) / max(diag * 1e-6, 1e-30)).astype(np.int64)
    return int(np.unique(q, axis=0).shape[0])


def _skeleton_info(skeleton, clips: dict[str, torch.Tensor]) -> list[dict]:
    r = clip_ranges(skeleton, clips) if clips else None
    out = []
    for j, name in enumerate(skeleton.names):
        p = int(skeleton.parents[j])
        row = {"name": name, "parent": skeleton.names[p] if p >= 0 else None}
        if r is not None:
            row.update(
                max_swing_deg=round(float(r["swing"][j]) * _DEG, 3) + 0.0,
                twist_min_deg=round(float(r["twist_min"][j]) * _DEG, 3) + 0.0,
                twist_max_deg=round(float(r["twist_max"][j]) * _DEG, 3) + 0.0,
            )
        out.append(row)
    return out


def _deformer_info(src, clips: dict, durations: dict, stored_bind=None, spread: float = 0.0) -> dict:
    """``stored_bind``: ``(V, 3)`` the bind vertices as the file stores them (default: the source's);
    ``spread``: the largest rest spread of re-binding at the rest pose (asset units)."""
    with torch.no_grad():
        rest = src.rest_vertices().double()
    bind = (src.bind_vertices if stored_bind is None else stored_bind).double()
    diag = float(torch.linalg.norm(rest.max(0).values - rest.min(0).values)) or 1.0
    bind_dist = float(torch.linalg.norm(bind - rest, dim=-1).max())
    return {
        "vertices": src.num_vertices,
        "distinct_positions": _distinct(bind.numpy(), diag),
        "faces": int(src.faces.shape[0]),
        "bbox_diagonal": diag,
        "bind_equals_rest": bind_dist <= 1e-5 * diag,
        "bind_vs_rest_max_pct": 100.0 * bind_dist / diag,
        "rebind_spread_max_pct": 100.0 * spread / diag,
        "clips": [{"name": k, "frames": int(v.shape[0]), "duration_s": durations.get(k)} for k, v in clips.items()],
        "joints": _skeleton_info(src.skeleton, clips),
    }


def _name(obj, default: str) -> str:
    name = get(obj, "name")
    return name if isinstance(name, str) and name else default


def _inspect_gltf(path: Path, fps: float) -> dict:
    doc = GltfFile(path)  # the checked reader: a malformed file is a GltfError naming it, never a traceback
    nodes, meshes, skins, accessors = (doc.items(k) for k in ("nodes", "meshes", "skins", "accessors"))

    def primitives(m) -> list:
        prims = get(m, "primitives", [])
        return prims if isinstance(prims, list) else []

    def count(prim) -> int:
        a = attributes(get(prim, "attributes")).get("POSITION")
        n = get(accessors[a], "count") if is_int(a) and 0 <= a < len(accessors) else None
        return n if is_int(n) else 0

    info = {
        "file": path.name,
        "meshes": [
            {
                "name": _name(m, f"mesh_{i}"),
                "primitives": len(primitives(m)),
                "vertices": sum(count(p) for p in primitives(m)),
            }
            for i, m in enumerate(meshes)
        ],  # fmt: skip
        "skins": [
            {"name": _name(s, f"skin_{i}"), "joints": len(get(s, "joints", []) or [])} for i, s in enumerate(skins)
        ],
        "skinned_mesh_nodes": [],
    }
    for i, n in enumerate(nodes):
        mesh, skin = get(n, "mesh"), get(n, "skin")
        if mesh is None or skin is None:
            continue
        name = _name(n, f"node_{i}")
        entry = {"node": name, "mesh": _name(meshes[mesh], f"mesh_{mesh}") if is_int(mesh) and 0 <= mesh < len(meshes)
                 else None, "skin": skin}  # fmt: skip
        try:
            rig = read_gltf(path, mesh=name, fps=fps, dtype=torch.float64)
            durations = {k: float(t[-1] - t[0]) if len(t) else 0.0 for k, t in rig.clip_times.items()}
            entry.update(
                _deformer_info(
                    rig.to_deformer("lbs"), rig.animations, durations, rig.stored_mesh.bind_vertices,
                    rig.rebind.spread_max,
                )
            )  # fmt: skip
        except TorchrigError as e:  # a mesh torchrig cannot read: say why, go on with the others
            entry["error"] = str(e)
        info["skinned_mesh_nodes"].append(entry)
    # what `torchrig convert ASSET` reads: every skinned mesh node on one skeleton, as one mesh
    try:
        rig = read_gltf(path, fps=fps, dtype=torch.float64)
        info["convert"] = {
            "meshes": [{"name": p.name, "vertices": p.vertex_count, "faces": p.face_count} for p in rig.meshes],
            "vertices": int(rig.bind_vertices.shape[0]),
            "joints": rig.skeleton.num_joints,
        }
    except TorchrigError as e:
        info["convert"] = {"error": str(e)}
    return info


def _inspect_npz(path: Path) -> dict:
    src = load_baked(path).to(torch.float64)
    entry = _deformer_info(src, {"baked poses": src.poses}, {})
    entry["node"] = "(baked samples)"
    return {
        "file": path.name,
        "meshes": [],
        "skins": [],
        "skinned_mesh_nodes": [entry],
        "baked_poses": int(src.poses.shape[0]),
    }


def _inspect_blender(path: Path) -> dict:
    """A Blender file (``.blend``, ``.fbx``): the rig ``source.kind=blender`` converts, evaluated by Blender."""
    src = load_blender(path, dtype=torch.float64)
    durations = {k: float(t[-1] - t[0]) if len(t) else 0.0 for k, t in src.clip_times.items()}
    entry = _deformer_info(src, src.animations, durations)
    entry["node"] = f"armature {src.source_info['armature']}"
    return {
        "file": path.name,
        "meshes": [{"name": p.name, "primitives": 1, "vertices": p.vertex_count} for p in src.meshes],
        "skins": [],
        "skinned_mesh_nodes": [entry],
        "convert": {
            "meshes": [{"name": p.name, "vertices": p.vertex_count, "faces": p.face_count} for p in src.meshes],
            "vertices": src.num_vertices,
            "joints": src.num_joints,
        },
    }


def inspect_asset(path: str | Path, fps: float = 30.0) -> dict:
    """Everything ``torchrig inspect`` prints, as a JSON-able dict (module docstring).

    Raises:
        GltfError / NpzError / ConfigError: a missing, malformed or unsupported file.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"ASSET {str(path)!r}: file not found")
    suffix = path.suffix.lower()
    if suffix in (".glb", ".gltf"):
        return _inspect_gltf(path, fps)
    if suffix == ".npz":
        return _inspect_npz(path)
    if suffix in (".blend", ".fbx"):
        return _inspect_blender(path)
    raise ConfigError(f"ASSET {str(path)!r}: expected a .glb, .gltf, .npz, .blend or .fbx file, got suffix {suffix!r}")


def unreadable_reason(info: dict) -> str | None:
    """Why ``torchrig convert`` cannot read the inspected asset at all (None when it can read a skinned mesh):
    it has no skinned mesh node, or one of them cannot be read."""
    nodes = info["skinned_mesh_nodes"]
    if not nodes:
        return "no skinned mesh node (a mesh with a skin) to convert"
    bad = next((e for e in nodes if "error" in e), None)
    return f"skinned mesh node {bad['node']!r} cannot be read: {bad['error']}" if bad else None


def _tree(joints: list[dict]) -> list[str]:
    children: dict[str | None, list[dict]] = {}
    for r in joints:
        children.setdefault(r["parent"], []).append(r)
    lines: list[str] = []

    def walk(r: dict, depth: int) -> None:
        motion = ""
        if "max_swing_deg" in r:
            motion = f"  swing <= {r['max_swing_deg']:.1f}, twist {r['twist_min_deg']:.1f} .. {r['twist_max_deg']:.1f}"
        lines.append(f"    {'  ' * depth}{r['name']}{motion}")
        for c in children.get(r["name"], []):
            walk(c, depth + 1)

    for root in children.get(None, []):
        walk(root, 0)
    return lines


def format_inspection(info: dict) -> str:
    """The readable text of :func:`inspect_asset`."""
    lines = [f"{info['file']}"]
    if info["meshes"]:
        lines.append("meshes:")
        lines += [f"  {m['name']}: {m['primitives']} primitive(s), {m['vertices']} vertices" for m in info["meshes"]]
    if info["skins"]:
        lines.append("skins:")
        lines += [f"  {s['name']}: {s['joints']} joints" for s in info["skins"]]
    if "baked_poses" in info:
        lines.append(f"baked poses: {info['baked_poses']}")
    conv = info.get("convert")
    if conv and "error" in conv:
        lines.append(f"converted together: cannot be (give source.mesh): {conv['error']}")
    elif conv:
        names = ", ".join(f"{m['name']!r} ({m['vertices']} vertices)" for m in conv["meshes"])
        lines.append(f"converted together: {len(conv['meshes'])} mesh(es) on {conv['joints']} joints: {names}")
    for e in info["skinned_mesh_nodes"]:
        lines.append(
            f"skinned mesh node {e['node']!r}" + (f" (mesh {e['mesh']!r}, skin {e['skin']})" if "skin" in e else "")
        )
        if "error" in e:
            lines.append(f"  cannot be read: {e['error']}")
            continue
        lines.append(f"  vertices {e['vertices']}, distinct positions {e['distinct_positions']}, faces {e['faces']}")
        same = (
            "yes"
            if e["bind_equals_rest"]
            else f"no (bind mesh up to {e['bind_vs_rest_max_pct']:.3g} % of the bbox diagonal from the rest mesh)"
        )
        lines.append(f"  bind pose equals rest pose: {same}")
        if not e["bind_equals_rest"]:
            spread = e.get("rebind_spread_max_pct", 0.0)
            exact = (
                "equal to the asset's skinning in every pose"
                if spread <= 0.1
                else f"equal to the asset at rest, up to {spread:.3g} % of the bbox diagonal from its skinning "
                "away from rest"
            )
            lines.append(f"  converted re-bound at the rest pose: {exact}")
        if e["clips"]:
            lines.append("  clips:")
            for c in e["clips"]:
                dur = f", {c['duration_s']:.3f} s" if c["duration_s"] is not None else ""
                lines.append(f"    {c['name']}: {c['frames']} frames{dur}")
        else:
            lines.append("  clips: none")
        what = " (range in the clips, degrees, about each joint's twist axis)" if e["clips"] else ""
        lines.append(f"  joints ({len(e['joints'])}){what}:")
        lines += _tree(e["joints"])
    return printable_lines("\n".join(lines))  # names from the file: no terminal escape reaches the terminal
