"""Write the converted rig as a glTF 2.0 binary (``rig.glb``) that real consumers accept.

Layout of the file (docs/design.md section 4):

- nodes ``0 .. J-1``: the skeleton joints (original order and names, rest TRS);
- nodes ``J .. J+H-1``: the helper bones, each a child of its parent joint with its rest TRS;
- node ``J+H``: the skeleton root, carrying ``skeleton.root_transform``, parent of every root
  joint (``skin.skeleton`` points at it, so all skin joints share one common root);
- nodes ``J+H+1 .. J+H+M``: the skinned mesh nodes, one per source mesh (:class:`~torchrig.contract.MeshPart`,
  in order, names kept, one primitive per source primitive), scene roots (never under a joint), all with
  the one skin; the first carries ``rig.mesh_transform``, the others their source node's global
  transform. glTF skins a vertex to the world as ``G_b @ IBM_b @ v`` whatever its mesh node, so every
  mesh stores its bind vertices as the rig has them (the rig's vertex list, split at the parts).

One skin holds the ``B = J + H`` bones in that order; inverse bind matrices are
``rig.inverse_bind`` then ``rig.helper_inverse_bind()``. Skinning is glTF's
``inv(mesh global) @ G_b @ IBM_b`` (docs/design.md section 3), so the file reproduces
:meth:`torchrig.rig.ConvertedRig.deform` when the helper nodes get the controller's TRS.

Consumer rules enforced here (each is tested on the written bytes): IBM last rows exactly
``0 0 0 1`` in a bufferView without ``byteStride``/``target``; weights non-negative, sorted
largest first, summing to one in float32, padding slots ``(joint 0, weight 0)``; joint indices
``UNSIGNED_BYTE``/``UNSIGNED_SHORT``; ``POSITION`` min/max equal to the stored float32 values;
every bufferView 4-byte aligned; ``K > 4`` writes ``JOINTS_1/WEIGHTS_1`` with a warning.
"""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path

import numpy as np
import pygltflib
import torch
from torch import Tensor

import torchrig
from torchrig.contract import EXTRAS_KEY, ROOT_NODE_NAME, SKIN_EXTRAS_KEYS, MeshPart, check_mesh_parts, node_layout
from torchrig.errors import InputError
from torchrig.gltf.components import ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER
from torchrig.gltf.writer import BufferBuilder, glb_bytes
from torchrig.helper_bones import helper_inverse_bind
from torchrig.rig import ConvertedRig
from torchrig.rig_glb import read_rig_glb
from torchrig.rotations import matrix_to_trs, trs_to_matrix

__all__ = ["write_rig_glb", "read_rig_glb", "gltf_skin_weights", "influence_warning", "ROOT_NODE_NAME"]

log = logging.getLogger(__name__)

_ANIM_KEYS = ("rotations", "helper_translation", "helper_rotation", "helper_scale")


def influence_warning(max_influences: int) -> str | None:
    """The note for ``rig.json`` and the log when ``K > 4`` (``None`` otherwise)."""
    if max_influences <= 4:
        return None
    return (
        f"max_influences={max_influences} > 4: rig.glb carries JOINTS_1/WEIGHTS_1; engines that read only "
        "JOINTS_0/WEIGHTS_0 (three.js and many others) renormalise the first four influences and render it wrong"
    )


def _np64(t: Tensor) -> np.ndarray:
    return t.detach().cpu().to(torch.float64).numpy()


