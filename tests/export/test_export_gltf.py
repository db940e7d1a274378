"""Export of the converted rig: rig.glb (read back, consumer rules on the bytes, Khronos validator),
animations, rig.json and the atomic export directory.

Also defines the small rigs and the tiny ONNX controller that ``test_runtime.py`` reuses.
"""

from __future__ import annotations

import json
import logging
import struct
from pathlib import Path

import numpy as np
import pygltflib
import pytest
import torch
from gltf_validator import messages, require_validator, validate_file
from rig_factory import TinyController, export_tiny, make_clip, make_rig

from torchrig.export import bundle as bundle_mod
from torchrig.export.bundle import check_onnx_contract, write_export
from torchrig.export.gltf import gltf_skin_weights, read_rig_glb, write_rig_glb
from torchrig.export.rig_json import RIG_JSON_KEYS, read_onnx_io, write_rig_json
from torchrig.rig import ConvertedRig
from torchrig.rotations import trs_to_matrix
from torchrig.skinning import sparse_to_dense

OUTPUTS = ["helper_translation", "helper_rotation", "helper_scale"]
CASES = [(4, 2), (6, 2), (4, 0), (2, 2)]  # (K, H)


# --------------------------------------------------------------------------- small rigs and controllers


# --------------------------------------------------------------------------- raw GLB access (no pygltflib)
def parse_glb(data: bytes) -> tuple[dict, bytes]:
    magic, version, length = struct.unpack_from("<4sII", data, 0)
    assert magic == b"glTF" and version == 2 and length == len(data) and length % 4 == 0
    jlen, jtype = struct.unpack_from("<I4s", data, 12)
    assert jtype == b"JSON" and jlen % 4 == 0
    doc = json.loads(data[20 : 20 + jlen])
    blen, btype = struct.unpack_from("<I4s", data, 20 + jlen)
    assert btype == b"BIN\0" and blen % 4 == 0 and 28 + jlen + blen == length
    return doc, data[28 + jlen : 28 + jlen + blen]


_DT = {5121: "<u1", 5123: "<u2", 5125: "<u4", 5126: "<f4"}
_NC = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def raw_accessor(doc: dict, blob: bytes, i: int) -> np.ndarray:
    """Accessor ``i`` as stored (no conversion), ``(count, components)``."""
    a = doc["accessors"][i]
    v = doc["bufferViews"][a["bufferView"]]
    assert "byteStride" not in v  # every view here is tightly packed
    off = v.get("byteOffset", 0) + a.get("byteOffset", 0)
    n = _NC[a["type"]]
    return np.frombuffer(blob, _DT[a["componentType"]], a["count"] * n, off).reshape(a["count"], n)


def write(tmp_path: Path, rig: ConvertedRig, name: str = "rig.glb", **kw) -> tuple[Path, dict, bytes]:
    path = tmp_path / name
    write_rig_glb(path, rig, **kw)
    doc, blob = parse_glb(path.read_bytes())
    return path, doc, blob


def descendants(doc: dict, n: int) -> set[int]:
    out, stack = set(), [n]
    while stack:
        for c in doc["nodes"][stack.pop()].get("children", []):
            out.add(c)
            stack.append(c)
    return out


def node_matrix(node: dict) -> np.ndarray:
    if "matrix" in node:
        return np.array(node["matrix"]).reshape(4, 4).T
    t = torch.tensor(node.get("translation", [0.0, 0, 0]), dtype=torch.float64)
    q = torch.tensor(node.get("rotation", [0.0, 0, 0, 1]), dtype=torch.float64)
    s = torch.tensor(node.get("scale", [1.0, 1, 1]), dtype=torch.float64)
    return trs_to_matrix(t, q, s).numpy()


