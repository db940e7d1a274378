"""glTF skinned-mesh primitives: positions, triangles and JOINTS_n / WEIGHTS_n sets, checked."""

from __future__ import annotations

import warnings

import numpy as np

from torchrig.gltf.components import FLOAT, UBYTE, UINT, USHORT
from torchrig.gltf.reader import GltfFile, attributes, get

__all__ = ["read_primitives", "check_weights", "QUANTIZATION"]

QUANTIZATION = "KHR_mesh_quantization"
#: largest |coordinate| of a vertex: squared distances and sums of them stay far below float32's 3.4e38
MAX_COORDINATE = 1e15
_MODES = {
    0: "POINTS",
    1: "LINES",
    2: "LINE_LOOP",
    3: "LINE_STRIP",
    4: "TRIANGLES",
    5: "TRIANGLE_STRIP",
    6: "TRIANGLE_FAN",
}


def read_primitives(
    f: GltfFile, mesh_index: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[tuple[int, int]]]:
    """Concatenated positions ``(V, 3)``, faces ``(F, 3)``, joints ``(V, K)``, raw weights ``(V, K)`` of a
    mesh's primitives, and each primitive's ``(vertex count, face count)``."""
    meshes = f.doc.meshes or []
    if not 0 <= mesh_index < len(meshes):
        raise f.error(f"mesh {mesh_index} does not exist ({len(meshes)} meshes)")
    mesh = meshes[mesh_index]
    prims = get(mesh, "primitives", [])
    if not prims:
        raise f.error(f"mesh {mesh_index} has no primitives")
    quantized = QUANTIZATION in get(f.doc, "extensionsUsed", [])
    pos_types = {FLOAT} | ({5120, UBYTE, 5122, USHORT} if quantized else set())
    pos, faces, jnt, wgt, counts = [], [], [], [], []
    offset = 0
    for pi, prim in enumerate(prims):
        what = f"mesh {mesh_index} primitive {pi}"
        mode = get(prim, "mode", 4)
        if mode != 4:
            raise f.error(f"{what}: mode {_MODES.get(mode, mode)} is not supported (TRIANGLES only)")
        attrs = attributes(get(prim, "attributes"))
        if "POSITION" not in attrs:
            raise f.error(f"{what}: no POSITION attribute")
        accessors, index = f.items("accessors"), attrs["POSITION"]
        acc = accessors[index] if isinstance(index, int) and 0 <= index < len(accessors) else None
        p = f.accessor(
            attrs["POSITION"], f"{what} POSITION", {"VEC3"}, pos_types, normalize=bool(get(acc, "normalized"))
        )
        V = p.shape[0]
        if np.abs(p).max() > MAX_COORDINATE:
            bad = int(np.nonzero(np.abs(p).max(1) > MAX_COORDINATE)[0][0])
            raise f.error(f"{what} POSITION: vertex {bad} lies beyond +-{MAX_COORDINATE:g} (float32 distances and "
                          "bounding boxes would overflow)")  # fmt: skip
        targets = get(prim, "targets", [])
        if targets and any(abs(w) > 0 for w in get(mesh, "weights", [])):
            raise f.error(f"{what}: morph targets with non-zero default weights are not supported")
        if targets:
            warnings.warn(f"{f.path}: {what}: morph targets (default weights 0) ignored", stacklevel=3)
        if get(prim, "indices") is not None:
            idx = f.accessor(get(prim, "indices"), f"{what} indices", {"SCALAR"}, {UBYTE, USHORT, UINT})[:, 0]
        else:
            idx = np.arange(V)
        if idx.shape[0] % 3:
            raise f.error(f"{what}: {idx.shape[0]} triangle indices is not a multiple of 3")
        if idx.max(initial=0) >= V:
            raise f.error(f"{what}: vertex index {int(idx.max())} out of range [0, {V})")
        sets = sorted(int(k[7:]) for k in attrs if k.startswith("JOINTS_") and k[7:].isdigit())
        wsets = sorted(int(k[8:]) for k in attrs if k.startswith("WEIGHTS_") and k[8:].isdigit())
        if not sets or sets != wsets or sets != list(range(len(sets))):
            raise f.error(
                f"{what}: skin attributes must be matching JOINTS_0..n / WEIGHTS_0..n, got "
                f"{sorted(k for k in attrs if k.startswith(('JOINTS_', 'WEIGHTS_')))}"
            )
        js, ws = [], []
        for n in sets:
            js.append(f.accessor(attrs[f"JOINTS_{n}"], f"{what} JOINTS_{n}", {"VEC4"}, {UBYTE, USHORT}, count=V))
            ws.append(
                f.accessor(
                    attrs[f"WEIGHTS_{n}"],
                    f"{what} WEIGHTS_{n}",
                    {"VEC4"},
                    {FLOAT, UBYTE, USHORT},
                    count=V,
                    normalize=True,
                )
            )
        pos.append(p)
        faces.append(idx.reshape(-1, 3) + offset)
        jnt.append(np.concatenate(js, axis=1))
        wgt.append(np.concatenate(ws, axis=1))
        counts.append((int(V), int(idx.shape[0] // 3)))
        offset += V
    K = max(j.shape[1] for j in jnt)
    jnt = [np.pad(j, ((0, 0), (0, K - j.shape[1]))) for j in jnt]
    wgt = [np.pad(w, ((0, 0), (0, K - w.shape[1]))) for w in wgt]
    return np.concatenate(pos), np.concatenate(faces), np.concatenate(jnt), np.concatenate(wgt), counts


def check_weights(
    f: GltfFile, joints: np.ndarray, weights: np.ndarray, J: int, what: str = ""
) -> tuple[np.ndarray, np.ndarray]:
    """Validate skin-index joints ``(V, K)`` and weights ``(V, K)`` of ``what`` (for messages); renormalise."""
    at = f"{what}: " if what else ""
    if (weights < 0).any():
        v = int(np.nonzero((weights < 0).any(1))[0][0])
        raise f.error(f"{at}negative skin weight at vertex {v}: {weights[v].tolist()}")
    bad = (joints >= J) & (weights > 0)
    if bad.any():
        v = int(np.nonzero(bad.any(1))[0][0])
        raise f.error(
            f"{at}joint index out of range: vertex {v} uses joint {int(joints[v][bad[v]][0])} with a non-zero "
            f"weight but the skin has {J} joints"
        )
    joints = np.where(joints >= J, 0, joints)  # unused padding slots
    total = weights.sum(1)
    if (total <= 0).any():
        zero = np.nonzero(total <= 0)[0]
        raise f.error(f"{at}{zero.shape[0]} vertices have all skin weights zero (first: vertex {int(zero[0])})")
    return joints, weights / total[:, None]
