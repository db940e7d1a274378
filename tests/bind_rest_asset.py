"""A bind ≠ rest glTF built in code from ``CesiumMan.glb`` (CC BY 4.0, © 2017 Cesium): the layout a Mixamo,
Blender or Maya export has, with what a viewer renders at rest unchanged.

:func:`bind_not_rest` writes a copy of the asset where

- the skeleton and the mesh hang below a new scene root ``Character`` with scale ``SCALE`` and a −90° rotation
  about x (the usual centimetre / Z-up armature object);
- ``POSITION`` is moved into another frame (scaled by ``1 / FRAME_SCALE``, rotated, shifted) and the inverse bind
  matrices changed to match;
- the joints ``OFF_REST`` are bound in another pose than their rest (their bind rotations differ from the nodes'
  rest rotations by up to 35°), ``POSITION`` compensating vertex by vertex,

so that skinning the nodes' rest pose (``sum_k w_k G_k IBM_k p``) gives the original rest mesh, only moved by the
new root: the rest skinning matrices ``inv(W_mesh) G_k IBM_k`` rotate by different angles per joint and scale by
``FRAME_SCALE``. Joint nodes, names, order, animations, weights, faces and the vertex order are the original's.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pygltflib
import torch

from torchrig.io.gltf import read_gltf
from torchrig.rotations import quat_to_matrix, rotvec_to_quat

ROOT = Path(__file__).resolve().parent.parent
CESIUM_MAN = ROOT / "tests" / "assets" / "CesiumMan.glb"
SCALE = 0.0012
FRAME_SCALE = 838.0
#: joints bound in another pose than their rest: (name, axis in the mesh's space, angle in degrees)
OFF_REST = (
    ("Skeleton_arm_joint_L__3_", (0.0, 0.0, 1.0), 35.0),
    ("leg_joint_R_2", (1.0, 0.0, 0.0), -25.0),
    ("Skeleton_neck_joint_1", (0.0, 1.0, 0.0), 20.0),
)


def _rotation(axis, degrees: float) -> np.ndarray:
    a = torch.tensor(axis, dtype=torch.float64)
    return quat_to_matrix(rotvec_to_quat(a / a.norm() * math.radians(degrees))).numpy()


def _append(g: pygltflib.GLTF2, blob: bytearray, array: np.ndarray, kind: str) -> int:
    while len(blob) % 4:
        blob.append(0)
    data = np.ascontiguousarray(array, dtype=np.float32).tobytes()
    g.bufferViews.append(pygltflib.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(data)))
    blob += data
    acc = pygltflib.Accessor(bufferView=len(g.bufferViews) - 1, componentType=5126, count=len(array), type=kind)
    if kind == "VEC3":
        acc.min, acc.max = array.astype(np.float32).min(0).tolist(), array.astype(np.float32).max(0).tolist()
    g.accessors.append(acc)
    return len(g.accessors) - 1


def _append_array(g: pygltflib.GLTF2, blob: bytearray, array: np.ndarray, ctype: int, kind: str) -> int:
    while len(blob) % 4:
        blob.append(0)
    data = np.ascontiguousarray(array).tobytes()
    g.bufferViews.append(pygltflib.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(data)))
    blob += data
    g.accessors.append(pygltflib.Accessor(bufferView=len(g.bufferViews) - 1, componentType=ctype, count=len(array),
                                          type=kind))  # fmt: skip
    return len(g.accessors) - 1


def _second_skin(g: pygltflib.GLTF2, blob: bytearray, positions: np.ndarray, ibm_skin: np.ndarray) -> None:
    """A second mesh node ``Cesium_Man.copy`` (a copy of the mesh) on a second skin listing the same joints in
    reversed order with bind matrices ``IBM_ref @ D``, its ``POSITION`` ``inv(D) p``: Blender's one skin per mesh."""
    D = np.eye(4)
    D[:3, :3] = _rotation((0.0, 1.0, 0.0), 40.0)
    D[:3, 3] = [0.001, -0.002, 0.0005]
    skin = g.skins[0]
    J = len(skin.joints)
    reverse = np.arange(J)[::-1]  # second skin index k = reference skin index J - 1 - k
    own = (ibm_skin.astype(np.float64) @ D)[reverse]
    own[:, 3] = [0.0, 0.0, 0.0, 1.0]
    ibm_acc = _append(g, blob, own.astype(np.float32).transpose(0, 2, 1).reshape(-1, 16), "MAT4")
    g.skins.append(pygltflib.Skin(name="skin.copy", joints=[skin.joints[k] for k in reverse],
                                  inverseBindMatrices=ibm_acc))  # fmt: skip
    (prim,) = g.meshes[0].primitives
    acc = g.accessors[prim.attributes.JOINTS_0]
    view = g.bufferViews[acc.bufferView]
    dt = {5121: np.uint8, 5123: np.uint16}[acc.componentType]
    start = (view.byteOffset or 0) + (acc.byteOffset or 0)
    stride = view.byteStride or 4 * np.dtype(dt).itemsize
    raw = np.frombuffer(bytes(blob), dtype=np.uint8)[start : start + stride * acc.count].reshape(acc.count, stride)
    joints = np.ascontiguousarray(raw[:, : 4 * np.dtype(dt).itemsize]).view(dt).reshape(acc.count, 4)
    copy_pos = positions @ np.linalg.inv(D)[:3, :3].T + np.linalg.inv(D)[:3, 3]
    attrs = pygltflib.Attributes(**{k: v for k, v in vars(prim.attributes).items() if v is not None})
    attrs.POSITION = _append(g, blob, copy_pos, "VEC3")
    attrs.JOINTS_0 = _append_array(g, blob, (J - 1 - joints.astype(np.int64)).astype(np.uint16), 5123, "VEC4")
    new = pygltflib.Primitive(attributes=attrs, indices=prim.indices, material=prim.material, mode=prim.mode)
    g.meshes.append(pygltflib.Mesh(name="Cesium_Man.copy", primitives=[new]))
    g.nodes.append(pygltflib.Node(name="Cesium_Man.copy", mesh=len(g.meshes) - 1, skin=len(g.skins) - 1))
    g.scenes[0].nodes.append(len(g.nodes) - 1)