# --------------------------------------------------------------------------- rig.glb reads back
def test_glb_reads_back_with_pygltflib(tmp_path):
    rig = make_rig(K=4, H=2)
    path, _, _ = write(tmp_path, rig)
    g = pygltflib.GLTF2.load(str(path))
    blob = g.binary_blob()
    J, H, B = 4, 2, 6
    assert len(g.skins) == 1 and g.skins[0].joints == list(range(B))
    names = [g.nodes[i].name for i in g.skins[0].joints]
    assert names == list(rig.skeleton.names) + list(rig.helper_names)
    parent = {c: i for i, n in enumerate(g.nodes) for c in n.children}
    assert [parent[j] if parent[j] < J else -1 for j in range(J)] == rig.skeleton.parents.tolist()
    assert [parent[J + h] for h in range(H)] == rig.helper_parents.tolist()
    for j in range(J):
        np.testing.assert_allclose(g.nodes[j].translation, rig.skeleton.rest_translations[j], rtol=1e-12)
        np.testing.assert_allclose(g.nodes[j].rotation, rig.skeleton.rest_rotations[j], rtol=1e-12)
        np.testing.assert_allclose(g.nodes[j].scale, rig.skeleton.rest_scales[j], rtol=1e-12)
    for h in range(H):
        np.testing.assert_allclose(g.nodes[J + h].translation, rig.helper_rest_translation[h], rtol=1e-12)
        np.testing.assert_allclose(g.nodes[J + h].rotation, rig.helper_rest_rotation[h], rtol=1e-12)
        np.testing.assert_allclose(g.nodes[J + h].scale, rig.helper_rest_scale[h], rtol=1e-12)

    def acc(i):
        a = g.accessors[i]
        v = g.bufferViews[a.bufferView]
        n = _NC[a.type]
        off = v.byteOffset + a.byteOffset
        return np.frombuffer(blob, _DT[a.componentType], a.count * n, off).reshape(a.count, n)

    ibm = acc(g.skins[0].inverseBindMatrices).reshape(B, 4, 4).transpose(0, 2, 1)
    want = torch.cat([rig.inverse_bind, rig.helper_inverse_bind()]).numpy()
    np.testing.assert_allclose(ibm, want, rtol=1e-6, atol=1e-6)
    prim = g.meshes[0].primitives[0]
    np.testing.assert_array_equal(acc(prim.attributes.POSITION), rig.bind_vertices.float().numpy())
    np.testing.assert_array_equal(acc(prim.indices).reshape(-1, 3), rig.faces.numpy())
    joints = acc(prim.attributes.JOINTS_0).astype(np.int64)
    weights = acc(prim.attributes.WEIGHTS_0).astype(np.float64)
    dense = sparse_to_dense(torch.from_numpy(joints), torch.from_numpy(weights), B)
    want = sparse_to_dense(rig.weight_indices, rig.weight_values, B)
    torch.testing.assert_close(dense, want, rtol=0, atol=1e-6)
    # normals: unit, pointing like the face normals
    n = acc(prim.attributes.NORMAL)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-6)


def test_read_rig_glb_matches_rig(tmp_path):
    rig = make_rig(K=6, H=2)
    path, _, _ = write(tmp_path, rig)
    d = read_rig_glb(path)
    sk = rig.skeleton
    assert d["joint_names"] == sk.names and d["helper_names"] == rig.helper_names
    np.testing.assert_array_equal(d["parents"], sk.parents.numpy())
    np.testing.assert_array_equal(d["helper_parents"], rig.helper_parents.numpy())
    for key, want in [
        ("rest_translations", sk.rest_translations), ("rest_rotations", sk.rest_rotations),
        ("rest_scales", sk.rest_scales), ("helper_rest_translation", rig.helper_rest_translation),
        ("helper_rest_rotation", rig.helper_rest_rotation), ("helper_rest_scale", rig.helper_rest_scale),
        ("root_transform", sk.root_transform), ("mesh_transform", rig.mesh_transform),
        ("inverse_bind", torch.cat([rig.inverse_bind, rig.helper_inverse_bind()])),
        ("bind_vertices", rig.bind_vertices),
    ]:  # fmt: skip
        np.testing.assert_allclose(d[key], want.numpy(), rtol=1e-6, atol=1e-6, err_msg=key)
    np.testing.assert_array_equal(d["faces"], rig.faces.numpy())
    assert d["weight_indices"].shape == (32, 8)
    dense = sparse_to_dense(torch.from_numpy(d["weight_indices"]), torch.from_numpy(d["weight_values"]), 6)
    torch.testing.assert_close(dense, sparse_to_dense(rig.weight_indices, rig.weight_values, 6), rtol=0, atol=1e-6)


