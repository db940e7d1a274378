"""Read an exported ``rig.glb`` with numpy and pygltflib only (no torch): the runtime's file access.

:class:`GlbRig` parses the node tree, the skin (the ``J`` skeleton joints then the ``H`` helper
bones), the skinned mesh and baked animations; :func:`read_rig_glb` returns it all as a dict of
numpy arrays. The two numpy rotation helpers here (quaternion -> matrix, ``T @ R @ S``) exist only
because this side of torchrig must not import torch (it stands for a game engine); all other
rotation math lives in :mod:`torchrig.rotations`.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
import pygltflib

from torchrig.errors import TorchrigError

__all__ = ["GlbRig", "RigFileError", "read_rig_glb", "quat_to_matrix_np", "trs_np"]

log = logging.getLogger(__name__)

_DTYPES = {5120: "<i1", 5121: "<u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}
_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_NORM = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0}  # glTF normalized integer divisors


class RigFileError(TorchrigError, ValueError):
    """An exported rig file that the runtime cannot evaluate: names the file and the problem."""


# --------------------------------------------------------------------------- numpy rotation math (minimal)
def quat_to_matrix_np(q: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` of xyzw quaternions ``(..., 4)`` (normalised first)."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    m = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]  # fmt: skip
    return np.stack(m, -1).reshape(q.shape[:-1] + (3, 3))


def trs_np(t: np.ndarray, q: np.ndarray, s: np.ndarray) -> np.ndarray:
    """``T @ R @ S`` of ``(..., 3)``, ``(..., 4)``, ``(..., 3)`` (broadcast): ``(..., 4, 4)``."""
    r = quat_to_matrix_np(q) * s[..., None, :]
    shape = np.broadcast_shapes(r.shape[:-2], t.shape[:-1])
    m = np.zeros(shape + (4, 4))
    m[..., :3, :3] = r
    m[..., :3, 3] = t
    m[..., 3, 3] = 1.0
    return m


# --------------------------------------------------------------------------- glTF access
def _accessor(gltf: pygltflib.GLTF2, blob: bytes, i: int, where: str) -> np.ndarray:
    """Decode accessor ``i`` as float64 (floats, normalized ints) or int64: ``(count,)``, ``(count, c)`` or
    ``(count, 4, 4)`` row-major for MAT4."""
    if i is None or not 0 <= i < len(gltf.accessors):
        raise RigFileError(f"{where}: accessor {i} does not exist")
    a = gltf.accessors[i]
    if a.sparse is not None or a.bufferView is None:
        raise RigFileError(f"{where}: accessor {i} is sparse or has no bufferView (not supported)")
    if a.componentType not in _DTYPES or a.type not in _NCOMP:
        raise RigFileError(f"{where}: accessor {i} has componentType {a.componentType} / type {a.type!r}")
    v = gltf.bufferViews[a.bufferView]
    if v.buffer != 0:
        raise RigFileError(f"{where}: accessor {i} uses buffer {v.buffer}; only the GLB binary chunk is supported")
    dt = np.dtype(_DTYPES[a.componentType])
    n = _NCOMP[a.type]
    elem = dt.itemsize * n
    stride = v.byteStride or elem
    start = (v.byteOffset or 0) + (a.byteOffset or 0)
    end = start + (a.count - 1) * stride + elem if a.count else start
    if end > (v.byteOffset or 0) + v.byteLength or end > len(blob):
        raise RigFileError(f"{where}: accessor {i} reads past its bufferView / the binary chunk")
    arr = np.ndarray((a.count, n), dtype=dt, buffer=blob, offset=start, strides=(stride, dt.itemsize)).copy()
    if np.issubdtype(dt, np.floating) or a.normalized:
        arr = arr.astype(np.float64)
        if a.normalized:
            arr = np.maximum(arr / _NORM[a.componentType], -1.0)
    else:
        arr = arr.astype(np.int64)
    if a.type == "MAT4":
        return arr.reshape(-1, 4, 4).transpose(0, 2, 1)  # column-major storage
    return arr[:, 0] if n == 1 else arr


def _load_glb(path: Path) -> tuple[pygltflib.GLTF2, bytes]:
    if not path.is_file():
        raise RigFileError(f"{path}: no such file")
    try:
        gltf = pygltflib.GLTF2.load(str(path))
    except Exception as e:  # pygltflib raises bare exceptions on malformed files
        raise RigFileError(f"{path}: not a readable glTF file ({e})") from e
    blob = gltf.binary_blob()
    if blob is None or len(gltf.buffers) != 1 or gltf.buffers[0].uri:
        raise RigFileError(f"{path}: expected a GLB with one embedded binary buffer")
    return gltf, bytes(blob)


def _node_trs(node: pygltflib.Node) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = np.asarray(node.translation if node.translation is not None else [0.0, 0.0, 0.0], dtype=np.float64)
    q = np.asarray(node.rotation if node.rotation is not None else [0.0, 0.0, 0.0, 1.0], dtype=np.float64)
    s = np.asarray(node.scale if node.scale is not None else [1.0, 1.0, 1.0], dtype=np.float64)
    return t, q, s


def _node_local(node: pygltflib.Node) -> np.ndarray:
    if node.matrix is not None:
        return np.asarray(node.matrix, dtype=np.float64).reshape(4, 4).T
    return trs_np(*_node_trs(node))


class GlbRig:
    """Parsed ``rig.glb``: node tree, skin, mesh, animations (numpy)."""

    def __init__(self, path: str | os.PathLike, num_joints: int | None = None) -> None:
        self.path = path = Path(path)
        gltf, blob = self.gltf, self.blob = _load_glb(path)
        if len(gltf.skins) != 1:
            raise RigFileError(f"{path}: expected exactly one skin, found {len(gltf.skins)}")
        skinned = [i for i, n in enumerate(gltf.nodes) if n.mesh is not None and n.skin is not None]
        if len(skinned) != 1:
            raise RigFileError(f"{path}: expected exactly one skinned mesh node, found {len(skinned)}")
        self.mesh_node = skinned[0]
        skin = gltf.skins[0]
        self.skin_nodes = np.asarray(skin.joints, dtype=np.int64)
        B = len(skin.joints)
        stored = ((skin.extras or {}).get("torchrig") or {}).get("num_joints")
        if num_joints is None:
            num_joints = stored
        if num_joints is None:
            raise RigFileError(f"{path}: cannot tell skeleton joints from helpers (no num_joints given or in skin)")
        if stored is not None and stored != num_joints:
            raise RigFileError(
                f"{path}: the skin has {stored} skeleton joints, not num_joints={num_joints} (the controller's J)"
            )
        if not 0 < num_joints <= B:
            raise RigFileError(f"{path}: num_joints={num_joints} but the skin has {B} joints")
        self.num_joints = int(num_joints)
        self.num_helpers = B - self.num_joints
        self._read_tree()
        self._read_skin()
        self._read_mesh()

    def _read_tree(self) -> None:
        """Node parents, depth levels from the scene roots, rest local transforms, bone names and parents."""
        path, gltf, J = self.path, self.gltf, self.num_joints
        # node tree: parents, depth levels from the scene roots
        n_nodes = len(gltf.nodes)
        self.node_parent = np.full(n_nodes, -1, dtype=np.int64)
        for i, node in enumerate(gltf.nodes):
            for c in node.children or []:
                if self.node_parent[c] >= 0:
                    raise RigFileError(f"{path}: node {c} has two parents")
                self.node_parent[c] = i
        scene = gltf.scenes[gltf.scene or 0] if gltf.scenes else None
        roots = list(scene.nodes) if scene else [i for i in range(n_nodes) if self.node_parent[i] < 0]
        depth = np.full(n_nodes, -1, dtype=np.int64)
        frontier, d = roots, 0
        while frontier:
            depth[frontier] = d
            frontier = [c for i in frontier for c in (gltf.nodes[i].children or [])]
            d += 1
            if d > n_nodes:
                raise RigFileError(f"{path}: the node hierarchy has a cycle")
        if (depth[self.skin_nodes] < 0).any() or depth[self.mesh_node] < 0:
            raise RigFileError(f"{path}: every skin joint and the skinned mesh node must be in the scene")
        self.levels = [np.nonzero(depth == k)[0] for k in range(d)]
        for b in self.skin_nodes:
            if gltf.nodes[b].matrix is not None:
                raise RigFileError(f"{path}: skin joint node {b} uses a matrix; animated nodes must use TRS")
        self.base_local = np.stack([_node_local(n) for n in gltf.nodes])  # (n_nodes, 4, 4)
        trs = [_node_trs(gltf.nodes[b]) for b in self.skin_nodes]
        self.rest_t, self.rest_q, self.rest_s = (np.stack([x[k] for x in trs]) for k in range(3))
        self.names = [gltf.nodes[b].name or f"node_{b}" for b in self.skin_nodes]
        # parents in bone indices: a joint's parent is a joint (or -1), a helper's is a joint
        index = {int(node): k for k, node in enumerate(self.skin_nodes)}
        self.bone_parent = np.array([index.get(int(self.node_parent[b]), -1) for b in self.skin_nodes], dtype=np.int64)
        if (self.bone_parent[:J] >= J).any():
            raise RigFileError(f"{path}: a skeleton joint is a child of a helper bone")
        if (self.bone_parent[J:] < 0).any() or (self.bone_parent[J:] >= J).any():
            raise RigFileError(f"{path}: every helper bone must be a child node of a skeleton joint")

    def _read_skin(self) -> None:
        """Inverse bind matrices ``(B, 4, 4)``."""
        path, skin, B = self.path, self.gltf.skins[0], len(self.skin_nodes)
        if skin.inverseBindMatrices is None:
            self.ibm = np.broadcast_to(np.eye(4), (B, 4, 4)).copy()
        else:
            self.ibm = _accessor(self.gltf, self.blob, skin.inverseBindMatrices, f"{path}: skin.inverseBindMatrices")
        if self.ibm.shape != (B, 4, 4):
            raise RigFileError(f"{path}: {self.ibm.shape[0]} inverse bind matrices for {B} skin joints")

    def _read_mesh(self) -> None:
        """Bind positions, normals, faces and the ``JOINTS_n``/``WEIGHTS_n`` sets side by side."""
        path, gltf, blob, B = self.path, self.gltf, self.blob, len(self.skin_nodes)
        prims = gltf.meshes[gltf.nodes[self.mesh_node].mesh].primitives
        if len(prims) != 1:
            raise RigFileError(f"{path}: expected one mesh primitive, found {len(prims)}")
        attrs = {k: v for k, v in vars(prims[0].attributes).items() if v is not None}
        self.positions = _accessor(gltf, blob, attrs.get("POSITION"), f"{path}: POSITION")
        V = self.positions.shape[0]
        self.normals = _accessor(gltf, blob, attrs["NORMAL"], f"{path}: NORMAL") if "NORMAL" in attrs else None
        sets = sorted(int(k.split("_")[1]) for k in attrs if k.startswith("JOINTS_"))
        if not sets or sets != list(range(len(sets))) or any(f"WEIGHTS_{n}" not in attrs for n in sets):
            raise RigFileError(f"{path}: expected JOINTS_0..n with matching WEIGHTS_0..n, got {sorted(attrs)}")
        js = [_accessor(gltf, blob, attrs[f"JOINTS_{n}"], f"{path}: JOINTS_{n}") for n in sets]
        ws = [_accessor(gltf, blob, attrs[f"WEIGHTS_{n}"], f"{path}: WEIGHTS_{n}") for n in sets]
        self.joints, self.weights = np.concatenate(js, 1), np.concatenate(ws, 1)
        if self.joints.shape[0] != V or self.weights.shape[0] != V:
            raise RigFileError(f"{path}: JOINTS/WEIGHTS have {self.joints.shape[0]} elements for {V} vertices")
        if self.joints.min() < 0 or self.joints.max() >= B:
            raise RigFileError(f"{path}: JOINTS_n index out of range [0, {B})")
        if prims[0].indices is not None:
            self.faces = _accessor(gltf, blob, prims[0].indices, f"{path}: indices").reshape(-1, 3)
        else:
            self.faces = np.zeros((0, 3), dtype=np.int64)

    def globals(self, local: np.ndarray) -> np.ndarray:
        """Global transforms ``(N, n_nodes, 4, 4)`` of local ``(N, n_nodes, 4, 4)``: ``G = G_parent @ L``."""
        glob = np.empty_like(local)
        for k, idx in enumerate(self.levels):
            glob[:, idx] = local[:, idx] if k == 0 else glob[:, self.node_parent[idx]] @ local[:, idx]
        return glob

    def rest_globals(self) -> np.ndarray:
        return self.globals(self.base_local[None])[0]

    def animations(self) -> dict[str, dict[str, np.ndarray]]:
        """Clips whose channels share one time grid and are LINEAR: ``{name: {"times", "rotations", ...}}``."""
        J, H = self.num_joints, self.num_helpers
        where = {int(n): k for k, n in enumerate(self.skin_nodes)}
        out = {}
        for a, anim in enumerate(self.gltf.animations):
            name = anim.name or f"animation_{a}"
            times, tracks = None, {}
            ok = True
            for ch in anim.channels:
                smp = anim.samplers[ch.sampler]
                t = _accessor(self.gltf, self.blob, smp.input, f"{self.path}: animation {name!r} input")
                if (smp.interpolation or "LINEAR") != "LINEAR" or (times is not None and not np.array_equal(t, times)):
                    ok = False
                    break
                times = t
                tracks[(ch.target.node, ch.target.path)] = _accessor(
                    self.gltf, self.blob, smp.output, f"{self.path}: animation {name!r} output"
                )
            if not ok or times is None:
                log.warning("%s: animation %r is not LINEAR on one time grid; not read", self.path, name)
                continue
            T = times.shape[0]
            clip = {"times": times}
            rest = {"translation": self.rest_t, "rotation": self.rest_q, "scale": self.rest_s}
            for key, path, bones in [("rotations", "rotation", range(J))] + [
                (f"helper_{p}", p, range(J, J + H)) for p in ("translation", "rotation", "scale")
            ]:
                cols = []
                for b in bones:
                    v = tracks.get((int(self.skin_nodes[b]), path))
                    cols.append(np.broadcast_to(rest[path][b], (T, rest[path].shape[1])) if v is None else v)
                clip[key] = np.stack(cols, 1) if cols else np.zeros((T, 0, 4 if path == "rotation" else 3))
            unused = [k for k in tracks if k[0] not in where]
            if unused:
                log.warning("%s: animation %r targets nodes outside the skin: %s (ignored)", self.path, name, unused)
            out[name] = clip
        return out


def read_rig_glb(path: str | os.PathLike, num_joints: int | None = None) -> dict:
    """Read an exported ``rig.glb`` back into numpy arrays (float64 of the stored values).

    Args:
        path: the ``.glb``.
        num_joints: ``J`` (default: from the skin's ``extras.torchrig.num_joints``).

    Returns:
        dict with ``joint_names`` (J), ``helper_names`` (H), ``parents`` ``(J,)`` (-1 for roots),
        ``helper_parents`` ``(H,)``, ``rest_translations`` / ``rest_rotations`` / ``rest_scales``
        ``(J, 3 | 4 | 3)``, ``helper_rest_translation`` / ``helper_rest_rotation`` /
        ``helper_rest_scale`` ``(H, 3 | 4 | 3)``, ``root_transform`` ``(4, 4)`` (global of the
        root joints' parent node), ``mesh_transform`` ``(4, 4)`` (global of the mesh node),
        ``inverse_bind`` ``(J + H, 4, 4)``, ``bind_vertices`` ``(V, 3)``, ``normals`` ``(V, 3)`` or
        None, ``faces`` ``(F, 3)``, ``weight_indices`` / ``weight_values`` ``(V, 4n)`` (all
        ``JOINTS_n``/``WEIGHTS_n`` sets side by side), ``animations`` (see
        :meth:`RuntimeRig.animations`), ``skin_nodes`` ``(J + H,)``, ``mesh_node``.
    """
    g = GlbRig(path, num_joints)
    J = g.num_joints
    rest = g.rest_globals()
    roots = [int(g.skin_nodes[j]) for j in range(J) if g.bone_parent[j] < 0]
    above = {int(g.node_parent[r]) for r in roots}
    if len(above) != 1:
        raise RigFileError(f"{path}: the root joints do not share one parent node")
    p = above.pop()
    return {
        "joint_names": g.names[:J],
        "helper_names": g.names[J:],
        "parents": g.bone_parent[:J].copy(),
        "helper_parents": g.bone_parent[J:].copy(),
        "rest_translations": g.rest_t[:J],
        "rest_rotations": g.rest_q[:J],
        "rest_scales": g.rest_s[:J],
        "helper_rest_translation": g.rest_t[J:],
        "helper_rest_rotation": g.rest_q[J:],
        "helper_rest_scale": g.rest_s[J:],
        "root_transform": np.eye(4) if p < 0 else rest[p],
        "mesh_transform": rest[g.mesh_node],
        "inverse_bind": g.ibm,
        "bind_vertices": g.positions,
        "normals": g.normals,
        "faces": g.faces,
        "weight_indices": g.joints,
        "weight_values": g.weights,
        "animations": g.animations(),
        "skin_nodes": g.skin_nodes.copy(),
        "mesh_node": g.mesh_node,
    }
