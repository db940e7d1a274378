"""glTF skinned mesh nodes and their skins: which meshes convert together, one skeleton, one bind pose.

A character is every skinned mesh node (file order) whose skin's joints lie in one *reference skin*: the
selected skin with the most joints (the first on ties). Skins listing the same joint nodes in another
order, or a subset of them, share that skeleton; a skin with a joint outside it is another skeleton,
refused with the meshes and skins named (``source.mesh`` picks the meshes to convert).
"""

from __future__ import annotations

import numpy as np

from torchrig.gltf.components import FLOAT
from torchrig.gltf.reader import GltfFile, get
from torchrig.io._gltf_nodes import node_name

__all__ = ["select_mesh_nodes", "skin_joints", "reference_skin", "read_ibm", "check_ibm", "bind_offset", "part_names"]


def _skinned(f: GltfFile) -> list[int]:
    nodes = f.doc.nodes or []
    if not f.doc.skins:
        raise f.error("no skin: this is not a skinned asset (the file defines no skins)")
    cands = [i for i, n in enumerate(nodes) if get(n, "mesh") is not None and get(n, "skin") is not None]
    if not cands:
        raise f.error("no skinned mesh: no node has both a mesh and a skin")
    for i in cands:
        if not isinstance(nodes[i].skin, int) or not 0 <= nodes[i].skin < len(f.doc.skins):
            raise f.error(f"node {i}: skin {nodes[i].skin!r} does not exist")
    return cands


def select_mesh_nodes(f: GltfFile, mesh: str | list[str] | tuple[str, ...] | None) -> list[int]:
    """The skinned mesh nodes to read, in file order: all of them (``mesh=None``), or those named by
    ``mesh`` (a node name, else a mesh name; one name or a list of names)."""
    cands = _skinned(f)
    if mesh is None:
        return cands
    wanted = [mesh] if isinstance(mesh, str) else list(mesh)
    names = [node_name(f, i) for i in cands]
    if not wanted or not all(isinstance(w, str) for w in wanted) or len(set(wanted)) != len(wanted):
        raise f.error(f"mesh={mesh!r}: expected a name or a list of distinct names among {names}")
    meshes = f.doc.meshes or []
    picked = set()
    for w in wanted:
        hits = [i for i, name in zip(cands, names, strict=True) if name == w]
        if not hits:  # fall back to the mesh's own name
            hits = [
                i for i in cands if f.doc.nodes[i].mesh < len(meshes) and get(meshes[f.doc.nodes[i].mesh], "name") == w
            ]
        if len(hits) != 1:
            what = "no" if not hits else "several"
            raise f.error(f"mesh={w!r}: {what} skinned mesh node of that name; skinned mesh nodes are {names}")
        picked.add(hits[0])
    return sorted(picked)


def skin_joints(f: GltfFile, skin_index: int) -> list[int]:
    """The checked joint node list of a skin."""
    nodes = f.doc.nodes or []
    joints = list(get(f.doc.skins[skin_index], "joints", []) or [])
    if not joints:
        raise f.error(f"skin {skin_index} has no joints")
    for n in joints:
        if not isinstance(n, int) or not 0 <= n < len(nodes):
            raise f.error(f"skin {skin_index}: joint node {n!r} does not exist ({len(nodes)} nodes)")
    if len(set(joints)) != len(joints):
        raise f.error(f"skin {skin_index}: a node is listed twice in joints {joints}")
    return joints


def _skin_label(f: GltfFile, s: int) -> str:
    name = get(f.doc.skins[s], "name")
    return f"skin {s}" + (f" {name!r}" if name else "")