# --------------------------------------------------------------------------- consumer rules on the bytes
@pytest.mark.parametrize("K,H", CASES)
def test_consumer_rules_on_written_bytes(tmp_path, caplog, K, H):
    rig = make_rig(K=K, H=H)
    with caplog.at_level(logging.WARNING, logger="torchrig.export.gltf"):
        path = tmp_path / "rig.glb"
        notes = write_rig_glb(path, rig)
    doc, blob = parse_glb(path.read_bytes())
    B = 4 + H
    skin = doc["skins"][0]
    # IBMs: one per skin joint, float32 MAT4, last row exactly 0 0 0 1, view without byteStride/target
    acc = doc["accessors"][skin["inverseBindMatrices"]]
    assert acc["count"] == B == len(skin["joints"]) and acc["type"] == "MAT4" and acc["componentType"] == 5126
    view = doc["bufferViews"][acc["bufferView"]]
    assert "byteStride" not in view and "target" not in view
    ibm = raw_accessor(doc, blob, skin["inverseBindMatrices"]).reshape(B, 4, 4).transpose(0, 2, 1)
    assert (ibm[:, 3, :] == np.array([0, 0, 0, 1], np.float32)).all()
    # aligned: every view and accessor offset on 4 bytes, and on its component size
    for v in doc["bufferViews"]:
        assert v.get("byteOffset", 0) % 4 == 0 and v["byteOffset"] + v["byteLength"] <= len(blob)
    for a in doc["accessors"]:
        off = doc["bufferViews"][a["bufferView"]].get("byteOffset", 0) + a.get("byteOffset", 0)
        assert off % 4 == 0
    # one common root: every skin joint under skin.skeleton, which is a scene root
    scene = doc["scenes"][doc["scene"]]["nodes"]
    assert skin["skeleton"] in scene
    assert set(skin["joints"]) <= descendants(doc, skin["skeleton"])
    np.testing.assert_allclose(node_matrix(doc["nodes"][skin["skeleton"]]), rig.skeleton.root_transform, atol=1e-12)
    # the skinned mesh node: a scene root (under no joint) carrying mesh_transform
    mesh_nodes = [i for i, n in enumerate(doc["nodes"]) if "mesh" in n]
    assert len(mesh_nodes) == 1 and doc["nodes"][mesh_nodes[0]]["skin"] == 0 and mesh_nodes[0] in scene
    assert not any(mesh_nodes[0] in descendants(doc, j) for j in skin["joints"])
    np.testing.assert_allclose(node_matrix(doc["nodes"][mesh_nodes[0]]), rig.mesh_transform, atol=1e-12)
    # weights: JOINTS_n/WEIGHTS_n sets, UNSIGNED_BYTE indices, non-negative, float32 sums of one, padding (0, 0)
    attrs = doc["meshes"][0]["primitives"][0]["attributes"]
    sets = 2 if K > 4 else 1
    assert sorted(k for k in attrs if k.startswith(("JOINTS", "WEIGHTS"))) == sorted(
        [f"JOINTS_{n}" for n in range(sets)] + [f"WEIGHTS_{n}" for n in range(sets)]
    )
    assert all(doc["accessors"][attrs[f"JOINTS_{n}"]]["componentType"] == 5121 for n in range(sets))
    joints = np.concatenate([raw_accessor(doc, blob, attrs[f"JOINTS_{n}"]) for n in range(sets)], 1)
    weights = np.concatenate([raw_accessor(doc, blob, attrs[f"WEIGHTS_{n}"]) for n in range(sets)], 1)
    assert weights.dtype == np.float32 and (weights >= 0).all()
    assert np.abs(weights.astype(np.float64).sum(1) - 1).max() <= 2**-25  # half an ulp below 1
    assert np.abs(weights.sum(1, dtype=np.float32) - np.float32(1)).max() <= 2e-7
    assert (joints[weights == 0] == 0).all() and (joints < B).all()
    assert (np.diff(weights, axis=1) <= 0).all()  # strongest first: JOINTS_0 holds the top four
    assert (weights[1] > 0).sum() == min(K, B) - 1 and (weights[0] > 0).sum() <= K - 1  # dropped slot, merged dup
    # POSITION min/max are the stored float32 values, exactly
    pos_acc = doc["accessors"][attrs["POSITION"]]
    pos = raw_accessor(doc, blob, attrs["POSITION"])
    assert pos_acc["min"] == pos.min(0).tolist() and pos_acc["max"] == pos.max(0).tolist()
    # K > 4: logged and returned (for rig.json); K <= 4: silent
    assert bool(notes) == (K > 4) and any("JOINTS_1" in r.getMessage() for r in caplog.records) == (K > 4)


