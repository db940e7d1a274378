"""Read an exported ``rig.glb`` with numpy and pygltflib only (no torch): the runtime's file access.

:class:`RigFile` parses the node tree, the skin (the ``J`` skeleton joints then the ``H`` helper
bones, docs/design.md section 4 and :mod:`torchrig.contract`), the skinned mesh and baked
animations through the shared torch-free glTF layer (:mod:`torchrig.gltf`); :func:`read_rig_glb`
returns it all as a dict of numpy arrays. Anything malformed raises :class:`RigFileError` naming the
file and the problem (a truncated file, a bad accessor, a tree that is not one).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from torchrig.contract import EXTRAS_KEY
from torchrig.errors import TorchrigError
from torchrig.gltf.components import FLOAT, UBYTE, USHORT
from torchrig.gltf.nodes import node_levels, node_local, node_parents, node_trs_vectors, quat_to_matrix_np, trs_np
from torchrig.gltf.reader import GltfFile, attributes, get

__all__ = ["RigFile", "RigFileError", "read_rig_glb", "quat_to_matrix_np", "trs_np"]

log = logging.getLogger(__name__)


class RigFileError(TorchrigError, ValueError):
    """An exported rig file that the runtime cannot evaluate: names the file and the problem."""


class RigFile:
    """Parsed ``rig.glb``: node tree, skin, mesh, animations (numpy).

    Args:
        path: the ``.glb`` (one embedded binary buffer, one skin, one or more skinned mesh nodes on it).
        num_joints: ``J`` (default: the skin's ``extras.torchrig.num_joints``); the remaining skin
            joints are the ``H`` helper bones.

    Attributes:
        skin_nodes ``(J + H,)`` node of each bone; mesh_node; node_parent ``(n_nodes,)``; levels (nodes by
        depth); base_local ``(n_nodes, 4, 4)``; rest_t / rest_q / rest_s ``(J + H, 3 | 4 | 3)``; names;
        bone_parent ``(J + H,)``; ibm ``(J + H, 4, 4)``; positions ``(V, 3)``; normals ``(V, 3)`` or None;
        joints / weights ``(V, 4n)``; faces ``(F, 3)`` -- every skinned mesh node's primitives concatenated, in
        file order; mesh_nodes (those nodes; mesh_node the first, whose space the runtime deforms into);
        meshes (per mesh node ``{"name", "node", "mesh_name", "vertex_offset", "vertex_count", "face_offset",
        "face_count", "primitives": [(V, F)]}``).
    """

    def __init__(self, path: str | os.PathLike, num_joints: int | None = None) -> None:
        self.path = path = Path(path)
        f = self.file = GltfFile(path, error=RigFileError)
        if not f.is_glb or len(f.items("buffers")) != 1 or get(f.items("buffers")[0], "uri") is not None:
            raise RigFileError(f"{path}: expected a GLB with one embedded binary buffer")
        self.gltf = f.doc
        skins = f.items("skins")
        if len(skins) != 1:
            raise RigFileError(f"{path}: expected exactly one skin, found {len(skins)}")
        nodes = f.items("nodes")
        skinned = [i for i, n in enumerate(nodes) if get(n, "mesh") is not None and get(n, "skin") is not None]
        if not skinned or any(get(nodes[i], "skin") != 0 for i in skinned):
            raise RigFileError(f"{path}: expected skinned mesh nodes all with skin 0, found nodes {skinned}")
        #: the skinned mesh nodes in file order; the first one's space is the rig's (the runtime's output)
        self.mesh_nodes = skinned
        self.mesh_node = skinned[0]
        skin = skins[0]
        joints = get(skin, "joints", [])
        if not isinstance(joints, list) or not joints or not all(isinstance(j, int) and 0 <= j < len(nodes)
                                                                  for j in joints):  # fmt: skip
            raise RigFileError(f"{path}: skin joints must be node indices in [0, {len(nodes)}), got {joints!r}")
        if len(set(joints)) != len(joints):
            raise RigFileError(f"{path}: a node is listed twice in the skin's joints")
        self.skin_nodes = np.asarray(joints, dtype=np.int64)
        B = len(joints)
        extras = get(skin, "extras", {})
        ours = extras.get(EXTRAS_KEY) if isinstance(extras, dict) else None
        stored = ours.get("num_joints") if isinstance(ours, dict) else None
        if stored is not None and (not isinstance(stored, int) or isinstance(stored, bool)):
            raise RigFileError(f"{path}: skin extras.{EXTRAS_KEY}.num_joints must be an integer, got {stored!r}")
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
        path, f, J = self.path, self.file, self.num_joints
        nodes = f.items("nodes")
        self.node_parent = np.asarray(node_parents(f), dtype=np.int64)
        self.levels, depth = node_levels(f, self.node_parent.tolist())
        if (depth[self.skin_nodes] < 0).any() or (depth[self.mesh_nodes] < 0).any():
            raise RigFileError(f"{path}: every skin joint and every skinned mesh node must be in the scene")
        for b in self.skin_nodes:
            if get(nodes[b], "matrix") is not None:
                raise RigFileError(f"{path}: skin joint node {b} uses a matrix; animated nodes must use TRS")
        self.base_local = np.stack([node_local(f, i) for i in range(len(nodes))])  # (n_nodes, 4, 4)
        trs = [node_trs_vectors(f, int(b)) for b in self.skin_nodes]
        self.rest_t, self.rest_q, self.rest_s = (np.stack([x[k] for x in trs]) for k in range(3))
        self.names = [str(get(nodes[b], "name") or f"node_{b}") for b in self.skin_nodes]
        # parents in bone indices: a joint's parent is a joint (or -1), a helper's is a joint
        index = {int(node): k for k, node in enumerate(self.skin_nodes)}
        self.bone_parent = np.array([index.get(int(self.node_parent[b]), -1) for b in self.skin_nodes], dtype=np.int64)
        if (self.bone_parent[:J] >= J).any():
            raise RigFileError(f"{path}: a skeleton joint is a child of a helper bone")
        if (self.bone_parent[J:] < 0).any() or (self.bone_parent[J:] >= J).any():
            raise RigFileError(f"{path}: every helper bone must be a child node of a skeleton joint")

    def _read_skin(self) -> None:
        """Inverse bind matrices ``(B, 4, 4)``, finite and invertible."""
        path, f, B = self.path, self.file, len(self.skin_nodes)
        index = get(f.items("skins")[0], "inverseBindMatrices")
        if index is None:
            self.ibm = np.broadcast_to(np.eye(4), (B, 4, 4)).copy()
        else:
            m = f.accessor(index, "skin 0 inverseBindMatrices", {"MAT4"}, {FLOAT}, count=B)
            self.ibm = m.reshape(B, 4, 4).transpose(0, 2, 1)  # column-major storage
        det = np.linalg.det(self.ibm[:, :3, :3])
        if not (np.abs(det) > 1e-12).all():
            b = int(np.argmin(np.abs(det)))
            raise RigFileError(
                f"{path}: skin 0 inverse bind matrix {b} (joint {self.names[b]!r}) is singular (det {det[b]:.3g})"
            )

    def _read_mesh(self) -> None:
        """Every skinned mesh node's primitives, concatenated: bind positions, normals, faces (offset) and the
        ``JOINTS_n``/``WEIGHTS_n`` sets side by side (padded to the most sets); :attr:`meshes` their ranges."""
        path, f = self.path, self.file
        meshes, nodes = f.items("meshes"), f.items("nodes")
        prims, self.meshes = [], []
        v0 = f0 = 0
        for node in self.mesh_nodes:
            mesh = get(nodes[node], "mesh")
            if not isinstance(mesh, int) or not 0 <= mesh < len(meshes):
                raise RigFileError(f"{path}: the skinned mesh node {node}'s mesh {mesh!r} does not exist")
            plist = get(meshes[mesh], "primitives", [])
            if not isinstance(plist, list) or not plist:
                raise RigFileError(f"{path}: mesh {mesh} has no primitives")
            counts = []
            for k, prim in enumerate(plist):
                p = self._read_primitive(prim, f"mesh {mesh} primitive {k}")
                counts.append((p[0].shape[0], p[3].shape[0]))
                prims.append(p)
            nv, nf = sum(c[0] for c in counts), sum(c[1] for c in counts)
            self.meshes.append({
                "name": str(get(nodes[node], "name") or f"node_{node}"), "node": int(node),
                "mesh_name": str(get(meshes[mesh], "name") or f"mesh_{mesh}"), "vertex_offset": v0,
                "vertex_count": nv, "face_offset": f0, "face_count": nf, "primitives": counts,
            })  # fmt: skip
            v0, f0 = v0 + nv, f0 + nf
        n = max(p[2].shape[1] for p in prims)
        self.positions = np.concatenate([p[0] for p in prims])
        normals = [p[1] for p in prims]
        self.normals = None if any(x is None for x in normals) else np.concatenate(normals)
        self.joints = np.concatenate([np.pad(p[2], ((0, 0), (0, n - p[2].shape[1]))) for p in prims])
        self.weights = np.concatenate([np.pad(p[4], ((0, 0), (0, n - p[4].shape[1]))) for p in prims])
        offsets = np.cumsum([0] + [p[0].shape[0] for p in prims])[:-1]
        self.faces = np.concatenate([p[3] + o for p, o in zip(prims, offsets, strict=True)])

    def _read_primitive(self, prim, what: str) -> tuple:
        """``(positions (V, 3), normals (V, 3) | None, joints (V, 4n), faces (F, 3), weights (V, 4n))`` of one."""
        path, f, B = self.path, self.file, len(self.skin_nodes)
        attrs = attributes(get(prim, "attributes"))
        positions = f.accessor(attrs.get("POSITION"), f"{what} POSITION", {"VEC3"}, {FLOAT})
        V = positions.shape[0]
        normals = (f.accessor(attrs["NORMAL"], f"{what} NORMAL", {"VEC3"}, {FLOAT}, count=V)
                   if "NORMAL" in attrs else None)  # fmt: skip
        sets = sorted(int(k[7:]) for k in attrs if k.startswith("JOINTS_") and k[7:].isdigit())
        if not sets or sets != list(range(len(sets))) or any(f"WEIGHTS_{n}" not in attrs for n in sets):
            raise RigFileError(f"{path}: {what}: expected JOINTS_0..n with matching WEIGHTS_0..n, got {sorted(attrs)}")
        js = [f.accessor(attrs[f"JOINTS_{n}"], f"{what} JOINTS_{n}", {"VEC4"}, {UBYTE, USHORT}, count=V) for n in sets]
        ws = [f.accessor(attrs[f"WEIGHTS_{n}"], f"{what} WEIGHTS_{n}", {"VEC4"}, {FLOAT, UBYTE, USHORT}, count=V,
                         normalize=True) for n in sets]  # fmt: skip
        joints, weights = np.concatenate(js, 1), np.concatenate(ws, 1)
        if joints.min() < 0 or joints.max() >= B:
            raise RigFileError(f"{path}: {what}: JOINTS_n index out of range [0, {B})")
        if (weights < 0).any():
            raise RigFileError(f"{path}: {what}: negative skin weight at vertex {int(np.argmax((weights < 0).any(1)))}")
        off = np.abs(weights.sum(1) - 1.0)
        if (off > 1e-3).any():  # glTF: the weights of a vertex sum to 1 (the writer makes it exact in float32)
            v = int(np.argmax(off))
            raise RigFileError(f"{path}: {what}: the skin weights of vertex {v} sum to {weights[v].sum():.6g}, not 1")
        indices = get(prim, "indices")
        if indices is not None:
            idx = f.accessor(indices, f"{what} indices", {"SCALAR"}, {UBYTE, USHORT, 5125})[:, 0]
            if idx.shape[0] % 3 or idx.max(initial=0) >= V:
                raise RigFileError(
                    f"{path}: {what}: triangle indices: {idx.shape[0]} indices, largest {idx.max()}, V={V}"
                )
            faces = idx.reshape(-1, 3).astype(np.int64)
        else:
            faces = np.zeros((0, 3), dtype=np.int64)
        return positions, normals, joints, faces, weights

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
        J, H, f = self.num_joints, self.num_helpers, self.file
        skin_nodes = {int(n) for n in self.skin_nodes}
        out = {}
        for a, anim in enumerate(f.items("animations")):
            name = str(get(anim, "name") or f"animation_{a}")
            samplers, channels = get(anim, "samplers", []), get(anim, "channels", [])
            if not isinstance(samplers, list) or not isinstance(channels, list):
                raise RigFileError(f"{self.path}: animation {name!r}: samplers and channels must be arrays")
            times, tracks = None, {}
            ok = True
            for c, ch in enumerate(channels):
                what = f"animation {name!r} channel {c}"
                si, target = get(ch, "sampler"), get(ch, "target")
                node, path = get(target, "node"), get(target, "path")
                if not isinstance(si, int) or not 0 <= si < len(samplers):
                    raise RigFileError(f"{self.path}: {what}: sampler {si!r} does not exist")
                if path not in ("translation", "rotation", "scale") or not isinstance(node, int):
                    raise RigFileError(f"{self.path}: {what}: target {node!r}.{path!r} is not a node's T, R or S")
                smp = samplers[si]
                t = f.accessor(get(smp, "input"), f"{what} input", {"SCALAR"}, {FLOAT})[:, 0]
                other_grid = times is not None and not np.array_equal(t, times)
                if get(smp, "interpolation", "LINEAR") != "LINEAR" or other_grid:
                    ok = False
                    break
                times = t
                vec = "VEC4" if path == "rotation" else "VEC3"
                tracks[(node, path)] = f.accessor(get(smp, "output"), f"{what} output", {vec}, {FLOAT}, count=len(t))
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
            unused = [k for k in tracks if k[0] not in skin_nodes]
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
        root joints' parent node), ``mesh_transform`` ``(4, 4)`` (global of the first mesh node),
        ``inverse_bind`` ``(J + H, 4, 4)``, ``bind_vertices`` ``(V, 3)``, ``normals`` ``(V, 3)`` or
        None, ``faces`` ``(F, 3)``, ``weight_indices`` / ``weight_values`` ``(V, 4n)`` (all
        ``JOINTS_n``/``WEIGHTS_n`` sets side by side), ``animations`` (see
        :meth:`RuntimeRig.animations`), ``skin_nodes`` ``(J + H,)``, ``mesh_node`` (the first),
        ``mesh_nodes``, ``mesh_transforms`` ``(M, 4, 4)`` and ``meshes`` (:attr:`RigFile.meshes`).
    """
    g = RigFile(path, num_joints)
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
        "mesh_nodes": list(g.mesh_nodes),
        "mesh_transforms": rest[g.mesh_nodes],
        "meshes": [dict(m) for m in g.meshes],
    }