def bind_not_rest(out: Path, source: Path = CESIUM_MAN, second_skin: bool = False) -> Path:
    """Write the bind ≠ rest copy of ``source`` (module docstring) to ``out``; returns ``out``.

    With ``second_skin``, also a second mesh node (a copy of the mesh, a scene root with no transform) on a second
    skin of the same joints in reversed order, bound ``IBM_ref @ D`` with ``POSITION`` ``inv(D) p``: it renders
    where the first mesh does."""
    src = read_gltf(source, dtype=torch.float64, fps=None)
    assert not src.rebind.rebound, "the original must have its bind pose at its rest pose"
    sk = src.skeleton
    rest = src.mesh.bind_vertices.numpy()  # (V, 3): the rest mesh, mesh node space
    G = sk.rest_globals().numpy()  # (J, 4, 4) world
    W = src.mesh_transform.numpy()
    P = np.eye(4)
    P[:3, :3] = SCALE * _rotation((1.0, 0.0, 0.0), -90.0)
    # rest skinning matrices N_k (mesh space): one frame F for all joints, a rotation E_k about the joint for a few
    F = np.eye(4)
    F[:3, :3] = FRAME_SCALE * _rotation((1.0, 2.0, 3.0), 70.0)
    F[:3, 3] = [0.3, -0.2, 0.5]
    N = np.repeat(F[None], sk.num_joints, 0)
    for name, axis, degrees in OFF_REST:
        j = sk.names.index(name)
        centre = (np.linalg.inv(W) @ G[j])[:3, 3]
        E = np.eye(4)
        E[:3, :3] = _rotation(axis, degrees)
        E[:3, 3] = centre - E[:3, :3] @ centre
        N[j] = E @ F
    # the new scene root P: joint globals P G_k, mesh node global P W; IBM'_k = inv(P G_k) (P W) N_k
    ibm = np.linalg.inv(P @ G) @ (P @ W) @ N
    ibm[:, 3] = [0.0, 0.0, 0.0, 1.0]
    ibm32 = ibm.astype(np.float32)
    # POSITION' = inv(sum_k w_k N'_k) rest, N' what the float32 matrices give, so a viewer renders `rest`
    N32 = np.linalg.inv(P @ W) @ (P @ G) @ ibm32.astype(np.float64)
    idx, w = src.weight_indices.numpy(), src.weight_values.numpy()
    A = (w[..., None, None] * N32[idx]).sum(1)  # (V, 4, 4)
    rest_h = np.concatenate([rest, np.ones((rest.shape[0], 1))], 1)
    positions = np.linalg.solve(A, rest_h[..., None])[..., :3, 0]

    g = pygltflib.GLTF2().load(str(source))
    blob = bytearray(g.binary_blob())
    skin_order = src.skin_joint_order  # skeleton joint j = skin joint skin_order[j]
    ibm_skin = np.empty_like(ibm32)
    ibm_skin[skin_order] = ibm32
    g.skins[0].inverseBindMatrices = _append(g, blob, ibm_skin.transpose(0, 2, 1).reshape(-1, 16), "MAT4")
    (prim,) = g.meshes[0].primitives
    prim.attributes.POSITION = _append(g, blob, positions, "VEC3")
    q = [-math.sin(math.pi / 4), 0.0, 0.0, math.cos(math.pi / 4)]  # -90 degrees about x, xyzw
    g.nodes.append(pygltflib.Node(name="Character", rotation=q, scale=[SCALE] * 3, children=list(g.scenes[0].nodes)))
    g.scenes[0].nodes = [len(g.nodes) - 1]
    if second_skin:
        _second_skin(g, blob, positions, ibm_skin)
    g.buffers[0].byteLength = len(blob)
    g.set_binary_blob(bytes(blob))
    g.save_binary(str(out))
    return out