def test_many_bones_use_unsigned_short_joints(tmp_path):
    H = 260
    base = make_rig(K=4, H=0)
    rig = ConvertedRig(
        base.mesh,
        torch.randint(0, 4 + H, (32, 4), generator=torch.Generator().manual_seed(3)), torch.full((32, 4), 0.25),
        helper_parents=torch.arange(H) % 4,
    )  # fmt: skip
    path, doc, blob = write(tmp_path, rig)
    attrs = doc["meshes"][0]["primitives"][0]["attributes"]
    assert doc["accessors"][attrs["JOINTS_0"]]["componentType"] == 5123
    assert len(doc["skins"][0]["joints"]) == 4 + H
    dense = sparse_to_dense(
        torch.from_numpy(raw_accessor(doc, blob, attrs["JOINTS_0"]).astype(np.int64)),
        torch.from_numpy(raw_accessor(doc, blob, attrs["WEIGHTS_0"]).astype(np.float64)),
        4 + H,
    )
    torch.testing.assert_close(dense, sparse_to_dense(rig.weight_indices, rig.weight_values.double(), 4 + H))
    require_validator()
    assert validate_file(path)["issues"]["numErrors"] == 0


def test_skin_weights_normalise_in_float32():
    idx = np.array([[2, 2, 0, 5], [1, 3, 4, 0], [0, 1, 2, 3], [7, 7, 7, 7]] + [[0, 1, 2, 3]] * 50)
    rng = np.random.default_rng(0)
    w = np.concatenate([[[0.2, 0.3, 0.0, 0.5], [1.0, 1.0, 1.0, 0.0], [1e-30, 1.0, 2.0, 3.0], [0.1, 0.1, 0.1, 0.1]],
                        rng.random((50, 4)) * 7])  # fmt: skip
    joints, weights = gltf_skin_weights(idx, w, 8)
    assert joints.dtype == np.uint8 and weights.dtype == np.float32
    np.testing.assert_array_equal(joints[0], [2, 5, 0, 0])  # duplicate merged, zero slot -> (0, 0)
    np.testing.assert_allclose(weights[0], [0.5, 0.5, 0, 0])
    np.testing.assert_array_equal(joints[3], [7, 0, 0, 0])
    assert weights[3, 0] == 1.0
    assert np.abs(weights.astype(np.float64).sum(1) - 1).max() <= 2**-25  # half an ulp below 1
    dense = sparse_to_dense(torch.from_numpy(joints.astype(np.int64)), torch.from_numpy(weights.astype(np.float64)), 8)
    want = sparse_to_dense(torch.from_numpy(idx), torch.from_numpy(w / w.sum(1, keepdims=True)), 8)
    torch.testing.assert_close(dense, want, rtol=0, atol=1e-6)
    j6, w6 = gltf_skin_weights(np.zeros((3, 6), dtype=np.int64) + np.arange(6), np.ones((3, 6)), 6)
    assert j6.shape == w6.shape == (3, 8) and (w6[:, 6:] == 0).all() and (j6[:, 6:] == 0).all()
    with pytest.raises(ValueError, match="negative weight"):
        gltf_skin_weights(idx[:1], np.array([[0.5, 0.6, -0.1, 0.0]]), 8)
    with pytest.raises(ValueError, match="no positive weight"):
        gltf_skin_weights(idx[:1], np.zeros((1, 4)), 8)
    with pytest.raises(ValueError, match=r"\[0, 4\)"):
        gltf_skin_weights(idx[:1], w[:1], 4)


# --------------------------------------------------------------------------- Khronos glTF Validator
@pytest.mark.parametrize("K,H", CASES)
def test_khronos_validator_reports_no_errors(tmp_path, K, H):
    require_validator()
    path, _, _ = write(tmp_path, make_rig(K=K, H=H))
    report = validate_file(path)
    assert report["issues"]["numErrors"] == 0, messages(report, 0)
    # the only warning allowed: glTF ignores a skinned mesh node's own transform (the rig has one)
    assert {m["code"] for m in messages(report, 1)} <= {"NODE_SKINNED_MESH_LOCAL_TRANSFORMS"}
    assert report["info"]["animationCount"] == 0 and report["info"]["maxInfluences"] == (8 if K > 4 else 4)


