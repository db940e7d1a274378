"""Read a skinned glTF 2.0 asset (``.glb``, or ``.gltf`` with external or data-URI buffers).

The reader follows the glTF 2.0 specification exactly (pygltflib parses the JSON; trimesh would
drop the skin):

- **Skeleton**: the skin's joints. Parent of a joint = its nearest ancestor node that is also
  a skin joint (-1 for a root); non-joint nodes *between* two joints must have the identity
  transform (otherwise they are refused: a pose holds one local rotation per joint). Names are
  the node names; a missing name becomes ``joint_<i>`` and a duplicated one ``<name>_<i>``
  (``i`` = index in the skin). Rest TRS = the node's ``translation/rotation/scale`` or its
  decomposed ``matrix``. ``root_transform`` = the global transform of the node above the
  skeleton roots (all roots must agree on it).
- **Joint order**: skeleton order is the skin order whenever that is topological (parents
  first), the usual case. Otherwise the joints are **reordered** (a stable topological sort that
  keeps the skin order where it can) and :attr:`GltfSource.skin_joint_order` records the
  permutation; ``JOINTS_n`` indices, inverse bind matrices and animations are remapped to it.
- **Skinning**: skin matrix = ``inv(global of the skinned mesh node) @ global of the joint @ IBM``
  (``mesh_transform`` and ``inverse_bind`` are handed to the :class:`~torchrig.deformers.Deformer`),
  so deformed vertices live in the mesh node's space. The bind pose need not be the rest pose:
  the rest mesh is the skinning of the nodes' rest TRS.
- **Mesh**: all primitives of the skinned mesh concatenated (face indices offset); TRIANGLES
  only; indices optional. All ``JOINTS_n/WEIGHTS_n`` sets are concatenated into ``(V, K)``,
  float or normalized ``UNSIGNED_BYTE``/``UNSIGNED_SHORT`` weights, renormalised to sum 1.
  Morph targets are ignored when the mesh's default ``weights`` are zero and refused otherwise
  (pygltflib does not read a node-level ``weights`` override).
- **Animations** (details in :mod:`torchrig.io._gltf_animation`): ``rotation`` channels on
  joints become poses (LINEAR = slerp, STEP, CUBICSPLINE = Hermite then normalised), sampled
  uniformly at ``fps`` (default 30) from the clip's first to its last keyframe, the end time
  always included; ``fps=None`` samples at the keyframe times. Joint ``translation``/``scale``
  channels are ignored when they hold the rest value and dropped with a warning otherwise;
  channels on non-joint nodes are ignored with a warning; ``weights`` (morph-target) animation
  of the skinned mesh node is refused.

Anything malformed or unsupported raises :class:`GltfError` naming the file and the problem.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from torchrig.deformers.base import Deformer
from torchrig.gltf.components import FLOAT
from torchrig.gltf.reader import GltfError, GltfFile, get
from torchrig.io._gltf_animation import read_clips
from torchrig.io._gltf_mesh import QUANTIZATION, check_weights, read_primitives
from torchrig.io._gltf_nodes import (
    Hierarchy,
    joint_names,
    node_name,
    node_trs,
    skeleton_parents,
    topological_order,
)
from torchrig.rotations import quat_normalize
from torchrig.skeleton import Skeleton

__all__ = ["GltfError", "GltfSource", "read_gltf", "load_gltf", "make_deformer", "DEFORMER_KINDS"]

#: deformer kinds :func:`load_gltf` builds
DEFORMER_KINDS = ("lbs", "dqs", "delta_mush")
#: required extensions that do not change geometry, skins or animations
_HARMLESS_EXTENSION_PREFIXES = ("KHR_materials_", "KHR_texture_", "EXT_texture_", "KHR_lights_")


@dataclass
class GltfSource:
    """A source asset as read from a skinned glTF file (tensors in the requested dtype).

    Attributes:
        path: the file.
        skeleton: the skin joints (see the module docstring for names, parents, order).
        bind_vertices: ``(V, 3)`` vertex positions as stored (bind pose, mesh-node space).
        faces: ``(F, 3)`` long triangle indices.
        inverse_bind: ``(J, 4, 4)`` inverse bind matrices (identity if the skin has none), skeleton order.
        mesh_transform: ``(4, 4)`` rest global transform of the skinned mesh node.
        weight_indices: ``(V, K)`` long joint indices (skeleton order), ``K = 4 * number of sets``.
        weight_values: ``(V, K)`` weights, non-negative, summing to 1 per vertex.
        animations: clip name -> ``(T, J, 4)`` local joint rotations (xyzw).
        clip_times: clip name -> ``(T,)`` sample times in seconds.
        mesh_node_name: name of the skinned mesh node (``node_<i>`` if unnamed).
        joint_node_indices: ``J`` node index of each skeleton joint.
        skin_joint_order: ``J`` skin index of each skeleton joint (identity unless the skin's
            order was not topological).
    """

    path: Path
    skeleton: Skeleton
    bind_vertices: Tensor
    faces: Tensor
    inverse_bind: Tensor
    mesh_transform: Tensor
    weight_indices: Tensor
    weight_values: Tensor
    animations: dict[str, Tensor]
    clip_times: dict[str, Tensor]
    mesh_node_name: str
    joint_node_indices: list[int]
    skin_joint_order: list[int]

    def to_deformer(self, deformer: str = "lbs", **deformer_kwargs: Any) -> Deformer:
        """The source rig of this asset; see :func:`make_deformer`."""
        return make_deformer(self, deformer, **deformer_kwargs)


# --- selection and skeleton --------------------------------------------------------------------------
def _check_extensions(f: GltfFile) -> None:
    for ext in get(f.doc, "extensionsRequired", []):
        if ext != QUANTIZATION and not ext.startswith(_HARMLESS_EXTENSION_PREFIXES):
            raise f.error(f"required extension {ext!r} is not supported")


def _select_mesh_node(f: GltfFile, mesh: str | None) -> int:
    nodes = f.doc.nodes or []
    if not f.doc.skins:
        raise f.error("no skin: this is not a skinned asset (the file defines no skins)")
    cands = [i for i, n in enumerate(nodes) if get(n, "mesh") is not None and get(n, "skin") is not None]
    if not cands:
        raise f.error("no skinned mesh: no node has both a mesh and a skin")
    names = [node_name(f, i) for i in cands]
    if mesh is not None:
        hits = [i for i, name in zip(cands, names, strict=True) if name == mesh]
        if not hits:  # fall back to the mesh's own name
            meshes = f.doc.meshes or []
            hits = [i for i in cands if nodes[i].mesh < len(meshes) and get(meshes[nodes[i].mesh], "name") == mesh]
        if len(hits) != 1:
            what = "no" if not hits else "several"
            raise f.error(f"mesh={mesh!r}: {what} skinned mesh node of that name; skinned mesh nodes are {names}")
        return hits[0]
    if len(cands) > 1:
        by_mesh: dict[int, set[int]] = {}
        for i in cands:
            by_mesh.setdefault(nodes[i].mesh, set()).add(nodes[i].skin)
        multi = [m for m, s in by_mesh.items() if len(s) > 1]
        why = f"mesh {multi[0]} is bound to several skins" if multi else "several skinned meshes"
        raise f.error(f"{why}; select one with mesh=<node name> among {names}")
    return cands[0]


# --- the reader --------------------------------------------------------------------------------------
def read_gltf(
    path: str | Path, mesh: str | None = None, fps: float | None = 30.0, dtype: torch.dtype = torch.float32
) -> GltfSource:
    """Read a skinned glTF asset into a :class:`GltfSource` (see the module docstring for the rules).

    Args:
        path: ``.glb`` or ``.gltf`` file.
        mesh: name of the skinned mesh node to read (needed when the file has several), or of its mesh.
        fps: animation sampling rate (end time included), or None to sample at the keyframe times.
        dtype: floating dtype of the returned tensors (decoding is float64 throughout).

    Raises:
        GltfError: malformed or unsupported input (the message names the file and the problem).
    """
    f = GltfFile(path)
    _check_extensions(f)
    h = Hierarchy(f)
    nodes = f.doc.nodes
    mesh_node = _select_mesh_node(f, mesh)
    skin_index = nodes[mesh_node].skin
    if not 0 <= skin_index < len(f.doc.skins):
        raise f.error(f"node {mesh_node}: skin {skin_index} does not exist")
    skin = f.doc.skins[skin_index]
    skin_joints = list(get(skin, "joints", []))
    if not skin_joints:
        raise f.error(f"skin {skin_index} has no joints")
    for n in skin_joints:
        if not isinstance(n, int) or not 0 <= n < len(nodes):
            raise f.error(f"skin {skin_index}: joint node {n!r} does not exist ({len(nodes)} nodes)")
    if len(set(skin_joints)) != len(skin_joints):
        raise f.error(f"skin {skin_index}: a node is listed twice in joints {skin_joints}")
    J = len(skin_joints)
    skin_parents, above = skeleton_parents(f, h, skin_joints)
    order = topological_order(skin_parents)  # skeleton joint j = skin joint order[j]
    to_skel = np.empty(J, dtype=np.int64)
    to_skel[order] = np.arange(J)
    parents = [-1 if skin_parents[k] < 0 else int(to_skel[skin_parents[k]]) for k in order]
    joint_nodes = [skin_joints[k] for k in order]
    names = [joint_names(f, skin_joints)[k] for k in order]

    roots = sorted({above[k] for k in order if skin_parents[k] < 0})
    root_globals = [h.globl(r) for r in roots]
    for r, g in zip(roots[1:], root_globals[1:], strict=True):
        if np.abs(g - root_globals[0]).max() > 1e-6 * max(1.0, np.abs(g).max()):
            first = node_name(f, roots[0]) if roots[0] >= 0 else "the scene root"
            raise f.error(
                f"the skeleton roots hang below nodes with different global transforms ({first!r} and "
                f"{node_name(f, r)!r}): a skeleton has one root transform"
            )
    trs = [node_trs(f, n) for n in joint_nodes]
    rest_t, rest_q, rest_s = (np.stack([x[i] for x in trs]) for i in range(3))

    ibm_index = get(skin, "inverseBindMatrices")
    if ibm_index is None:
        ibm = np.broadcast_to(np.eye(4), (J, 4, 4)).copy()
    else:
        ibm = f.accessor(ibm_index, f"skin {skin_index} inverseBindMatrices", {"MAT4"}, {FLOAT}, min_count=J)
        ibm = ibm[:J].reshape(J, 4, 4).transpose(0, 2, 1)[order]  # column-major
    # a bind matrix is the inverse of a joint's bind global: it must itself be invertible and affine
    det = np.linalg.det(ibm[:, :3, :3])
    for j in range(J):
        if not abs(det[j]) > 1e-12 or np.abs(ibm[j, 3] - [0, 0, 0, 1]).max() > 1e-6:
            why = f"singular (det {det[j]:.3g})" if not abs(det[j]) > 1e-12 else f"not affine (last row {ibm[j, 3]})"
            raise f.error(
                f"skin {skin_index} inverseBindMatrices[{order[j]}] of joint {names[j]!r} (node {joint_nodes[j]}) "
                f"is {why}"
            )

    mesh_global = h.globl(mesh_node)
    if abs(np.linalg.det(mesh_global[:3, :3])) < 1e-12:
        raise f.error(f"the skinned mesh node {node_name(f, mesh_node)!r} has a singular global transform")
    positions, faces, wj, wv = read_primitives(f, nodes[mesh_node].mesh)
    wj, wv = check_weights(f, wj, wv, J)
    wj = to_skel[wj]

    poses, times = read_clips(f, joint_nodes, names, rest_q, rest_t, rest_s, {mesh_node}, fps)

    def tens(x: np.ndarray) -> Tensor:
        return torch.as_tensor(np.ascontiguousarray(x), dtype=dtype)

    skeleton = Skeleton(
        names=names,
        parents=torch.tensor(parents, dtype=torch.long),
        rest_translations=tens(rest_t),
        rest_rotations=tens(rest_q),
        rest_scales=tens(rest_s),
        root_transform=tens(root_globals[0]),
    )
    return GltfSource(
        path=Path(path),
        skeleton=skeleton,
        bind_vertices=tens(positions),
        faces=torch.as_tensor(faces, dtype=torch.long),
        inverse_bind=tens(ibm),
        mesh_transform=tens(mesh_global),
        weight_indices=torch.as_tensor(wj, dtype=torch.long),
        weight_values=tens(wv),
        animations={k: quat_normalize(tens(v)) for k, v in poses.items()},
        clip_times={k: tens(v) for k, v in times.items()},
        mesh_node_name=node_name(f, mesh_node),
        joint_node_indices=joint_nodes,
        skin_joint_order=[int(k) for k in order],
    )


def make_deformer(rig: GltfSource, deformer: str = "lbs", **deformer_kwargs: Any) -> Deformer:
    """Build the source rig of a read asset.

    Args:
        rig: what :func:`read_gltf` returned.
        deformer: ``"lbs"`` (:class:`~torchrig.deformers.LBSDeformer`), ``"dqs"``
            (:class:`~torchrig.deformers.DQSDeformer`) or ``"delta_mush"``
            (:class:`~torchrig.deformers.delta_mush.DeltaMushDeformer`).
        **deformer_kwargs: options of that deformer (e.g. ``iterations``, ``step`` for Delta Mush).

    Returns:
        the deformer, with ``animations`` set, ``name = "<file stem>_<kind>"`` and
        ``source_info = {"path": ..., "kind": ...}``.
    """
    from torchrig.skinned_mesh import SkinnedMesh

    mesh = SkinnedMesh.from_attributes(rig)
    name = f"{rig.path.stem}_{deformer}"
    if deformer in ("lbs", "dqs"):
        from torchrig.deformers.skinned import DQSDeformer, LBSDeformer

        if deformer_kwargs:
            raise ValueError(f"deformer {deformer!r} takes no options, got {sorted(deformer_kwargs)}")
        cls = LBSDeformer if deformer == "lbs" else DQSDeformer
        result: Deformer = cls(mesh, name=name)
    elif deformer == "delta_mush":
        from torchrig.deformers.delta_mush import DeltaMushDeformer

        result = DeltaMushDeformer(mesh, name=name, **deformer_kwargs)
    else:
        raise ValueError(f"deformer: expected one of {DEFORMER_KINDS}, got {deformer!r}")
    result.animations = dict(rig.animations)
    result.source_info = {"path": str(rig.path), "kind": deformer}
    return result


def load_gltf(
    path: str | Path,
    deformer: str = "lbs",
    *,
    mesh: str | None = None,
    fps: float | None = 30.0,
    dtype: torch.dtype = torch.float32,
    **deformer_kwargs: Any,
) -> Deformer:
    """Read a skinned glTF asset and build its source rig: :func:`read_gltf` + :func:`make_deformer`.

    Args:
        path: ``.glb`` / ``.gltf`` file.
        deformer: ``"lbs"``, ``"dqs"`` or ``"delta_mush"``.
        mesh, fps, dtype: see :func:`read_gltf`.
        **deformer_kwargs: options of the deformer.

    Returns:
        A :class:`~torchrig.deformers.Deformer` deforming ``(Q, J, 4)`` rotations to ``(Q, V, 3)``
        vertices in the mesh node's space, with the file's clips in ``animations``.
    """
    return make_deformer(read_gltf(path, mesh=mesh, fps=fps, dtype=dtype), deformer, **deformer_kwargs)
