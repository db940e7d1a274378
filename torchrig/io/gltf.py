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
  so deformed vertices live in the (first) mesh node's space. The bind pose need not be the rest pose:
  the rest mesh is the skinning of the nodes' rest TRS, and the mesh is **re-bound at the rest pose**
  (:mod:`torchrig.io._gltf_rebind`): ``bind_vertices`` = the rest mesh as a viewer renders it,
  ``inverse_bind`` = ``inv(rest joint global) @ mesh global``, so every stage (source rig, fit, baselines,
  export) starts from the rest mesh whatever frame ``POSITION`` is stored in and whatever scaled or rotated
  node sits above the skeleton and the mesh. The mesh as stored stays in :attr:`GltfSource.stored_mesh`;
  a bind pose that differs from the rest joint by joint (not by one frame per vertex) is warned about with
  the largest difference it can make away from rest.
- **Meshes** (:mod:`torchrig.io._gltf_skins`): every skinned mesh node (file order), or those named by
  ``mesh`` (one name or a list), is read into one vertex list: a character of several meshes on one
  skeleton converts as one mesh, its ranges kept in :attr:`GltfSource.meshes`. The skeleton is the skin
  with the most joints; every other skin must list the same joint nodes (any order) or a subset of them,
  else the meshes are on different skeletons and refused, naming the meshes and the skins. A mesh of
  another skin is mapped into the reference skin's bind space (``IBM_own = IBM_ref @ D``, one ``D`` for
  the joints it uses; a skin binding them in another pose is refused). Vertices are expressed in the
  first mesh node's space (``mesh_transform``): glTF skins a vertex to the world as ``G_j @ IBM_j @ v``
  whatever the mesh node, so each mesh's deformation is exact in that common space.
- **Primitives**: all primitives of a mesh concatenated (face indices offset); TRIANGLES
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

import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from torchrig.contract import MeshPart
from torchrig.deformers.base import Deformer
from torchrig.deformers.delta_mush import DeltaMushDeformer
from torchrig.deformers.skinned import DQSDeformer, LBSDeformer
from torchrig.errors import InputError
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
from torchrig.io._gltf_rebind import Rebind, rebind_at_rest
from torchrig.io._gltf_skins import (
    bind_offset,
    check_ibm,
    part_names,
    read_ibm,
    reference_skin,
    select_mesh_nodes,
    skin_joints,
)
from torchrig.rotations import quat_normalize
from torchrig.skeleton import Skeleton
from torchrig.skinned_mesh import MeshFields, SkinnedMesh, SkinnedMeshError

__all__ = ["GltfError", "GltfSource", "read_gltf", "load_gltf", "make_deformer", "DEFORMER_KINDS"]

#: deformer kinds :func:`load_gltf` builds
DEFORMER_KINDS = ("lbs", "dqs", "delta_mush")
#: required extensions that do not change geometry, skins or animations
_HARMLESS_EXTENSION_PREFIXES = ("KHR_materials_", "KHR_texture_", "EXT_texture_", "KHR_lights_")
#: a rest spread (:mod:`torchrig.io._gltf_rebind`) above this fraction of the bbox diagonal is warned about
SPREAD_WARNING = 1e-3


@dataclass
class GltfSource(MeshFields):
    """A source asset as read from a skinned glTF file (tensors in the requested dtype).

    Attributes:
        path: the file.
        mesh: the :class:`~torchrig.skinned_mesh.SkinnedMesh` read (skeleton, bind mesh, binding, weights), what
            :func:`make_deformer` hands the deformer whole; its fields are also readable here, read-only:
        skeleton: the skin joints (see the module docstring for names, parents, order).
        bind_vertices: ``(V, 3)`` vertex positions as stored (bind pose, mesh-node space).
        faces: ``(F, 3)`` long triangle indices.
        inverse_bind: ``(J, 4, 4)`` inverse bind matrices (identity if the skin has none), skeleton order.
        mesh_transform: ``(4, 4)`` rest global transform of the skinned mesh node.
        weight_indices: ``(V, K)`` long joint indices (skeleton order), ``K = 4 * number of sets``.
        weight_values: ``(V, K)`` weights, non-negative, summing to 1 per vertex.
        animations: clip name -> ``(T, J, 4)`` local joint rotations (xyzw).
        clip_times: clip name -> ``(T,)`` sample times in seconds.
        mesh_node_name: name of the (first) skinned mesh node (``node_<i>`` if unnamed).
        joint_node_indices: ``J`` node index of each skeleton joint.
        skin_joint_order: ``J`` skin index of each skeleton joint (identity unless the skin's
            order was not topological).
        meshes: the skinned mesh nodes read, in file order, with their ranges of ``bind_vertices`` and
            ``faces`` (:class:`~torchrig.contract.MeshPart`).
        stored_mesh: the skinned mesh as the file stores it (``POSITION`` in the bind space, the skin's inverse
            bind matrices); ``mesh`` is it re-bound at the rest pose (the same object when bind = rest).
        rebind: what re-binding found (:class:`~torchrig.io._gltf_rebind.Rebind`: whether the binding changed,
            how far the stored bind mesh is from the rest mesh, the rest spread).
    """

    path: Path
    mesh: SkinnedMesh
    animations: dict[str, Tensor]
    clip_times: dict[str, Tensor]
    mesh_node_name: str
    joint_node_indices: list[int]
    skin_joint_order: list[int]
    meshes: list[MeshPart] = field(default_factory=list)
    stored_mesh: SkinnedMesh | None = None
    rebind: Rebind | None = None

    # --- the skinned mesh's fields, read-only (and those of MeshFields)
    @property
    def weight_indices(self) -> Tensor:
        return self.mesh.weight_indices

    @property
    def weight_values(self) -> Tensor:
        return self.mesh.weight_values

    def to_deformer(self, deformer: str = "lbs", **deformer_kwargs: Any) -> Deformer:
        """The source rig of this asset; see :func:`make_deformer`."""
        return make_deformer(self, deformer, **deformer_kwargs)


