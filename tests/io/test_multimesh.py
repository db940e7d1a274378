"""Several skinned meshes on one skeleton (issue 12 item 2): read together, converted together (helpers shared),
every mesh exported in rig.glb on the one skin, the runtime deforming all of them, metrics per mesh and overall;
meshes on different skeletons refused with their names, or picked with ``source.mesh``.

The multi-mesh assets are built here from the shared ``RiggedSimple.glb``: a second mesh node on a second skin
(same joints, reversed order, bind matrices moved by a translation), two primitives on one mesh, a second node
of the same mesh with its own transform, and a mesh on another skeleton.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pygltflib
import pytest
import torch
from gltf_validator import messages, require_validator, validate_file

from torchrig.cli import main
from torchrig.config import SamplingConfig, SourceConfig
from torchrig.gltf.reader import GltfError
from torchrig.io.gltf import read_gltf
from torchrig.runtime import RuntimeRig, read_rig_glb

ROOT = Path(__file__).resolve().parents[1].parent
RIGGED = ROOT / "tests" / "assets" / "RiggedSimple.glb"
SMALL = ["sampling.budget=40", "sampling.per_joint=6", "sampling.test_poses=12", "fit.max_helpers=1",
         "fit.max_rounds=3", "fit.max_rounds_per_helper=2", "refine.iterations=5", "run.progress=false",
         "evaluate.image=false", "evaluate.baseline=false"]  # fmt: skip
OFFSET = np.array([0.0, 0.0, 3.0])  # the second skin's bind space is moved by this (asset units)


# ------------------------------------------------------------------------------------------ asset builders
class Asset:
    """RiggedSimple.glb loaded with pygltflib, accessors appended to its binary blob."""

    def __init__(self) -> None:
        self.g = pygltflib.GLTF2().load(str(RIGGED))
        self.blob = bytearray(self.g.binary_blob())

    def accessor(self, array: np.ndarray, ctype: int, kind: str) -> int:
        while len(self.blob) % 4:
            self.blob.append(0)
        data = np.ascontiguousarray(array).tobytes()
        self.g.bufferViews.append(pygltflib.BufferView(buffer=0, byteOffset=len(self.blob), byteLength=len(data)))
        self.blob += data
        acc = pygltflib.Accessor(bufferView=len(self.g.bufferViews) - 1, componentType=ctype, count=len(array),
                                 type=kind)  # fmt: skip
        if kind == "VEC3":
            acc.min, acc.max = array.min(0).tolist(), array.max(0).tolist()
        self.g.accessors.append(acc)
        return len(self.g.accessors) - 1

    def read(self, index: int) -> np.ndarray:
        a = self.g.accessors[index]
        v = self.g.bufferViews[a.bufferView]
        dt = {5126: np.float32, 5121: np.uint8, 5123: np.uint16, 5125: np.uint32}[a.componentType]
        n = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}[a.type]
        start = (v.byteOffset or 0) + (a.byteOffset or 0)
        stride = v.byteStride or n * np.dtype(dt).itemsize
        rows = [np.frombuffer(self.blob, dt, n, start + i * stride) for i in range(a.count)]
        return np.stack(rows)

    def add_node(self, node: pygltflib.Node, parent: int = 1) -> int:  # default parent: "Armature"
        self.g.nodes.append(node)
        self.g.nodes[parent].children.append(len(self.g.nodes) - 1)
        return len(self.g.nodes) - 1

    def save(self, path: Path) -> Path:
        self.g.buffers[0].byteLength = len(self.blob)
        self.g.set_binary_blob(bytes(self.blob))
        self.g.save_binary(str(path))
        return path


def two_skins(path: Path) -> Path:
    """A copy of the cylinder (mesh 1, node ``Cylinder.copy``) on skin 1: the same joints in reversed order,
    inverse bind matrices ``IBM_j @ T(OFFSET)`` (so its bind mesh sits ``-OFFSET`` away in bind space)."""
    a = Asset()
    prim = a.g.meshes[0].primitives[0]
    joints = a.read(prim.attributes.JOINTS_0).astype(np.uint8)
    weights = a.read(prim.attributes.WEIGHTS_0)
    ibm = a.read(a.g.skins[0].inverseBindMatrices).reshape(2, 4, 4).transpose(0, 2, 1).astype(np.float64)
    shift = np.eye(4)
    shift[:3, 3] = OFFSET
    own = (ibm @ shift)[::-1]  # skin 1 lists the joints reversed
    rev = np.where(weights > 0, 1 - joints, 0).astype(np.uint8)
    attrs = pygltflib.Attributes(
        POSITION=prim.attributes.POSITION,
        NORMAL=prim.attributes.NORMAL,
        JOINTS_0=a.accessor(rev, 5121, "VEC4"),
        WEIGHTS_0=prim.attributes.WEIGHTS_0,
    )
    copy = pygltflib.Primitive(attributes=attrs, indices=prim.indices)
    a.g.meshes.append(pygltflib.Mesh(name="CylinderCopy", primitives=[copy]))
    ibm_acc = a.accessor(own.transpose(0, 2, 1).reshape(2, 16).astype(np.float32), 5126, "MAT4")
    a.g.skins.append(pygltflib.Skin(joints=list(a.g.skins[0].joints[::-1]), inverseBindMatrices=ibm_acc))
    a.add_node(pygltflib.Node(name="Cylinder.copy", mesh=1, skin=1))
    return a.save(path)


def two_primitives(path: Path) -> Path:
    """Mesh 0 with a second primitive: the same cylinder, its positions moved by ``OFFSET``."""
    a = Asset()
    prim = a.g.meshes[0].primitives[0]
    pos = a.read(prim.attributes.POSITION) + OFFSET.astype(np.float32)
    attrs = pygltflib.Attributes(POSITION=a.accessor(pos, 5126, "VEC3"), JOINTS_0=prim.attributes.JOINTS_0,
                                 WEIGHTS_0=prim.attributes.WEIGHTS_0)  # fmt: skip
    a.g.meshes[0].primitives.append(pygltflib.Primitive(attributes=attrs, indices=prim.indices))
    return a.save(path)


def second_node(path: Path) -> Path:
    """A second node of mesh 0 on skin 0 with its own transform (glTF ignores it when skinning)."""
    a = Asset()
    a.add_node(pygltflib.Node(name="Cylinder.moved", mesh=0, skin=0, translation=[0.5, 0.0, 0.0], scale=[2, 2, 2]))
    return a.save(path)


def other_skeleton(path: Path) -> Path:
    """A prop on its own skeleton: node ``Prop`` (mesh 1) skinned to a new joint ``PropBone`` (skin 1)."""
    a = Asset()
    bone = a.add_node(pygltflib.Node(name="PropBone", translation=[2.0, 0.0, 0.0]))
    prim = a.g.meshes[0].primitives[0]
    V = a.g.accessors[prim.attributes.POSITION].count
    w = np.zeros((V, 4), np.float32)
    w[:, 0] = 1
    attrs = pygltflib.Attributes(POSITION=prim.attributes.POSITION, JOINTS_0=a.accessor(np.zeros((V, 4), np.uint8),
                                 5121, "VEC4"), WEIGHTS_0=a.accessor(w, 5126, "VEC4"))  # fmt: skip
    a.g.meshes.append(
        pygltflib.Mesh(name="PropMesh", primitives=[pygltflib.Primitive(attributes=attrs, indices=prim.indices)])
    )
    a.g.skins.append(pygltflib.Skin(name="PropRig", joints=[bone]))
    a.add_node(pygltflib.Node(name="Prop", mesh=1, skin=1))
    return a.save(path)


# ------------------------------------------------------------------------------------------ the reader
def test_two_skins_on_the_same_joints_map_to_one_joint_order_and_bind_space(tmp_path):
    path = two_skins(tmp_path / "two_skins.glb")
    both = read_gltf(path, dtype=torch.float64)
    assert [p.name for p in both.meshes] == ["Cylinder", "Cylinder.copy"]
    a, b = both.meshes
    assert (a.vertex_offset, b.vertex_offset) == (0, a.vertex_count) and b.face_offset == a.face_count
    assert both.skeleton.names == ["Bone", "Bone.001"]
    # each mesh read alone (its own skin the reference) deforms exactly as its range of the combined read
    poses = torch.cat([both.skeleton.rest_pose(1), both.animations["animation_0"][::10]])
    together = both.to_deformer("lbs").deform(poses)
    for part in both.meshes:
        alone = read_gltf(path, mesh=part.name, dtype=torch.float64)
        torch.testing.assert_close(together[:, part.vertices], alone.to_deformer("lbs").deform(poses))
    # IBM_own = IBM_ref @ T(OFFSET): the copy's bind vertices are the cylinder's moved by OFFSET
    torch.testing.assert_close(both.bind_vertices[b.vertices], both.bind_vertices[a.vertices] + torch.tensor(OFFSET))


def test_two_primitives_and_a_second_node_of_one_mesh(tmp_path):
    prims = read_gltf(two_primitives(tmp_path / "prims.glb"), dtype=torch.float64)
    (part,) = prims.meshes
    n = part.vertex_count // 2
    assert part.primitives == [(n, part.face_count // 2)] * 2
    assert int(prims.faces[part.face_count // 2 :].min()) >= n  # the second primitive's faces are offset
    moved = read_gltf(second_node(tmp_path / "node.glb"), dtype=torch.float64)
    assert [p.name for p in moved.meshes] == ["Cylinder", "Cylinder.moved"]
    assert not np.allclose(moved.meshes[1].transform, moved.meshes[0].transform)  # the node's own transform kept
    rest = moved.to_deformer("lbs").rest_vertices()  # common space: glTF skins G @ IBM @ v whatever the node
    torch.testing.assert_close(rest[moved.meshes[1].vertices], rest[moved.meshes[0].vertices])


@pytest.mark.filterwarnings("ignore:.*which is not a skin joint")  # the clip animates RiggedSimple's bones
def test_different_skeletons_are_refused_naming_meshes_and_skins_or_picked_with_source_mesh(tmp_path):
    path = other_skeleton(tmp_path / "prop.glb")
    with pytest.raises(GltfError, match=r"different skeletons.*\['Cylinder'\].*skin 0.*\['Prop'\].*'PropRig'.*"
                                        r"'PropBone'.*source\.mesh"):  # fmt: skip
        read_gltf(path)
    assert [p.name for p in read_gltf(path, mesh="Cylinder").meshes] == ["Cylinder"]
    assert read_gltf(path, mesh=["Prop"]).skeleton.names == ["PropBone"]
    with pytest.raises(GltfError, match="different skeletons"):
        read_gltf(path, mesh=["Cylinder", "Prop"])
    # the config accepts one name or a list
    assert SourceConfig(kind="gltf", path=str(path), mesh=["Cylinder"]).mesh == ["Cylinder"]


def test_skins_binding_shared_joints_in_different_poses_are_refused(tmp_path):
    a = Asset()
    prim = a.g.meshes[0].primitives[0]
    ibm = a.read(a.g.skins[0].inverseBindMatrices).reshape(2, 4, 4).transpose(0, 2, 1).astype(np.float64)
    ibm[1, :3, 3] += 1.0  # only joint 1 moves: no single bind-space map exists
    acc = a.accessor(ibm.transpose(0, 2, 1).reshape(2, 16).astype(np.float32), 5126, "MAT4")
    a.g.skins.append(pygltflib.Skin(joints=list(a.g.skins[0].joints), inverseBindMatrices=acc))
    a.g.meshes.append(pygltflib.Mesh(name="m1", primitives=[prim]))
    a.add_node(pygltflib.Node(name="Other", mesh=1, skin=1))
    with pytest.raises(GltfError, match="'Other'.*another pose"):
        read_gltf(a.save(tmp_path / "pose.glb"))


# ------------------------------------------------------------------------------------------ end to end
@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    """``torchrig convert ASSET.glb sampling.rom=clips`` on the two-skin asset, no config file."""
    tmp = tmp_path_factory.mktemp("multimesh")
    asset = two_skins(tmp / "two_skins.glb")
    run = tmp / "run"
    assert main(["convert", str(asset), "sampling.rom=clips", f"run.dir={run}", *SMALL]) == 0
    return asset, run


def test_cli_converts_a_two_mesh_asset_and_exports_both_meshes_on_one_skin(converted):
    asset, run = converted
    g = pygltflib.GLTF2().load(str(run / "export" / "rig.glb"))
    skinned = [n for n in g.nodes if n.mesh is not None]
    assert [n.name for n in skinned] == ["Cylinder", "Cylinder.copy"] and {n.skin for n in skinned} == {0}
    assert len(g.skins) == 1 and [m.name for m in g.meshes] == ["Cylinder", "CylinderCopy"]
    rig_json = json.loads((run / "export" / "rig.json").read_text())
    assert rig_json["meshes"] == ["Cylinder", "Cylinder.copy"]
    src = read_gltf(asset)
    back = read_rig_glb(run / "export" / "rig.glb")
    assert [m["vertex_count"] for m in back["meshes"]] == [p.vertex_count for p in src.meshes]
    np.testing.assert_allclose(back["bind_vertices"], src.bind_vertices.numpy(), atol=1e-6)
    np.testing.assert_array_equal(back["faces"], src.faces.numpy())
    assert json.loads((run / "limits.json").read_text())["rom"] == "clips"


def test_per_mesh_metrics_are_consistent_with_the_overall(converted):
    _, run = converted
    metrics = json.loads((run / "metrics.json").read_text())
    assert [m["name"] for m in metrics["meshes"]] == ["Cylinder", "Cylinder.copy"]
    for name, m in metrics["sets"].items():
        per = m["meshes"]
        assert list(per) == ["Cylinder", "Cylinder.copy"], name
        V = sum(p["vertices"] for p in per.values())
        assert V == metrics["num_vertices"]
        mean_sq = sum(p["vertices"] * p["rmse"] ** 2 for p in per.values()) / V  # overall RMSE² = weighted mean
        assert mean_sq == pytest.approx(m["rmse"] ** 2, rel=1e-9, abs=1e-30), name
        assert max(p["max"] for p in per.values()) == pytest.approx(m["max"], rel=1e-12), name
        assert all(p["poses"] == m["poses"] for p in per.values())
    assert "clip:animation_0" in metrics["sets"]


@pytest.mark.parametrize("build", [two_skins, second_node])
def test_runtime_reproduces_the_in_memory_rig_for_both_meshes(tmp_path, build):
    from torchrig import stages
    from torchrig.config import load_config
    from torchrig.stages import Converted, predict

    asset = build(tmp_path / "asset.glb")
    cfg = load_config(None, [f"source.path={asset}", "source.kind=gltf", "source.deformer=lbs", *SMALL[:5]])
    source = stages.load_source(cfg.source, dtype="float64")
    train = stages.sample_training(source, SamplingConfig(budget=40, per_joint=6), seed=0)
    fit = stages.fit(source, train, cfg.fit_config())
    module = stages.fit_controller(train.poses, source.skeleton, fit.rig, fit.motion, cfg.controller)
    stages.export(tmp_path / "export", source, Converted(fit.rig, module), cfg.export, "m")
    rt = RuntimeRig(tmp_path / "export")
    assert [m["name"] for m in rt.meshes] == [p.name for p in source.meshes] and fit.rig.num_helpers == 1
    assert len(rt.meshes) == 2
    poses = source.animations["animation_0"][::7]
    ref = predict(fit.rig, module, poses).numpy()
    got = rt.deform(poses.numpy())
    diag = source.bbox_diagonal()
    for m in rt.meshes:
        rows = slice(m["vertex_offset"], m["vertex_offset"] + m["vertex_count"])
        assert np.abs(got[:, rows] - ref[:, rows]).max() / diag < 1e-5, m["name"]
    # the in-memory table (the LBS-only baseline's) splits per mesh the same way as the runtime's
    sets = {"clip": (poses, source.deform(poses))}
    table = stages.error_table(Converted(fit.rig, module), sets, diag, rt.meshes)["clip"]
    runtime = stages.runtime_metrics(rt, sets, diag)["clip"]
    for name, m in table["meshes"].items():
        assert m["rmse"] == pytest.approx(runtime["meshes"][name]["rmse"], rel=1e-4, abs=1e-7 * diag)
    V = sum(m["vertices"] for m in table["meshes"].values())
    assert sum(m["vertices"] * m["rmse"] ** 2 for m in table["meshes"].values()) / V == pytest.approx(
        table["rmse"] ** 2
    )


def test_khronos_validator_accepts_the_multi_mesh_rig(converted):
    require_validator()
    _, run = converted
    report = validate_file(run / "export" / "rig.glb")
    assert report["issues"]["numErrors"] == 0, messages(report, 0)
    assert report["info"]["drawCallCount"] == 2


def test_two_primitive_asset_exports_one_mesh_with_two_primitives(tmp_path):
    from torchrig.export.gltf import write_rig_glb
    from torchrig.rig import ConvertedRig

    src = read_gltf(two_primitives(tmp_path / "prims.glb"), dtype=torch.float64)
    rig = ConvertedRig(src.mesh)  # the source's own skin: an LBS rig without helpers
    write_rig_glb(tmp_path / "rig.glb", rig, meshes=src.meshes)
    g = pygltflib.GLTF2().load(str(tmp_path / "rig.glb"))
    assert len(g.meshes) == 1 and len(g.meshes[0].primitives) == 2
    back = read_rig_glb(tmp_path / "rig.glb")
    assert back["meshes"][0]["primitives"] == src.meshes[0].primitives
    np.testing.assert_array_equal(back["faces"], src.faces.numpy())
    np.testing.assert_allclose(back["bind_vertices"], src.bind_vertices.numpy(), atol=1e-6)


def test_inspect_reports_each_mesh_and_what_converts_together(tmp_path, capsys):
    from torchrig.report.inspect import inspect_asset

    info = inspect_asset(two_skins(tmp_path / "two_skins.glb"))
    assert [e["node"] for e in info["skinned_mesh_nodes"]] == ["Cylinder", "Cylinder.copy"]
    assert all("error" not in e for e in info["skinned_mesh_nodes"])
    assert [m["name"] for m in info["convert"]["meshes"]] == ["Cylinder", "Cylinder.copy"]
    with pytest.warns(UserWarning, match="not a skin joint"):
        prop = inspect_asset(other_skeleton(tmp_path / "prop.glb"))
    assert "different skeletons" in prop["convert"]["error"]
    assert [e["node"] for e in prop["skinned_mesh_nodes"]] == ["Cylinder", "Prop"]
    assert main(["inspect", str(tmp_path / "two_skins.glb")]) == 0
    out = capsys.readouterr().out
    assert "converted together: 2 mesh(es) on 2 joints: 'Cylinder'" in out
    assert "skinned mesh node 'Cylinder.copy'" in out


def test_viewer_plays_the_two_mesh_rig(converted, tmp_path):
    """report/viewer.html on the two-mesh run in headless Chromium: no console errors, both skinned meshes loaded
    (the page checks their vertex total against the source's), the converted side moves with the frame."""
    import functools
    import http.server
    import os
    import shutil
    import subprocess
    import threading

    from browser import CHROMIUM, PLAYWRIGHT, QuietHandler, _silhouette

    if not Path(CHROMIUM).is_file():
        pytest.skip(f"SKIPPED: Chromium is not installed ({CHROMIUM} missing)")
    assert (PLAYWRIGHT / "playwright-core").is_dir() and shutil.which("node")
    _, run = converted
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(QuietHandler, directory=str(run)))
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    try:
        url = f"http://127.0.0.1:{httpd.server_address[1]}/report/viewer.html"
        env = {**os.environ, "NODE_PATH": str(PLAYWRIGHT), "CHROMIUM": CHROMIUM}
        r = subprocess.run(["node", str(ROOT / "tests" / "viewer_check.js"), url, str(tmp_path)],
                           capture_output=True, text=True, env=env, timeout=180)  # fmt: skip
    finally:
        httpd.shutdown()
        httpd.server_close()
    assert r.returncode == 0, r.stdout + r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["errors"] == [] and out["failed"] == [], out
    first, middle = (_silhouette(Path(p)) for p in out["shots"])
    assert first.sum() > 500 and middle.sum() > 500
    assert (first ^ middle).sum() / max(first.sum(), middle.sum()) > 0.2


def test_evaluate_a_moved_run_reports_per_mesh_metrics(converted, tmp_path, capsys):
    import shutil

    _, run = converted
    moved = tmp_path / "moved"
    shutil.copytree(run, moved)
    assert main(["evaluate", str(moved), "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    original = json.loads((run / "metrics.json").read_text())["sets"]
    for name in ("test", "clip:animation_0"):
        assert list(metrics[name]["meshes"]) == ["Cylinder", "Cylinder.copy"]
        for mesh, m in metrics[name]["meshes"].items():
            assert m["rmse"] == pytest.approx(original[name]["meshes"][mesh]["rmse"], rel=1e-6)


def test_source_mesh_override_takes_a_list():
    from torchrig.config import load_config

    cfg = load_config(None, ["source.kind=gltf", f"source.path={RIGGED}", "source.mesh=[Cylinder, Other]"])
    assert cfg.source.mesh == ["Cylinder", "Other"]
    assert load_config(None, ["source.kind=gltf", f"source.path={RIGGED}", "source.mesh=Cylinder"]).source.mesh == (
        "Cylinder"
    )