def reference_skin(f: GltfFile, mesh_nodes: list[int]) -> int:
    """The skin whose joints hold every selected mesh's skin joints (see the module docstring).

    Raises:
        GltfError: the meshes use different skeletons; the message names the meshes and the skins.
    """
    skins = list(dict.fromkeys(f.doc.nodes[i].skin for i in mesh_nodes))
    joints = {s: skin_joints(f, s) for s in skins}
    ref = max(skins, key=lambda s: len(joints[s]))  # max keeps the first on ties
    ref_set = set(joints[ref])
    bad = [s for s in skins if not set(joints[s]) <= ref_set]
    if not bad:
        return ref
    users = {s: [node_name(f, i) for i in mesh_nodes if f.doc.nodes[i].skin == s] for s in skins}
    parts = []
    for s in skins:
        outside = [node_name(f, n) for n in joints[s] if n not in ref_set]
        extra = (
            f", {len(outside)} of them not joints of {_skin_label(f, ref)} (first: {outside[0]!r})" if outside else ""
        )
        parts.append(f"meshes {users[s]} use {_skin_label(f, s)} ({len(joints[s])} joints{extra})")
    raise f.error(
        "the skinned meshes use different skeletons: " + "; ".join(parts) + ". Convert the meshes of one skeleton: "
        "set source.mesh to one name or a list of names (e.g. source.mesh=" + repr(users[bad[0]][0]) + ")"
    )


def read_ibm(f: GltfFile, skin_index: int, count: int) -> np.ndarray:
    """``(count, 4, 4)`` inverse bind matrices of a skin, skin order (identity when absent)."""
    index = get(f.doc.skins[skin_index], "inverseBindMatrices")
    if index is None:
        return np.broadcast_to(np.eye(4), (count, 4, 4)).copy()
    ibm = f.accessor(index, f"skin {skin_index} inverseBindMatrices", {"MAT4"}, {FLOAT}, min_count=count)
    return ibm[:count].reshape(count, 4, 4).transpose(0, 2, 1)  # column-major


def check_ibm(f: GltfFile, skin_index: int, ibm: np.ndarray, labels: list[str]) -> None:
    """A bind matrix is the inverse of a joint's bind global: it must be invertible and affine
    (``labels[k]``, e.g. ``"[3] of joint 'arm' (node 5)"``, names matrix ``k`` in the message)."""
    det = np.linalg.det(ibm[:, :3, :3])
    for k in range(ibm.shape[0]):
        if not abs(det[k]) > 1e-12 or np.abs(ibm[k, 3] - [0, 0, 0, 1]).max() > 1e-6:
            why = f"singular (det {det[k]:.3g})" if not abs(det[k]) > 1e-12 else f"not affine (last row {ibm[k, 3]})"
            raise f.error(f"skin {skin_index} inverseBindMatrices{labels[k]} is {why}")


def bind_offset(f: GltfFile, what: str, ibm_ref: np.ndarray, ibm_own: np.ndarray, names: list[str]) -> np.ndarray:
    """The ``(4, 4)`` map ``D`` from a mesh's bind space to the reference skin's: ``IBM_own_j = IBM_ref_j @ D``
    for every joint ``j`` the mesh uses (``ibm_ref``, ``ibm_own``: ``(U, 4, 4)`` of those joints, ``names`` theirs).

    With ``D``, ``IBM_ref_j @ (D v) = IBM_own_j @ v``: the mesh skins exactly with the reference bind matrices.

    Raises:
        GltfError: no single ``D`` exists (the skins bind the same joints in different poses).
    """
    d = np.linalg.inv(ibm_ref) @ ibm_own  # (U, 4, 4)
    scale = max(1.0, float(np.abs(d).max()))
    off = np.abs(d - d[:1]).reshape(d.shape[0], -1).max(1)
    if (off > 1e-5 * scale).any():
        k = int(np.argmax(off))
        raise f.error(
            f"{what}: its skin binds joints {names[0]!r} and {names[k]!r} in another pose than the reference skin "
            f"(inverse bind matrices differ by different transforms, by up to {off[k]:.3g}): one character needs "
            "one bind pose for the joints its meshes share"
        )
    out = d[0].copy()
    out[3] = [0.0, 0.0, 0.0, 1.0]
    return out


def part_names(f: GltfFile, mesh_nodes: list[int]) -> list[str]:
    """Unique names of the mesh nodes (node name, ``node_<i>`` if unnamed, ``_<k>`` appended on a clash)."""
    names: list[str] = []
    for i in mesh_nodes:
        name, k = node_name(f, i), 1
        base = name
        while name in names:
            name, k = f"{base}_{k}", k + 1
        names.append(name)
    return names