def test_khronos_validator_no_warnings_without_mesh_transform(tmp_path):
    require_validator()
    path, _, _ = write(tmp_path, make_rig(K=4, H=2, transforms=False))
    report = validate_file(path)
    assert report["issues"]["numErrors"] == 0 and report["issues"]["numWarnings"] == 0, messages(report)


# --------------------------------------------------------------------------- animations


def test_animation_bakes_channels_that_validate(tmp_path):
    rig = make_rig(K=4, H=2)
    clip = make_clip(rig)
    path, doc, blob = write(tmp_path, rig, animations={"wave": clip})
    J, H = 4, 2
    (anim,) = doc["animations"]
    assert anim["name"] == "wave" and len(anim["channels"]) == J + 3 * H
    targets = {(c["target"]["node"], c["target"]["path"]): anim["samplers"][c["sampler"]] for c in anim["channels"]}
    assert {p for (n, p) in targets if n < J} == {"rotation"}
    for key, p in [("helper_translation", "translation"), ("helper_rotation", "rotation"), ("helper_scale", "scale")]:
        for h in range(H):
            smp = targets[(J + h, p)]
            assert smp["interpolation"] == "LINEAR"
            np.testing.assert_array_equal(raw_accessor(doc, blob, smp["input"])[:, 0], clip["times"].numpy())
            got = raw_accessor(doc, blob, smp["output"]).astype(np.float64)
            want = clip[key][:, h].numpy()
            if p == "rotation":  # the writer may flip signs to keep consecutive keys in one hemisphere
                np.testing.assert_allclose(np.abs((got * want).sum(-1)), 1.0, atol=1e-6)
            else:
                np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)
    for j in range(J):
        got = raw_accessor(doc, blob, targets[(j, "rotation")]["output"]).astype(np.float64)
        np.testing.assert_allclose(np.abs((got * clip["rotations"][:, j].numpy()).sum(-1)), 1.0, atol=1e-6)
        assert ((got[1:] * got[:-1]).sum(-1) >= 0).all()  # short-way slerp between keys
    back = read_rig_glb(path)["animations"]["wave"]
    np.testing.assert_allclose(back["helper_scale"], clip["helper_scale"].numpy(), rtol=1e-6)
    require_validator()
    report = validate_file(path)
    assert report["issues"]["numErrors"] == 0, messages(report, 0)
    assert report["info"]["animationCount"] == 1


def test_bad_animation_is_refused_and_leaves_old_file(tmp_path):
    rig = make_rig(K=4, H=2)
    path, _, _ = write(tmp_path, rig)
    before = path.read_bytes()
    clip = make_clip(rig)
    bad_times = dict(clip, times=torch.tensor([0.0, 0.5, 0.5, 0.7, 1.0]))
    with pytest.raises(ValueError, match="strictly increasing"):
        write_rig_glb(path, rig, animations={"a": bad_times})
    with pytest.raises(ValueError, match=r"helper_scale: expected shape \(5, 2, 3\)"):
        write_rig_glb(path, rig, animations={"a": dict(clip, helper_scale=torch.ones(5, 3, 3))})
    with pytest.raises(ValueError, match="missing 'helper_rotation'"):
        write_rig_glb(path, rig, animations={"a": {k: v for k, v in clip.items() if k != "helper_rotation"}})
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["rig.glb"]


# --------------------------------------------------------------------------- rig.json and the export directory
def test_rig_json_keys(tmp_path):
    rig = make_rig(K=6, H=2)
    onnx_path = tmp_path / "controller.onnx"
    export_tiny(TinyController(rig), onnx_path)
    content = write_rig_json(tmp_path / "rig.json", rig, onnx_path, "m", {"kind": "demo", "name": "t"}, 6)
    on_disk = json.loads((tmp_path / "rig.json").read_text())
    assert on_disk == content and tuple(on_disk) == RIG_JSON_KEYS
    assert on_disk["joint_names"] == ["hips", "spine", "head", "arm"]
    assert on_disk["helper_names"] == ["helper_0", "helper_1"] and on_disk["helper_parents"] == ["spine", "arm"]
    assert on_disk["max_influences"] == 6 and on_disk["units"] == "m" and on_disk["source"]["name"] == "t"
    assert any("JOINTS_1" in w for w in on_disk["warnings"])
    ins, outs = on_disk["onnx"]["inputs"], on_disk["onnx"]["outputs"]
    assert [(d["name"], d["dtype"], d["shape"][1:]) for d in ins] == [("rotations", "float32", [4, 4])]
    assert [d["name"] for d in outs] == OUTPUTS and isinstance(ins[0]["shape"][0], str)
    assert write_rig_json(tmp_path / "r4.json", make_rig(K=4), read_onnx_io(onnx_path), "m", {}, 4)["warnings"] == []


