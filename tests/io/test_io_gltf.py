"""glTF reader: decoded values of the shared assets, buffer variants, keyframe sampling, bad input."""

from __future__ import annotations

import base64
import json
import math
import re
import warnings
from pathlib import Path

import numpy as np
import pygltflib
import pytest
import torch

from torchrig.deformers import DeltaMushDeformer, DQSDeformer, LBSDeformer
from torchrig.gltf.reader import GltfFile
from torchrig.io import GltfError, load_gltf, read_gltf
from torchrig.skinned_mesh import SkinnedMesh

ASSETS = Path(__file__).parents[1] / "assets"
SIMPLE = ASSETS / "SimpleSkin.gltf"
RIGGED = ASSETS / "RiggedSimple.glb"
FLOAT, UBYTE, USHORT, UINT = 5126, 5121, 5123, 5125
_NP = {FLOAT: "<f4", UBYTE: "<u1", USHORT: "<u2", UINT: "<u4"}


def rot_z(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def translate(x: float, y: float, z: float) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = (x, y, z)
    return m


def same_rotation(a: torch.Tensor, b: np.ndarray | torch.Tensor, atol: float = 1e-6) -> bool:
    """q and -q are the same rotation."""
    dot = (torch.as_tensor(a, dtype=torch.float64) * torch.as_tensor(b, dtype=torch.float64)).sum(-1).abs()
    return bool(torch.allclose(dot, torch.ones_like(dot), atol=atol))


# --- SimpleSkin: values computed here from the raw JSON, independently of the reader -----------------
def simple_skin_raw() -> dict[str, np.ndarray]:
    doc = json.loads(SIMPLE.read_text())
    bufs = [base64.b64decode(b["uri"].split(",", 1)[1]) for b in doc["buffers"]]

    def view(i: int) -> bytes:
        v = doc["bufferViews"][i]
        return bufs[v["buffer"]][v.get("byteOffset", 0) : v.get("byteOffset", 0) + v["byteLength"]]

    strided = view(2)  # JOINTS_0 (u16 x4, stride 16) then WEIGHTS_0 (f32 x4) at byte 160
    return {
        "indices": np.frombuffer(view(0), "<u2").reshape(-1, 3),
        "positions": np.frombuffer(view(1), "<f4").reshape(10, 3).astype(np.float64),
        "joints": np.frombuffer(strided[:160], "<u2").reshape(10, 8)[:, :4].astype(np.int64),
        "weights": np.frombuffer(strided[160:320], "<f4").reshape(10, 4).astype(np.float64),
        "ibm": np.frombuffer(view(3), "<f4").reshape(2, 4, 4).transpose(0, 2, 1).astype(np.float64),
        "times": np.frombuffer(view(4)[:48], "<f4").astype(np.float64),
        "rotations": np.frombuffer(view(4)[48:240], "<f4").reshape(12, 4).astype(np.float64),
    }


def test_simple_skin_decoded_values():
    raw = simple_skin_raw()
    rig = read_gltf(SIMPLE, fps=None, dtype=torch.float64)
    assert rig.bind_vertices.shape == (10, 3) and rig.faces.shape == (8, 3)
    assert rig.skeleton.num_joints == 2 and rig.skeleton.parents.tolist() == [-1, 0]
    assert rig.skeleton.names == ["joint_0", "joint_1"]  # the nodes are unnamed
    assert rig.joint_node_indices == [1, 2] and rig.skin_joint_order == [0, 1]
    stored = rig.stored_mesh  # the file's values; rig.mesh is re-bound at the rest pose
    np.testing.assert_allclose(stored.bind_vertices.numpy(), raw["positions"])
    np.testing.assert_allclose(stored.inverse_bind.numpy(), raw["ibm"])
    np.testing.assert_array_equal(rig.faces.numpy(), raw["indices"])
    # SimpleSkin binds the mesh shifted by +0.5 in x from its rest: the rest mesh is POSITION - 0.5 x,
    # and the rest pose's inverse binds are the inverse rest globals
    assert rig.rebind.rebound and rig.rebind.spread_max == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(rig.bind_vertices.numpy(), raw["positions"] - [0.5, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(rig.inverse_bind.numpy(), np.linalg.inv(rig.skeleton.rest_globals().numpy()), atol=1e-12)
    np.testing.assert_allclose(rig.skeleton.rest_translations.numpy(), [[0, 1, 0], [0, 0, 0]])
    dense = np.zeros((10, 2))
    np.add.at(dense, (np.arange(10)[:, None].repeat(4, 1), raw["joints"]), raw["weights"])
    got = np.zeros((10, 2))
    np.add.at(got, (np.arange(10)[:, None].repeat(4, 1), rig.weight_indices.numpy()), rig.weight_values.numpy())
    np.testing.assert_allclose(got, dense / dense.sum(1, keepdims=True))


def test_source_holds_one_skinned_mesh_passed_whole():
    src = read_gltf(SIMPLE, dtype=torch.float64)
    assert isinstance(src.mesh, SkinnedMesh) and src.mesh.has_weights and src.mesh.dtype == torch.float64
    assert src.skeleton is src.mesh.skeleton and src.bind_vertices is src.mesh.bind_vertices
    with pytest.raises(AttributeError):
        src.faces = src.faces[:1]  # the mesh's fields are read-only views of src.mesh
    for kind in ("lbs", "dqs", "delta_mush"):
        assert src.to_deformer(kind).mesh is src.mesh


def test_simple_skin_clip_deforms_to_known_positions():
    raw = simple_skin_raw()
    deformer = load_gltf(SIMPLE, fps=None, dtype=torch.float64)
    rig = read_gltf(SIMPLE, fps=None, dtype=torch.float64)
    (clip,) = rig.animations
    np.testing.assert_allclose(rig.clip_times[clip].numpy(), raw["times"])  # fps=None: keyframes
    poses = deformer.animations[clip]
    assert poses.shape == (12, 2, 4)
    assert same_rotation(poses[:, 0], np.array([0, 0, 0, 1.0]))  # joint 0 is not animated
    got = deformer(poses).numpy()
    # by hand: joint 0 at T(0,1,0); joint 1 its child, rotating about z; v' = sum_j w_j G_j IBM_j v
    v = np.concatenate([raw["positions"], np.ones((10, 1))], 1)
    w = np.zeros((10, 2))
    np.add.at(w, (np.arange(10)[:, None].repeat(4, 1), raw["joints"]), raw["weights"])
    for k, q in enumerate(raw["rotations"]):
        theta = 2 * math.atan2(q[2], q[3])  # the clip rotates about z only
        globals_ = [translate(0, 1, 0), translate(0, 1, 0) @ rot_z(theta)]
        expected = sum(w[:, j, None] * (globals_[j] @ raw["ibm"][j] @ v.T).T for j in range(2))[:, :3]
        np.testing.assert_allclose(got[k], expected, atol=1e-6)
    # bind != rest: the rest pose shifts the stored (bind) mesh by -0.5 in x
    np.testing.assert_allclose(deformer.rest_vertices().numpy(), raw["positions"] - [0.5, 0, 0], atol=1e-7)
    np.testing.assert_allclose(got[0], deformer.rest_vertices().numpy(), atol=1e-7)  # key 0 is the rest pose


def test_default_sampling_is_30_fps_with_end_time():
    rig = read_gltf(SIMPLE)
    (t,) = rig.clip_times.values()
    assert t.shape == (166,) and float(t[0]) == 0.0 and float(t[-1]) == pytest.approx(5.5)
    np.testing.assert_allclose(np.diff(t.numpy()), 1 / 30, atol=1e-6)
    assert rig.bind_vertices.dtype == torch.float32


# --- RiggedSimple ------------------------------------------------------------------------------------
def signed_volume(v: torch.Tensor, f: torch.Tensor) -> float:
    v, f = v.double().numpy(), f.numpy()
    return float(np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6)


def test_rigged_simple():
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # its translation/scale channels hold the rest values: no warning
        rig = read_gltf(RIGGED, dtype=torch.float64)
    assert rig.bind_vertices.shape == (160, 3) and rig.faces.shape == (188, 3)
    assert rig.skeleton.names == ["Bone", "Bone.001"] and rig.mesh_node_name == "Cylinder"
    assert int((rig.weight_values > 0).sum(1).max()) <= 2
    torch.testing.assert_close(rig.weight_values.sum(1), torch.ones(160, dtype=torch.float64))
    (clip,) = rig.animations.values()
    torch.testing.assert_close(torch.linalg.norm(clip, dim=-1), torch.ones(clip.shape[:2], dtype=torch.float64))
    lbs, dqs = rig.to_deformer("lbs"), rig.to_deformer("dqs")
    rest = lbs.rest_vertices()
    assert torch.isfinite(rest).all()
    # the bind frame is rotated: at rest the cylinder is the stored one turned +90 degrees about z; the mesh is
    # re-bound there (bind vertices = the rest mesh, rest skinning matrices = identity)
    bind = rig.stored_mesh.bind_vertices
    torch.testing.assert_close(rest, torch.stack([-bind[:, 1], bind[:, 0], bind[:, 2]], 1), atol=1e-5, rtol=0)
    torch.testing.assert_close(rig.bind_vertices, rest, atol=1e-12, rtol=0)
    assert rig.rebind.rebound and rig.rebind.spread_max < 1e-5
    # most bent frame: DQS keeps the volume better than LBS (which collapses at the bend)
    angle = 2 * torch.acos((clip[:, 1] * rig.skeleton.rest_rotations[1]).sum(-1).abs().clamp(max=1))
    k = int(angle.argmax())
    assert angle[k] > 0.5
    v0 = signed_volume(rest, rig.faces)
    loss_lbs = abs(signed_volume(lbs(clip[k : k + 1])[0], rig.faces) - v0)
    loss_dqs = abs(signed_volume(dqs(clip[k : k + 1])[0], rig.faces) - v0)
    assert loss_dqs < 0.7 * loss_lbs and loss_lbs > 0.01 * v0


# --- buffer variants ---------------------------------------------------------------------------------
def _assert_same_rig(a, b):
    for name in ("bind_vertices", "faces", "inverse_bind", "mesh_transform", "weight_indices", "weight_values"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name), rtol=0, atol=0)
    assert a.animations.keys() == b.animations.keys()
    for k in a.animations:
        torch.testing.assert_close(a.animations[k], b.animations[k], rtol=0, atol=0)


def test_buffer_variants_load_identically(tmp_path):
    ref = read_gltf(SIMPLE)
    g = pygltflib.GLTF2().load(str(SIMPLE))
    datas = [base64.b64decode(b.uri.split(",", 1)[1]) for b in g.buffers]
    for i, b in enumerate(g.buffers):  # external .bin files, one with a URL-encoded name
        (tmp_path / f"simple skin {i}.bin").write_bytes(datas[i])
        b.uri = f"simple%20skin%20{i}.bin"
    g.save_json(str(tmp_path / "external.gltf"))
    _assert_same_rig(ref, read_gltf(tmp_path / "external.gltf"))
    for i, b in enumerate(g.buffers):
        b.uri = "data:application/octet-stream;base64," + base64.b64encode(datas[i]).decode()
    g.save_json(str(tmp_path / "octet.gltf"))
    _assert_same_rig(ref, read_gltf(tmp_path / "octet.gltf"))

    ref = read_gltf(RIGGED)
    g = pygltflib.GLTF2().load(str(RIGGED))
    (tmp_path / "rigged.bin").write_bytes(g.binary_blob())
    g.buffers[0].uri = "rigged.bin"
    g.save_json(str(tmp_path / "rigged.gltf"))
    _assert_same_rig(ref, read_gltf(tmp_path / "rigged.gltf"))


# --- a tiny synthetic rig written with pygltflib -----------------------------------------------------
class Builder:
    """Two joints (root at the origin, tip at y=1), one mesh node, one buffer."""

    def __init__(self) -> None:
        self.g = pygltflib.GLTF2(asset=pygltflib.Asset(version="2.0"))
        self.blob = bytearray()

    def accessor(self, values, ctype: int, atype: str, normalized: bool = False) -> int:
        a = np.ascontiguousarray(values, dtype=_NP[ctype])
        while len(self.blob) % 4:
            self.blob.append(0)
        self.g.bufferViews.append(pygltflib.BufferView(buffer=0, byteOffset=len(self.blob), byteLength=a.nbytes))
        self.blob += a.tobytes()
        n = a.shape[0] if atype != "SCALAR" or a.ndim else 1
        self.g.accessors.append(
            pygltflib.Accessor(
                bufferView=len(self.g.bufferViews) - 1, componentType=ctype, count=n, type=atype, normalized=normalized
            )
        )
        return len(self.g.accessors) - 1

    def rotation_clip(self, node: int, times, values, interpolation: str, path: str = "rotation") -> None:
        i = self.accessor(np.asarray(times), FLOAT, "SCALAR")
        o = self.accessor(np.asarray(values), FLOAT, {"rotation": "VEC4", "weights": "SCALAR"}.get(path, "VEC3"))
        anim = pygltflib.Animation(
            name=f"clip{len(self.g.animations)}",
            samplers=[pygltflib.AnimationSampler(input=i, output=o, interpolation=interpolation)],
            channels=[
                pygltflib.AnimationChannel(sampler=0, target=pygltflib.AnimationChannelTarget(node=node, path=path))
            ],
        )
        self.g.animations.append(anim)

    def save(self, path: Path, kind: str = "glb") -> Path:
        self.g.buffers = [pygltflib.Buffer(byteLength=len(self.blob))]
        if kind == "glb":
            self.g.set_binary_blob(bytes(self.blob))
            self.g.save_binary(str(path))
        elif kind == "bin":
            path.with_suffix(".bin").write_bytes(bytes(self.blob))
            self.g.buffers[0].uri = path.with_suffix(".bin").name
            self.g.save_json(str(path))
        else:
            self.g.buffers[0].uri = "data:application/gltf-buffer;base64," + base64.b64encode(self.blob).decode()
            self.g.save_json(str(path))
        return path


POSITIONS = np.array([[1, 0, 0], [0, 2, 0], [1, 2, 0], [0, 0, 0]], dtype=np.float32)


def tiny_rig(
    positions=POSITIONS,
    joints=((0, 0, 0, 0), (1, 0, 0, 0), (1, 0, 0, 0), (0, 0, 0, 0)),
    weights=((1, 0, 0, 0), (1, 0, 0, 0), (0.5, 0.5, 0, 0), (1, 0, 0, 0)),
    skin_order=(0, 1),
) -> Builder:
    b = Builder()
    g = b.g
    g.nodes = [
        pygltflib.Node(name="root", translation=[0, 0, 0], children=[1]),
        pygltflib.Node(name="tip", translation=[0, 1, 0]),
        pygltflib.Node(name="body", mesh=0, skin=0),
    ]
    g.scenes = [pygltflib.Scene(nodes=[0, 2])]
    g.scene = 0
    remap = {s: k for k, s in enumerate(skin_order)}  # node-order joint -> skin index
    jnt = np.array(joints)
    jnt = np.vectorize(lambda x: remap.get(x, x))(jnt)
    if np.asarray(weights).shape[1] > 4:  # a second set JOINTS_1 / WEIGHTS_1
        extra = {
            "JOINTS_1": b.accessor(jnt[:, 4:], UBYTE, "VEC4"),
            "WEIGHTS_1": b.accessor(np.asarray(weights)[:, 4:], FLOAT, "VEC4"),
        }
        jnt, weights = jnt[:, :4], np.asarray(weights)[:, :4]
    else:
        extra = {}
    attrs = pygltflib.Attributes(
        POSITION=b.accessor(positions, FLOAT, "VEC3"),
        JOINTS_0=b.accessor(jnt, UBYTE, "VEC4"),
        WEIGHTS_0=b.accessor(weights, FLOAT, "VEC4"),
        **extra,
    )
    g.meshes = [
        pygltflib.Mesh(
            primitives=[
                pygltflib.Primitive(
                    attributes=attrs, indices=b.accessor(np.array([0, 1, 2, 0, 2, 3]), USHORT, "SCALAR")
                )
            ]
        )
    ]
    ibm = np.stack([np.eye(4), translate(0, -1, 0)])[list(skin_order)]
    g.skins = [
        pygltflib.Skin(
            joints=list(skin_order),
            inverseBindMatrices=b.accessor(ibm.transpose(0, 2, 1).reshape(2, 16), FLOAT, "MAT4"),
        )
    ]
    return b


def zquat(deg: float) -> list[float]:
    h = math.radians(deg) / 2
    return [0.0, 0.0, math.sin(h), math.cos(h)]


def tip_rotation(path: Path, **kw) -> tuple[np.ndarray, np.ndarray]:
    rig = read_gltf(path, dtype=torch.float64, **kw)
    (clip,) = rig.animations
    return rig.clip_times[clip].numpy(), rig.animations[clip][:, 1].numpy()


@pytest.mark.parametrize("kind", ["glb", "bin", "datauri"])
def test_linear_and_step_sampling(tmp_path, kind):
    b = tiny_rig()
    b.rotation_clip(1, [0, 1, 3], [zquat(0), zquat(90), zquat(180)], "LINEAR")
    t, q = tip_rotation(b.save(tmp_path / f"lin.{'glb' if kind == 'glb' else 'gltf'}", kind), fps=2)
    np.testing.assert_allclose(t, [0, 0.5, 1, 1.5, 2, 2.5, 3])
    # slerp: uniform in angle between keys (0->90 over 1 s, 90->180 over 2 s)
    for qk, deg in zip(q, [0, 45, 90, 112.5, 135, 157.5, 180], strict=True):
        assert same_rotation(torch.tensor(qk), np.array(zquat(deg)))

    b = tiny_rig()
    b.rotation_clip(1, [0, 1, 3], [zquat(0), zquat(90), zquat(180)], "STEP")
    t, q = tip_rotation(b.save(tmp_path / "step.glb"), fps=2)
    for qk, deg in zip(q, [0, 0, 90, 90, 90, 90, 180], strict=True):
        assert same_rotation(torch.tensor(qk), np.array(zquat(deg)))


def test_cubic_spline_sampling_and_deformation(tmp_path):
    b = tiny_rig()
    # keys at t=0 and t=2 (td=2): v0 = identity, v1 = (0,0,1,0); out-tangent b0 = (0,0,2,0); in-tangent a1 = 0
    zero, b0 = [0, 0, 0, 0], [0, 0, 2, 0]
    values = [zero, [0, 0, 0, 1], b0, zero, [0, 0, 1, 0], zero]  # (in, value, out) per key
    b.rotation_clip(1, [0, 2], values, "CUBICSPLINE")
    path = b.save(tmp_path / "cubic.glb")
    t, q = tip_rotation(path, fps=2)
    np.testing.assert_allclose(t, [0, 0.5, 1, 1.5, 2])
    # by hand, p(s) = h00 v0 + td h10 b0 + h01 v1 + td h11 a1:
    #   s=0.25: h00=0.84375, h10=0.140625, h01=0.15625 -> z = 0.15625 + 2*0.140625*2 = 0.71875, w = 0.84375
    #   s=0.5:  h00=0.5, h10=0.125, h01=0.5            -> z = 0.5 + 2*0.125*2 = 1, w = 0.5
    #   s=0.75: h00=0.15625, h10=0.046875, h01=0.84375 -> z = 0.84375 + 0.1875 = 1.03125, w = 0.15625
    for qk, zw in zip(q, [(0, 1), (0.71875, 0.84375), (1, 0.5), (1.03125, 0.15625), (1, 0)], strict=True):
        e = np.array([0, 0, *zw]) / np.hypot(*zw)
        np.testing.assert_allclose(qk, e, atol=1e-7)
    # deformation at t=1: the tip vertex (0,2,0) rotates about the tip joint (0,1,0) by theta about z
    d = load_gltf(path, fps=2, dtype=torch.float64)
    v = d(d.animations["clip0"][2:3])[0].numpy()
    theta = 2 * math.atan2(1, 0.5)
    np.testing.assert_allclose(v[1], [-math.sin(theta), 1 + math.cos(theta), 0], atol=1e-7)


def test_clip_end_time_is_a_frame_and_rest_is_bind(tmp_path):
    b = tiny_rig()
    b.rotation_clip(1, [0, 1.01], [zquat(0), zquat(90)], "LINEAR")
    t, _ = tip_rotation(b.save(tmp_path / "end.glb"), fps=2)
    np.testing.assert_allclose(t, [0, 0.5, 1, 1.01], atol=1e-6)
    d = load_gltf(tmp_path / "end.glb", dtype=torch.float64)
    np.testing.assert_allclose(d.rest_vertices().numpy(), POSITIONS, atol=1e-7)


def test_non_topological_skin_order_is_reordered(tmp_path):
    ref = tiny_rig()
    ref.rotation_clip(1, [0, 1], [zquat(0), zquat(60)], "LINEAR")
    rev = tiny_rig(skin_order=(1, 0))
    rev.rotation_clip(1, [0, 1], [zquat(0), zquat(60)], "LINEAR")
    a = read_gltf(ref.save(tmp_path / "ref.glb"), dtype=torch.float64)
    r = read_gltf(rev.save(tmp_path / "rev.glb"), dtype=torch.float64)
    assert r.skeleton.names == ["root", "tip"] and r.skin_joint_order == [1, 0]
    assert r.joint_node_indices == [0, 1]
    da, dr = a.to_deformer(), r.to_deformer()
    torch.testing.assert_close(dr(r.animations["clip0"]), da(a.animations["clip0"]))
    assert not torch.allclose(da(a.animations["clip0"])[-1], da.rest_vertices())


def test_two_influence_sets_and_matrix_nodes(tmp_path):
    joints = [(0, 0, 0, 0, 0, 0, 0, 0), (1, 0, 0, 0, 0, 0, 0, 0), (0, 0, 0, 0, 1, 0, 0, 0), (0,) * 8]
    weights = [(1, 0, 0, 0, 0, 0, 0, 0), (1, 0, 0, 0, 0, 0, 0, 0), (1, 0, 0, 0, 3, 0, 0, 0), (2,) + (0,) * 7]
    b = tiny_rig(joints=joints, weights=weights)
    b.g.nodes[1].translation = None
    b.g.nodes[1].matrix = translate(0, 1, 0).T.reshape(-1).tolist()  # column-major
    rig = read_gltf(b.save(tmp_path / "sets.glb"), dtype=torch.float64)
    assert rig.weight_indices.shape == (4, 8)
    np.testing.assert_allclose(rig.weight_values[2, [0, 4]].numpy(), [0.25, 0.75])  # renormalised
    np.testing.assert_allclose(rig.skeleton.rest_translations[1].numpy(), [0, 1, 0])


def test_translation_channel_warns_and_non_joint_channel_ignored(tmp_path):
    b = tiny_rig()
    b.rotation_clip(1, [0, 1], [zquat(0), zquat(30)], "LINEAR")
    i = b.accessor(np.array([0.0, 1.0]), FLOAT, "SCALAR")
    o = b.accessor(np.array([[0, 1, 0], [0, 2, 0]]), FLOAT, "VEC3")
    o2 = b.accessor(np.array([[0, 1, 0], [0, 1, 0]]), FLOAT, "VEC3")
    anim = b.g.animations[0]
    anim.samplers += [pygltflib.AnimationSampler(input=i, output=o), pygltflib.AnimationSampler(input=i, output=o2)]
    tgt = pygltflib.AnimationChannelTarget
    anim.channels.append(pygltflib.AnimationChannel(sampler=1, target=tgt(node=1, path="translation")))
    anim.channels.append(pygltflib.AnimationChannel(sampler=2, target=tgt(node=2, path="translation")))
    with pytest.warns(UserWarning) as record:
        rig = read_gltf(b.save(tmp_path / "tr.glb"))
    messages = [str(w.message) for w in record]
    assert any("clip0" in m and "'tip'" in m and "translation" in m and "dropped" in m for m in messages)
    assert any("'body'" in m and "not a skin joint" in m for m in messages)
    assert rig.animations["clip0"].shape[1] == 2
    # a translation channel holding the rest value is silent
    b = tiny_rig()
    b.rotation_clip(1, [0, 1], [zquat(0), zquat(30)], "LINEAR")
    anim = b.g.animations[0]
    anim.samplers.append(
        pygltflib.AnimationSampler(
            input=b.accessor(np.array([0.0, 1.0]), FLOAT, "SCALAR"),
            output=b.accessor(np.array([[0, 1, 0], [0, 1, 0]]), FLOAT, "VEC3"),
        )
    )
    anim.channels.append(pygltflib.AnimationChannel(sampler=1, target=tgt(node=1, path="translation")))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_gltf(b.save(tmp_path / "tr_rest.glb"))


def test_mesh_and_root_transforms(tmp_path):
    b = tiny_rig()
    g = b.g
    g.nodes.append(pygltflib.Node(name="armature", translation=[0, 0, 2], children=[0]))
    g.nodes[2].translation = [5, 0, 0]
    g.scenes[0].nodes = [3, 2]
    # bind = rest in scene space: IBM = inverse of the joints' scene-space rest globals
    ibm = np.stack([translate(0, 0, -2), translate(0, -1, -2)]).transpose(0, 2, 1).reshape(2, 16)
    g.skins[0].inverseBindMatrices = b.accessor(ibm, FLOAT, "MAT4")
    rig = read_gltf(b.save(tmp_path / "xf.glb"), dtype=torch.float64)
    np.testing.assert_allclose(rig.skeleton.root_transform.numpy(), translate(0, 0, 2))
    np.testing.assert_allclose(rig.mesh_transform.numpy(), translate(5, 0, 0))
    # skin matrix = inv(mesh global) G IBM: at rest, every vertex moves by inv(T(5,0,0))
    rest = rig.to_deformer().rest_vertices().numpy()
    np.testing.assert_allclose(rest, POSITIONS - [5, 0, 0], atol=1e-7)


def test_several_skinned_meshes_on_one_skin_read_together(tmp_path):
    b = tiny_rig()
    b.g.nodes.append(pygltflib.Node(name="body2", mesh=0, skin=0, translation=[1, 0, 0]))
    b.g.scenes[0].nodes.append(3)
    path = b.save(tmp_path / "two.glb")
    both = read_gltf(path, dtype=torch.float64)
    assert [p.name for p in both.meshes] == ["body", "body2"] and both.bind_vertices.shape == (8, 3)
    assert both.meshes[1].vertex_offset == 4 and both.meshes[1].face_offset == both.meshes[0].face_count
    assert int(both.faces[both.meshes[1].faces].min()) >= 4  # faces offset into the second mesh's vertices
    # glTF skins to the world as G @ IBM @ v whatever the mesh node: in the common space both copies coincide
    rest = both.to_deformer().rest_vertices()
    torch.testing.assert_close(rest[4:], rest[:4])
    assert read_gltf(path, mesh="body2").mesh_node_name == "body2"
    assert [p.name for p in read_gltf(path, mesh=["body2", "body"]).meshes] == ["body", "body2"]  # file order
    with pytest.raises(GltfError, match="no skinned mesh node of that name"):
        read_gltf(path, mesh="nope")
    with pytest.raises(GltfError, match="distinct names"):
        read_gltf(path, mesh=["body", "body"])


def test_load_gltf_builds_deformers():
    d = load_gltf(RIGGED, "dqs")
    assert isinstance(d, DQSDeformer) and d.name == "RiggedSimple_dqs"
    assert d.source_info == {"path": str(RIGGED), "kind": "dqs"}
    assert set(d.animations) == {"animation_0"} and d.animations["animation_0"].shape[1:] == (2, 4)
    assert type(load_gltf(SIMPLE)) is LBSDeformer
    with pytest.raises(ValueError, match="expected one of"):
        load_gltf(SIMPLE, "psd")
    with pytest.raises(ValueError, match="takes no options"):
        load_gltf(SIMPLE, "lbs", iterations=3)


def test_load_gltf_delta_mush():
    d = load_gltf(RIGGED, "delta_mush", dtype=torch.float64, iterations=3, step=0.5)
    assert isinstance(d, DeltaMushDeformer)
    ref = load_gltf(RIGGED, "lbs", dtype=torch.float64)
    assert d.source_info["kind"] == "delta_mush"
    torch.testing.assert_close(d.rest_vertices(), ref.rest_vertices(), atol=1e-5, rtol=0)


# --- bad input ---------------------------------------------------------------------------------------
def _no_skin(b):
    b.g.skins = []
    b.g.nodes[2].skin = None


def _nan_positions(b):
    p = POSITIONS.copy()
    p[2, 1] = np.nan
    b.g.meshes[0].primitives[0].attributes.POSITION = b.accessor(p, FLOAT, "VEC3")


def _joint_out_of_range(b):
    b.g.meshes[0].primitives[0].attributes.JOINTS_0 = b.accessor(
        [(0, 0, 0, 0), (5, 0, 0, 0), (1, 0, 0, 0), (0, 0, 0, 0)], UBYTE, "VEC4"
    )


def _morph_animation(b):
    b.rotation_clip(2, [0, 1], [0, 1], "LINEAR", path="weights")


def _cycle(b):
    b.g.nodes[1].children = [0]


def _wrong_type(b):
    b.g.accessors[b.g.meshes[0].primitives[0].attributes.POSITION].type = "VEC2"


def _wrong_count(b):
    b.g.accessors[b.g.meshes[0].primitives[0].attributes.WEIGHTS_0].count = 3


def _ibm_nan(b):
    b.g.skins[0].inverseBindMatrices = b.accessor(np.full((2, 16), np.nan), FLOAT, "MAT4")


def _strip(b):
    b.g.meshes[0].primitives[0].mode = 5


def _between(b):
    b.g.nodes.append(pygltflib.Node(name="offset", translation=[0, 0.5, 0], children=[1]))
    b.g.nodes[0].children = [3]


def _draco(b):
    b.g.extensionsRequired = ["KHR_draco_mesh_compression"]
    b.g.extensionsUsed = ["KHR_draco_mesh_compression"]


def _roots_apart(b):
    b.g.nodes[0].children = []
    b.g.nodes.append(pygltflib.Node(name="holder", translation=[3, 0, 0], children=[1]))
    b.g.scenes[0].nodes.append(3)


def _zero_weights(b):
    b.g.meshes[0].primitives[0].attributes.WEIGHTS_0 = b.accessor(np.zeros((4, 4)), FLOAT, "VEC4")


def _bad_view(b):
    b.g.accessors[b.g.meshes[0].primitives[0].attributes.POSITION].bufferView = 99


def _out_of_view(b):
    b.g.accessors[b.g.meshes[0].primitives[0].attributes.POSITION].byteOffset = 8


BAD = [
    (_no_skin, "no skin"),
    (_nan_positions, r"POSITION.*non-finite"),
    (_joint_out_of_range, r"joint index out of range.*joint 5.*2 joints"),
    (_morph_animation, "morph-target"),
    (_cycle, "cycle in the node hierarchy"),
    (_wrong_type, r"POSITION.*type 'VEC2', expected VEC3"),
    (_wrong_count, r"WEIGHTS_0.*count 3, expected 4"),
    (_ibm_nan, r"inverseBindMatrices.*non-finite"),
    (_strip, "TRIANGLE_STRIP is not supported"),
    (_between, r"non-joint node 'offset'.*non-identity"),
    (_draco, "KHR_draco_mesh_compression"),
    (_roots_apart, "different global transforms"),
    (_zero_weights, "all skin weights zero"),
    (_bad_view, "bufferView 99 does not exist"),
    (_out_of_view, r"need \d+ bytes but bufferView"),
]


@pytest.mark.parametrize("mutate,message", BAD, ids=[f.__name__ for f, _ in BAD])
def test_bad_input_raises_gltf_error(tmp_path, mutate, message):
    b = tiny_rig()
    b.rotation_clip(1, [0, 1], [zquat(0), zquat(30)], "LINEAR")
    mutate(b)
    path = b.save(tmp_path / "bad.glb")
    with pytest.raises(GltfError, match=message) as info:
        read_gltf(path)
    assert str(path) in str(info.value)


def test_truncated_and_missing_buffers(tmp_path):
    b = tiny_rig()
    path = b.save(tmp_path / "rig.gltf", "bin")
    bin_path = path.with_suffix(".bin")
    data = bin_path.read_bytes()
    bin_path.write_bytes(data[:-20])
    with pytest.raises(GltfError, match=r"buffer 0 is truncated.*byteLength says"):
        read_gltf(path)
    bin_path.unlink()
    with pytest.raises(GltfError, match="external file 'rig.bin' not found"):
        read_gltf(path)
    glb = tiny_rig().save(tmp_path / "rig.glb")
    glb.write_bytes(glb.read_bytes()[:-20])
    with pytest.raises(GltfError, match="truncated"):
        read_gltf(glb)
    glb.write_bytes(b"glTF\x02\x00\x00\x00garbage")
    with pytest.raises(GltfError, match="GLB header says 1651663207 bytes but the file has 15"):
        read_gltf(glb)
    glb.write_bytes(b"glTF\x02\x00\x00\x00" + (28).to_bytes(4, "little") + (8).to_bytes(4, "little") + b"JSON{garbage")
    with pytest.raises(GltfError, match="cannot parse"):
        read_gltf(glb)
    with pytest.raises(GltfError, match="no such file"):
        read_gltf(tmp_path / "missing.glb")
    g = pygltflib.GLTF2().load(str(SIMPLE))
    g.buffers[0].uri = "data:text/plain;base64," + g.buffers[0].uri.split(",", 1)[1]
    g.save_json(str(tmp_path / "mime.gltf"))
    with pytest.raises(GltfError, match="MIME type 'text/plain'"):
        read_gltf(tmp_path / "mime.gltf")


# --- issue 9: buffers are read only from inside the asset's folder; singular inverse binds ------------
def _external_asset(tmp_path: Path) -> tuple[dict, Path, Path, bytes]:
    """SimpleSkin with buffer 2 (the inverse bind matrices) in ``asset/ibm.bin``, and a file outside the
    folder that would also be a valid buffer (the same bytes plus a tail), so only confinement refuses it."""
    doc = json.loads(SIMPLE.read_text())
    data = base64.b64decode(doc["buffers"][2]["uri"].split(",", 1)[1])
    folder = tmp_path / "asset"
    folder.mkdir()
    (folder / "ibm.bin").write_bytes(data)
    secret = tmp_path / "outside" / "secret.bin"
    secret.parent.mkdir()
    secret.write_bytes(data + b"SECRET" * 111)
    return doc, folder, secret, data


def _with_uri(doc: dict, folder: Path, uri: str) -> Path:
    doc = json.loads(json.dumps(doc))
    doc["buffers"][2]["uri"] = uri
    path = folder / "asset.gltf"
    path.write_text(json.dumps(doc))
    return path


def test_external_buffer_inside_the_folder_is_read(tmp_path):
    doc, folder, _, _ = _external_asset(tmp_path)
    (folder / "sub dir").mkdir()
    (folder / "sub dir" / "ibm.bin").write_bytes((folder / "ibm.bin").read_bytes())
    want = read_gltf(SIMPLE, dtype=torch.float64).inverse_bind
    for uri in ("ibm.bin", "./ibm.bin", "sub%20dir/ibm.bin"):
        got = read_gltf(_with_uri(doc, folder, uri), dtype=torch.float64).inverse_bind
        torch.testing.assert_close(got, want)


def test_buffer_uris_outside_the_folder_are_refused(tmp_path):
    doc, folder, secret, _ = _external_asset(tmp_path)
    (folder / "link.bin").symlink_to(secret)
    (folder / "linked_dir").symlink_to(secret.parent, target_is_directory=True)
    size = str(secret.stat().st_size)
    cases = {
        "../outside/secret.bin": "leaves the asset's folder",
        "%2E%2E/outside/secret.bin": "leaves the asset's folder",
        "sub/../../outside/secret.bin": "leaves the asset's folder",
        str(secret): "absolute path",
        secret.as_uri(): "has a scheme",
        "file:secret.bin": "has a scheme",
        "https://example.invalid/secret.bin": "has a scheme",
        "link.bin": "outside the folder",
        "linked_dir/secret.bin": "outside the folder",
    }
    for uri, why in cases.items():
        with pytest.raises(GltfError, match=re.escape(f"buffer 2: URI {uri!r} refused: it") + ".*" + re.escape(why)):
            read_gltf(_with_uri(doc, folder, uri))
        message = str(pytest.raises(GltfError, read_gltf, _with_uri(doc, folder, uri)).value)
        assert size not in message and "SECRET" not in message, message


def test_external_buffer_is_read_only_up_to_its_byte_length(tmp_path):
    doc, folder, _, data = _external_asset(tmp_path)
    (folder / "big.bin").write_bytes(data + b"\0" * 4096)
    path = _with_uri(doc, folder, "big.bin")
    f = GltfFile(path)
    assert len(f.buffer(2)) == len(data)  # byteLength bytes, not the whole file


def test_singular_inverse_bind_matrix_names_the_joint(tmp_path):
    doc = json.loads(SIMPLE.read_text())
    data = bytearray(base64.b64decode(doc["buffers"][2]["uri"].split(",", 1)[1]))
    data[64:128] = np.zeros(16, "<f4").tobytes()  # joint 1's inverse bind matrix: all zeros
    doc["buffers"][2]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(bytes(data)).decode()
    path = tmp_path / "singular.gltf"
    path.write_text(json.dumps(doc))
    with pytest.raises(GltfError, match=r"skin 0 inverseBindMatrices\[1\] of joint 'joint_1' \(node 2\) is singular"):
        read_gltf(path)


def test_clip_spanning_absurd_time_is_refused(tmp_path):
    doc = json.loads(SIMPLE.read_text())
    view = doc["bufferViews"][4]
    buf = doc["buffers"][view["buffer"]]
    data = bytearray(base64.b64decode(buf["uri"].split(",", 1)[1]))
    start = view.get("byteOffset", 0) + 44  # the last of the 12 float32 keyframe times
    data[start : start + 4] = np.array([1e9], "<f4").tobytes()
    buf["uri"] = "data:application/octet-stream;base64," + base64.b64encode(bytes(data)).decode()
    for acc in doc["accessors"]:  # keep min/max consistent (the reader does not need them)
        if acc.get("bufferView") == 4 and acc["type"] == "SCALAR":
            acc["max"] = [1e9]
    path = tmp_path / "long.gltf"
    path.write_text(json.dumps(doc))
    with pytest.raises(GltfError, match=r"spans 1e\+09 s: at fps=30 that is more than 1000000 frames"):
        read_gltf(path)
    assert read_gltf(path, fps=None).clip_times["animation_0"][-1] == 1e9  # keyframe times only: fine


def test_deep_node_hierarchy_reads_without_recursion(tmp_path):
    """2,000 identity nodes between the scene root and the skeleton: no recursion limit (1,000), linear time."""
    doc = json.loads(SIMPLE.read_text())
    n0 = len(doc["nodes"])
    depth = 2000
    chain = [{"children": [n0 + k + 1]} for k in range(depth - 1)] + [{"children": [0]}]
    doc["nodes"] += chain
    doc["scenes"][0]["nodes"] = [n0]
    path = tmp_path / "deep.gltf"
    path.write_text(json.dumps(doc))
    deep, flat = read_gltf(path, dtype=torch.float64), read_gltf(SIMPLE, dtype=torch.float64)
    torch.testing.assert_close(deep.skeleton.root_transform, flat.skeleton.root_transform)
    torch.testing.assert_close(deep.mesh_transform, flat.mesh_transform)