# --- the reader --------------------------------------------------------------------------------------
def _check_extensions(f: GltfFile) -> None:
    for ext in get(f.doc, "extensionsRequired", []):
        if ext != QUANTIZATION and not ext.startswith(_HARMLESS_EXTENSION_PREFIXES):
            raise f.error(f"required extension {ext!r} is not supported")


def read_gltf(
    path: str | Path,
    mesh: str | list[str] | None = None,
    fps: float | None = 30.0,
    dtype: torch.dtype = torch.float32,
) -> GltfSource:
    """Read a skinned glTF asset into a :class:`GltfSource` (see the module docstring for the rules).

    Args:
        path: ``.glb`` or ``.gltf`` file.
        mesh: the skinned mesh node(s) to read, by node name or mesh name: one name, a list of names, or
            None for every skinned mesh node (they must share one skeleton).
        fps: animation sampling rate (end time included), or None to sample at the keyframe times.
        dtype: floating dtype of the returned tensors (decoding is float64 throughout).

    Raises:
        GltfError: malformed or unsupported input (the message names the file and the problem), or meshes
            on different skeletons (named, with their skins).
    """
    f = GltfFile(path)
    _check_extensions(f)
    h = Hierarchy(f)
    nodes = f.doc.nodes
    mesh_nodes = select_mesh_nodes(f, mesh)
    skin_index = reference_skin(f, mesh_nodes)
    skin_joints_ = skin_joints(f, skin_index)
    J = len(skin_joints_)
    skin_parents, above = skeleton_parents(f, h, skin_joints_)
    order = topological_order(skin_parents)  # skeleton joint j = skin joint order[j]
    to_skel = np.empty(J, dtype=np.int64)
    to_skel[order] = np.arange(J)
    parents = [-1 if skin_parents[k] < 0 else int(to_skel[skin_parents[k]]) for k in order]
    joint_nodes = [skin_joints_[k] for k in order]
    skin_names = joint_names(f, skin_joints_)
    names = [skin_names[k] for k in order]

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
    if (np.abs(rest_s) < 1e-12).any():
        j = int(np.nonzero((np.abs(rest_s) < 1e-12).any(1))[0][0])
        raise f.error(f"joint {names[j]!r} (node {joint_nodes[j]}): zero scale {rest_s[j].tolist()} (a joint's "
                      "rest transform must be invertible)")  # fmt: skip

    ibm = read_ibm(f, skin_index, J)[order]
    check_ibm(f, skin_index, ibm, [f"[{order[j]}] of joint {names[j]!r} (node {joint_nodes[j]})" for j in range(J)])
    skel_of_node = {n: j for j, n in enumerate(joint_nodes)}
    parts, pos, fcs, wjs, wvs = [], [], [], [], []
    v0 = f0 = 0
    for mesh_node, part_name in zip(mesh_nodes, part_names(f, mesh_nodes), strict=True):
        what = f"skinned mesh node {part_name!r}"
        glob = h.globl(mesh_node)
        if abs(np.linalg.det(glob[:3, :3])) < 1e-12:
            raise f.error(f"the {what} has a singular global transform")
        s = nodes[mesh_node].skin
        own_joints = skin_joints(f, s)
        positions, faces, wj, wv, counts = read_primitives(f, nodes[mesh_node].mesh)
        wj, wv = check_weights(f, wj, wv, len(own_joints), what)
        to_ref = np.array([skel_of_node[n] for n in own_joints], dtype=np.int64)
        if s != skin_index:  # another skin on the same joints: its bind space mapped to the reference's
            own = read_ibm(f, s, len(own_joints))
            check_ibm(f, s, own, [f"[{k}] of joint node {n}" for k, n in enumerate(own_joints)])
            used = np.unique(wj[wv > 0])
            d = bind_offset(f, what, ibm[to_ref[used]], own[used], [names[to_ref[k]] for k in used])
            positions = positions @ d[:3, :3].T + d[:3, 3]
        mesh_index = nodes[mesh_node].mesh
        mesh_label = get((f.doc.meshes or [])[mesh_index], "name") or f"mesh_{mesh_index}"
        parts.append(
            MeshPart(
                part_name, mesh_label, v0, positions.shape[0], f0, faces.shape[0], counts, glob.tolist(), mesh_node
            )
        )
        pos.append(positions)
        fcs.append(faces + v0)
        wjs.append(to_ref[wj])
        wvs.append(wv)
        v0, f0 = v0 + positions.shape[0], f0 + faces.shape[0]
    K = max(w.shape[1] for w in wjs)
    wj = np.concatenate([np.pad(w, ((0, 0), (0, K - w.shape[1]))) for w in wjs])
    wv = np.concatenate([np.pad(w, ((0, 0), (0, K - w.shape[1]))) for w in wvs])
    mesh_global = h.globl(mesh_nodes[0])  # the common space: the first mesh node's

    poses, times = read_clips(f, joint_nodes, names, rest_q, rest_t, rest_s, set(mesh_nodes), fps)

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
    positions = np.concatenate(pos)
    if not np.isfinite(positions).all():
        raise f.error("SkinnedMesh.bind_vertices: contains non-finite values")
    rest_globals = np.stack([h.globl(n) for n in joint_nodes])
    singular = np.nonzero(~(np.abs(np.linalg.det(rest_globals[:, :3, :3])) > 1e-30))[0]
    if singular.size:
        j = int(singular[0])
        raise f.error(f"joint {names[j]!r} (node {joint_nodes[j]}) has a singular rest global transform (a zero scale)")
    rebind = rebind_at_rest(positions, wj, wv, ibm, rest_globals, mesh_global)
    if rebind.spread_max > SPREAD_WARNING * max(rebind.diagonal, 1e-30):
        warnings.warn(
            f"{f.path}: the skin binds joints in another pose than their rest, joint by joint (not in one frame per "
            f"vertex): torchrig converts the mesh re-bound at the rest pose, which equals the asset at rest and "
            f"differs from the asset's own skinning away from rest by up to "
            f"{100.0 * rebind.spread_max / rebind.diagonal:.3g} % of the bbox diagonal",
            stacklevel=2,
        )

    def skinned_mesh(vertices: np.ndarray, inverse_bind: np.ndarray) -> SkinnedMesh:
        try:
            return SkinnedMesh(
                skeleton=skeleton,
                bind_vertices=tens(vertices),
                faces=torch.as_tensor(np.concatenate(fcs), dtype=torch.long),
                inverse_bind=tens(inverse_bind),
                mesh_transform=tens(mesh_global),
                weight_indices=torch.as_tensor(wj, dtype=torch.long),
                weight_values=tens(wv),
            )
        except SkinnedMeshError as e:
            raise f.error(str(e)) from None

    stored = skinned_mesh(positions, ibm)
    skinned = skinned_mesh(rebind.bind_vertices, rebind.inverse_bind) if rebind.rebound else stored
    return GltfSource(
        path=Path(path),
        mesh=skinned,
        animations={k: quat_normalize(tens(v)) for k, v in poses.items()},
        clip_times={k: tens(v) for k, v in times.items()},
        mesh_node_name=parts[0].name,
        joint_node_indices=joint_nodes,
        skin_joint_order=[int(k) for k in order],
        meshes=parts,
        stored_mesh=stored,
        rebind=rebind,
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
    mesh = rig.mesh
    name = f"{rig.path.stem}_{deformer}"
    if deformer in ("lbs", "dqs"):
        if deformer_kwargs:
            raise InputError(f"deformer {deformer!r} takes no options, got {sorted(deformer_kwargs)}")
        cls = LBSDeformer if deformer == "lbs" else DQSDeformer
        result: Deformer = cls(mesh, name=name)
    elif deformer == "delta_mush":
        result = DeltaMushDeformer(mesh, name=name, **deformer_kwargs)
    else:
        raise InputError(f"deformer: expected one of {DEFORMER_KINDS}, got {deformer!r}")
    result.animations = dict(rig.animations)
    result.meshes = list(rig.meshes)  # the mesh parts, for the export (one mesh node each) and per-mesh metrics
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