def test_onnx_contract_check():
    outputs = [{"name": n, "dtype": "float32", "shape": ["N", 2, c]} for n, c in zip(OUTPUTS, (3, 4, 3), strict=True)]
    good = {"inputs": [{"name": "rotations", "dtype": "float32", "shape": ["N", 4, 4]}], "outputs": outputs}
    check_onnx_contract(good, 4, 2)
    with pytest.raises(ValueError, match=r"'rotations' must be float32 \(N, 5, 4\)"):
        check_onnx_contract(good, 5, 2)
    with pytest.raises(ValueError, match="helper_translation"):
        check_onnx_contract(good, 4, 3)
    static = {"inputs": [dict(good["inputs"][0], shape=[1, 4, 4])], "outputs": good["outputs"]}
    with pytest.raises(ValueError, match="dynamic N"):
        check_onnx_contract(static, 4, 2)


def test_write_export_directory(tmp_path):
    rig = make_rig(K=4, H=2)
    out = tmp_path / "run" / "export"
    clip = make_clip(rig)
    rot_only = {"times": clip["times"], "rotations": clip["rotations"]}
    paths = write_export(
        out, rig, TinyController(rig), {"kind": "test"}, "m", {"walk": rot_only}, export_onnx=export_tiny
    )
    assert paths == {"glb": out / "rig.glb", "onnx": out / "controller.onnx", "json": out / "rig.json"}
    assert sorted(p.name for p in out.iterdir()) == ["controller.onnx", "rig.glb", "rig.json"]
    assert sorted(p.name for p in out.parent.iterdir()) == ["export"]  # no temporary dirs left
    meta = json.loads(paths["json"].read_text())
    assert tuple(meta) == RIG_JSON_KEYS and meta["units"] == "m"
    # the clip's helper tracks come from the exported controller
    baked = read_rig_glb(paths["glb"])["animations"]["walk"]
    with torch.no_grad():
        t, q, s = TinyController(rig)(clip["rotations"])
    np.testing.assert_allclose(baked["helper_translation"], t.numpy(), atol=1e-5)
    np.testing.assert_allclose(baked["helper_scale"], s.numpy(), atol=1e-5)
    # a failing re-export leaves the previous export as it was, and no temporary dirs
    before = {p.name: p.read_bytes() for p in out.iterdir()}

    def broken(module, path):
        Path(path).write_bytes(b"half an onnx file")
        raise RuntimeError("exporter crashed")

    with pytest.raises(RuntimeError, match="exporter crashed"):
        write_export(out, rig, TinyController(rig), {"kind": "test"}, export_onnx=broken)
    with pytest.raises(ValueError, match="helper_translation"):  # a controller for another helper count
        write_export(out, rig, TinyController(make_rig(H=1)), {"kind": "test"}, export_onnx=export_tiny)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert sorted(p.name for p in out.parent.iterdir()) == ["export"]
    # a successful re-export replaces the directory whole
    write_export(out, make_rig(K=6, H=2), TinyController(rig), {"kind": "again"}, export_onnx=export_tiny)
    assert json.loads(paths["json"].read_text())["source"] == {"kind": "again"}
    assert sorted(p.name for p in out.parent.iterdir()) == ["export"]


def test_write_export_verifies_files_against_rig(tmp_path, monkeypatch):
    rig = make_rig(K=4, H=2)
    other = make_rig(K=4, H=2, seed=5)  # same structure, other weights: files that disagree with `rig`
    real = bundle_mod.write_rig_glb
    monkeypatch.setattr(bundle_mod, "write_rig_glb", lambda path, _rig, anim=None, **kw: real(path, other, anim, **kw))
    with pytest.raises(RuntimeError, match="disagree with the in-memory rig"):
        write_export(tmp_path / "export", rig, TinyController(rig), {}, export_onnx=export_tiny)
    assert not (tmp_path / "export").exists() and list(tmp_path.iterdir()) == []