def gltf_skin_weights(indices: Tensor | np.ndarray, values: Tensor | np.ndarray, num_bones: int):
    """Sparse weights as glTF stores them: ``(V, 4n)`` joint indices and float32 weights, ``4n >= K``.

    Per vertex: duplicate bone indices are merged, slots sorted by weight (largest first, so
    ``JOINTS_0`` holds the four strongest), weights normalised in float64, cast to float32 and
    the largest one adjusted so the float32 sum is 1 to rounding; empty slots are ``(0, 0.0)``.

    Args:
        indices: ``(V, K)`` bone indices in ``[0, num_bones)``.
        values: ``(V, K)`` non-negative weights (any positive row sum).
        num_bones: ``B``.

    Returns:
        ``(joints (V, 4n) uint8 | uint16, weights (V, 4n) float32)``.
    """
    idx = np.asarray(indices.detach().cpu() if isinstance(indices, Tensor) else indices).astype(np.int64)
    w = np.asarray(values.detach().cpu().double() if isinstance(values, Tensor) else values, dtype=np.float64)
    if idx.ndim != 2 or idx.shape != w.shape:
        raise InputError(f"skin weights: expected indices and weights of one shape (V, K), got {idx.shape}, {w.shape}")
    V, K = idx.shape
    if V and (idx.min() < 0 or idx.max() >= num_bones):
        raise InputError(f"skin weights: bone indices must lie in [0, {num_bones}), got [{idx.min()}, {idx.max()}]")
    if num_bones > 65536:
        raise InputError(f"rig.glb: glTF joint indices are at most UNSIGNED_SHORT; {num_bones} bones do not fit")
    if not np.isfinite(w).all():
        raise InputError("skin weights: non-finite values")
    if V and w.min() < -1e-6:
        v = int(np.argmin(w.min(1)))
        raise InputError(f"skin weights: negative weight {w.min():.3g} at vertex {v} (glTF requires weights >= 0)")
    w = np.clip(w, 0.0, None)
    # merge duplicates into their first occurrence
    for k in range(1, K):
        done = np.zeros(V, dtype=bool)
        for first in range(k):
            same = (idx[:, first] == idx[:, k]) & ~done
            w[same, first] += w[same, k]
            w[same, k] = 0.0
            done |= same
    s = w.sum(1)
    if V and s.min() <= 0:
        bad = np.nonzero(s <= 0)[0]
        raise InputError(f"skin weights: {bad.size} vertices have no positive weight (first: vertex {bad[0]})")
    order = np.argsort(-w, axis=1, kind="stable")
    w = np.take_along_axis(w, order, 1) / s[:, None]
    idx = np.take_along_axis(idx, order, 1)
    slots = 4 * max(1, math.ceil(K / 4))
    w = np.concatenate([w, np.zeros((V, slots - K))], 1)
    idx = np.concatenate([idx, np.zeros((V, slots - K), dtype=np.int64)], 1)
    w32 = w.astype(np.float32)
    # slot 0 holds the largest weight: set it to 1 - (sum of the others), computed in float64
    w32[:, 0] = (1.0 - w32[:, 1:].astype(np.float64).sum(1)).astype(np.float32)
    err = np.abs(w32.astype(np.float64).sum(1) - 1.0)
    if V and err.max() > 1e-6:  # cannot happen for finite non-negative input; guards the rule itself
        raise AssertionError(f"skin weights: float32 sum off by {err.max():.3g} after normalisation")
    idx[w32 == 0] = 0
    return idx.astype(np.uint8 if num_bones <= 256 else np.uint16), w32


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals ``(V, 3)`` float32 (``+z`` where undefined)."""
    n = np.zeros_like(v)
    if len(f):
        fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        for c in range(3):
            np.add.at(n, f[:, c], fn)
    norm = np.linalg.norm(n, axis=1)
    n = np.where(norm[:, None] > 1e-12, n / np.maximum(norm, 1e-300)[:, None], np.array([0.0, 0.0, 1.0]))
    return n.astype(np.float32)


def _unit_quats(q: np.ndarray, what: str) -> np.ndarray:
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.isfinite(q).all() or (n < 1e-6).any():
        raise InputError(f"{what}: quaternions must be finite and non-zero")
    return q / n


def _set_transform(node: pygltflib.Node, m: np.ndarray, what: str) -> None:
    """Give ``node`` the transform ``m (4, 4)``: nothing if identity, TRS if exact, else a matrix."""
    if np.allclose(m, np.eye(4), atol=1e-12):
        return
    t, q, s = (x.numpy() for x in matrix_to_trs(torch.from_numpy(m)))
    back = trs_to_matrix(torch.from_numpy(t), torch.from_numpy(q), torch.from_numpy(s)).numpy()
    if np.allclose(back, m, rtol=1e-9, atol=1e-9 * max(1.0, np.abs(m).max())):
        node.translation, node.rotation, node.scale = t.tolist(), _unit_quats(q, what).tolist(), s.tolist()
    else:
        log.warning("%s is not a T*R*S transform (shear or projective part): written as a matrix", what)
        node.matrix = m.T.reshape(-1).tolist()  # glTF matrices are column-major


def _check_animation(name: str, clip: dict, J: int, H: int) -> dict[str, np.ndarray]:
    if "times" not in clip or "rotations" not in clip:
        raise InputError(f"animations[{name!r}]: needs keys 'times' and 'rotations', got {sorted(clip)}")
    times = np.asarray(clip["times"].detach().cpu() if isinstance(clip["times"], Tensor) else clip["times"])
    times = times.astype(np.float64)
    T = times.shape[0] if times.ndim == 1 else -1
    if times.ndim != 1 or T < 1 or not np.isfinite(times).all():
        raise InputError(f"animations[{name!r}].times: expected finite shape (T,), T >= 1, got {times.shape}")
    if (times < 0).any() or (np.diff(times.astype(np.float32)) <= 0).any():
        raise InputError(f"animations[{name!r}].times: must be >= 0 and strictly increasing (in float32)")
    out = {"times": times}
    shapes = {"rotations": (T, J, 4), "helper_translation": (T, H, 3), "helper_rotation": (T, H, 4),
              "helper_scale": (T, H, 3)}  # fmt: skip
    for key in _ANIM_KEYS:
        if key not in clip:
            if key != "rotations" and H == 0:
                continue
            raise InputError(f"animations[{name!r}]: missing {key!r} (shape {shapes[key]})")
        a = clip[key]
        a = _np64(a) if isinstance(a, Tensor) else np.asarray(a, dtype=np.float64)
        if a.shape != shapes[key]:
            raise InputError(f"animations[{name!r}].{key}: expected shape {shapes[key]}, got {a.shape}")
        if not np.isfinite(a).all():
            raise InputError(f"animations[{name!r}].{key}: non-finite values")
        if key in ("rotations", "helper_rotation"):
            a = _unit_quats(a, f"animations[{name!r}].{key}")
            # keep consecutive keys in one hemisphere so LINEAR (slerp) takes the short way everywhere
            for t in range(1, T):
                a[t] = np.where((a[t] * a[t - 1]).sum(-1, keepdims=True) < 0, -a[t], a[t])
        out[key] = a
    return out


def _animations(b: BufferBuilder, animations: dict[str, dict], J: int, H: int) -> list[pygltflib.Animation]:
    result = []
    for name, clip in animations.items():
        c = _check_animation(name, clip, J, H)
        times = b.accessor(c["times"].astype(np.float32), "SCALAR", minmax=True)
        anim = pygltflib.Animation(name=str(name), channels=[], samplers=[])
        tracks = [("rotations", "rotation", 0)]
        tracks += [(f"helper_{p}", p, J) for p in ("translation", "rotation", "scale")]
        for key, path, first in tracks:
            if key not in c:
                continue
            values = c[key].astype(np.float32)
            for i in range(values.shape[1]):
                out = b.accessor(np.ascontiguousarray(values[:, i]), "VEC4" if path == "rotation" else "VEC3")
                anim.samplers.append(pygltflib.AnimationSampler(input=times, output=out, interpolation="LINEAR"))
                target = pygltflib.AnimationChannelTarget(node=first + i, path=path)
                anim.channels.append(pygltflib.AnimationChannel(sampler=len(anim.samplers) - 1, target=target))
        result.append(anim)
    return result


def _nodes(rig: ConvertedRig, parts: list[MeshPart]) -> tuple[list[pygltflib.Node], int, list[int]]:
    """Joint nodes ``0..J-1``, helper nodes ``J..J+H-1`` (children of their parent joints), the
    skeleton root ``J+H`` (root_transform, parent of the root joints) and the mesh nodes ``J+H+1..``."""
    sk = rig.skeleton
    J, H = sk.num_joints, rig.num_helpers
    names = list(sk.names) + list(rig.helper_names)
    t = np.concatenate([_np64(sk.rest_translations), _np64(rig.helper_rest_translation)])
    q = _unit_quats(np.concatenate([_np64(sk.rest_rotations), _np64(rig.helper_rest_rotation)]), "rest rotations")
    s = np.concatenate([_np64(sk.rest_scales), _np64(rig.helper_rest_scale)])
    nodes = [
        pygltflib.Node(name=names[b], translation=t[b].tolist(), rotation=q[b].tolist(), scale=s[b].tolist())
        for b in range(J + H)
    ]
    parents = sk.parents.tolist()
    for j, p in enumerate(parents):
        if p >= 0:
            nodes[p].children.append(j)
    for h, p in enumerate(rig.helper_parents.tolist()):
        nodes[p].children.append(J + h)
    root_name = ROOT_NODE_NAME
    taken = set(names) | {p.name for p in parts}
    while root_name in taken:
        root_name += "_"
    root = pygltflib.Node(name=root_name, children=[j for j, p in enumerate(parents) if p < 0])
    _set_transform(root, _np64(sk.root_transform), "skeleton.root_transform")
    # glTF ignores a skinned mesh node's own transform when skinning (validator warning
    # NODE_SKINNED_MESH_LOCAL_TRANSFORMS); it is written so that inv(G_mesh) in the skinning
    # formula (docs/design.md section 3) maps the posed mesh back to the rig's mesh space.
    mesh_nodes = []
    for k, part in enumerate(parts):
        node = pygltflib.Node(name=part.name, mesh=k, skin=0)
        m = _np64(rig.mesh_transform) if k == 0 or part.transform is None else np.asarray(part.transform, np.float64)
        _set_transform(node, m, f"the transform of mesh {part.name!r}")
        mesh_nodes.append(node)
    layout = node_layout(J, H, len(parts))
    return [*nodes, root, *mesh_nodes], int(layout["root"]), list(layout["meshes"])


def _primitives(
    b: BufferBuilder, rig: ConvertedRig, part: MeshPart, skin_weights: tuple[np.ndarray, np.ndarray], normals: bool
) -> list[pygltflib.Primitive]:
    """One primitive per primitive of ``part``: POSITION (min/max of the stored float32), NORMAL,
    JOINTS_n/WEIGHTS_n and indices (relative to the primitive's vertices)."""
    pos_all = _np64(rig.bind_vertices).astype(np.float32)
    faces_all = rig.faces.detach().cpu().numpy().astype(np.int64)
    joints_all, weights_all = skin_weights
    out = []
    v0, f0 = part.vertex_offset, part.face_offset
    for nv, nf in part.primitives or [(part.vertex_count, part.face_count)]:
        pos = pos_all[v0 : v0 + nv]
        faces = faces_all[f0 : f0 + nf] - v0
        if faces.size and (faces.min() < 0 or faces.max() >= nv):
            raise InputError(
                f"rig.glb: mesh {part.name!r}: a face of its primitive (vertices {v0}..{v0 + nv - 1}) uses a vertex "
                "outside it"
            )
        attributes = {"POSITION": b.accessor(pos, "VEC3", ARRAY_BUFFER, minmax=True)}
        if normals:
            attributes["NORMAL"] = b.accessor(_vertex_normals(pos.astype(np.float64), faces), "VEC3", ARRAY_BUFFER)
        joints, weights = joints_all[v0 : v0 + nv], weights_all[v0 : v0 + nv]
        for n in range(joints.shape[1] // 4):
            attributes[f"JOINTS_{n}"] = b.accessor(
                np.ascontiguousarray(joints[:, 4 * n : 4 * n + 4]), "VEC4", ARRAY_BUFFER
            )
            attributes[f"WEIGHTS_{n}"] = b.accessor(np.ascontiguousarray(weights[:, 4 * n : 4 * n + 4]), "VEC4",
                                                    ARRAY_BUFFER)  # fmt: skip
        primitive = pygltflib.Primitive(attributes=pygltflib.Attributes(**attributes), mode=4 if len(faces) else 0)
        if len(faces):
            itype = np.uint16 if nv <= 65535 else np.uint32  # 65535 is USHORT's primitive restart value
            primitive.indices = b.accessor(faces.reshape(-1).astype(itype), "SCALAR", ELEMENT_ARRAY_BUFFER)
        out.append(primitive)
        v0, f0 = v0 + nv, f0 + nf
    return out


def _skin(b: BufferBuilder, rig: ConvertedRig, root_index: int) -> pygltflib.Skin:
    """The skin over the ``B`` bones; IBMs in float32 with the last row forced to exactly ``0 0 0 1``,
    in a bufferView without ``byteStride``/``target``."""
    J, H, B = rig.skeleton.num_joints, rig.num_helpers, rig.num_bones
    ibm = _np64(rig.inverse_bind)
    if H:
        rest = trs_to_matrix(
            *(x.detach().cpu().double() for x in (rig.helper_rest_translation, rig.helper_rest_rotation,
                                                  rig.helper_rest_scale))
        )  # fmt: skip
        hibm = helper_inverse_bind(torch.from_numpy(ibm), rig.helper_parents.cpu(), rest).numpy()
        ibm = np.concatenate([ibm, hibm], 0)
    if not np.isfinite(ibm).all() or np.abs(ibm[:, 3] - [0, 0, 0, 1]).max() > 1e-6:
        raise InputError("rig.inverse_bind: inverse bind matrices must be finite affine transforms (last row 0 0 0 1)")
    ibm32 = ibm.astype(np.float32)
    ibm32[:, 3, :] = np.array([0, 0, 0, 1], dtype=np.float32)
    acc = b.accessor(np.ascontiguousarray(ibm32.transpose(0, 2, 1)).reshape(B, 16), "MAT4")  # column-major
    return pygltflib.Skin(
        name="skin",
        inverseBindMatrices=acc,
        skeleton=root_index,
        joints=list(range(B)),
        extras={EXTRAS_KEY: dict(zip(SKIN_EXTRAS_KEYS, (J, H, rig.max_influences), strict=True))},
    )


def write_rig_glb(
    path: str | os.PathLike,
    rig: ConvertedRig,
    animations: dict[str, dict] | None = None,
    *,
    normals: bool = True,
    mesh_name: str = "mesh",
    meshes: list[MeshPart] | None = None,
) -> list[str]:
    """Write ``rig`` as ``rig.glb`` (atomically: a temporary name, then a rename).

    Args:
        path: output ``.glb`` path.
        rig: the converted rig (``J`` joints, ``H`` helpers, ``(V, K)`` sparse weights).
        animations: optional clips ``{name: {"times": (T,), "rotations": (T, J, 4),
            "helper_translation": (T, H, 3), "helper_rotation": (T, H, 4), "helper_scale": (T, H, 3)}}``
            baked as LINEAR channels (rotation on joints, T/R/S on helpers; helper keys may be
            omitted only when ``H == 0``).
        normals: also write area-weighted vertex ``NORMAL``\\ s of the bind mesh.
        mesh_name: name of the mesh and of its node (without ``meshes``).
        meshes: the source's meshes, ranges of the rig's vertices and faces (default: one mesh
            ``mesh_name``); each becomes a mesh node with its primitives, all on the one skin.

    Returns:
        The warnings issued (also logged), e.g. the ``K > 4`` note, for ``rig.json``.
    """
    path = Path(path)
    J, H = rig.skeleton.num_joints, rig.num_helpers
    warnings: list[str] = []
    note = influence_warning(rig.max_influences)
    if note:
        log.warning("%s: %s", path.name, note)
        warnings.append(note)

    V, F = rig.bind_vertices.shape[0], rig.faces.shape[0]
    parts = list(meshes) if meshes else [MeshPart(mesh_name, mesh_name, 0, V, 0, F, [(V, F)])]
    check_mesh_parts(parts, V, F)
    b = BufferBuilder()
    nodes, root_index, mesh_indices = _nodes(rig, parts)
    skin_weights = gltf_skin_weights(rig.weight_indices, rig.weight_values, rig.num_bones)
    gltf_meshes = [pygltflib.Mesh(name=p.mesh_name, primitives=_primitives(b, rig, p, skin_weights, normals))
                   for p in parts]  # fmt: skip
    skin = _skin(b, rig, root_index)
    anims = _animations(b, animations, J, H) if animations else []
    gltf = pygltflib.GLTF2(
        asset=pygltflib.Asset(version="2.0", generator=f"torchrig {torchrig.__version__}"),
        scene=0,
        scenes=[pygltflib.Scene(name="scene", nodes=[root_index, *mesh_indices])],
        nodes=nodes,
        meshes=gltf_meshes,
        skins=[skin],
        accessors=b.accessors,
        bufferViews=b.views,
        buffers=[b.buffer()],
        animations=anims,
    )
    data = glb_bytes(gltf.gltf_to_json(separators=(",", ":"), indent=None).encode("utf-8"), bytes(b.blob))
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return warnings
