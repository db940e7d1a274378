"""Blender as the source rig: rigs built in Blender in code, read back, evaluated by Blender, converted.

Needs Blender's Python module (the extra ``torchrig[blender]``: ``bpy==5.0.1``). Without it the module is skipped,
saying so, except under ``CI=true``, where a missing bpy is a failure.
"""

from __future__ import annotations

import copy
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from torchrig.io import blender as io_blender
from torchrig.io.blender import BlenderError

try:
    bpy = io_blender.import_bpy()
except BlenderError as e:
    if os.environ.get("CI") == "true":
        raise
    pytest.skip(f"Blender tests skipped: {e}", allow_module_level=True)

from torchrig.config import load_config  # noqa: E402
from torchrig.deformers.blender import load_blender  # noqa: E402
from torchrig.deformers.skinned import DQSDeformer, LBSDeformer  # noqa: E402
from torchrig.io.blender_build import DrivenShapeKey, build_blend  # noqa: E402
from torchrig.pipeline import convert, report_from_run  # noqa: E402
from torchrig.runtime import RuntimeRig  # noqa: E402
from torchrig.sampling import random_poses  # noqa: E402

ROOT = Path(__file__).resolve().parents[1].parent
BONES = ["root", "upper", "lower"]


def tube(rings: int = 12, levels: int = 25, length: float = 3.0, radius: float = 0.3):
    """A closed-sided tube along +z: ``(V, 3)`` vertices, quads, three bones one unit long, dense weights."""
    z = np.linspace(0, length, levels)
    a = 2 * np.pi * np.arange(rings) / rings
    v = np.stack(np.broadcast_arrays(radius * np.cos(a)[None], radius * np.sin(a)[None], z[:, None]), -1)
    v = v.reshape(-1, 3)
    faces = [(i * rings + k, i * rings + (k + 1) % rings, (i + 1) * rings + (k + 1) % rings, (i + 1) * rings + k)
             for i in range(levels - 1) for k in range(rings)]  # fmt: skip
    w = np.clip(1 - np.abs(v[:, 2:3] - (np.arange(3) + 0.5)), 0, None)
    w /= w.sum(1, keepdims=True)
    heads = np.array([[0.0, 0, 0], [0, 0, 1], [0, 0, 2]])
    return v, faces, heads, heads + [0, 0, 1], w


def bend_clip(frames: int = 12) -> np.ndarray:
    """``(T, 3, 4)`` pose-bone rotations: the middle bone bends about x up to 1.2 rad."""
    clip = np.tile([0.0, 0, 0, 1], (frames, 3, 1))
    a = np.linspace(0, 1.2, frames)
    clip[:, 1] = np.stack([np.sin(a / 2), 0 * a, 0 * a, np.cos(a / 2)], -1)
    return clip


def build(path: Path, **kwargs) -> Path:
    v, faces, heads, tails, w = tube()
    return build_blend(path, vertices=v, faces=faces, bone_names=BONES, heads=heads, tails=tails, parents=[-1, 0, 1],
                       weights=w, actions={"bend": bend_clip()}, **kwargs)  # fmt: skip


def bulge(v: np.ndarray) -> np.ndarray:
    """Radial offsets around the elbow (z = 1): the driven corrective's shape."""
    out = np.zeros_like(v)
    out[:, :2] = v[:, :2] * 0.4 * np.exp(-(((v[:, 2] - 1.0) / 0.3) ** 2))[:, None]
    return out


@pytest.fixture(scope="module")
def rigs(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("blender_rigs")
    v = tube()[0]
    return {
        "dqs": build(d / "dqs.blend", preserve_volume=True),
        "smooth": build(d / "smooth.blend", corrective_smooth=8),
        "driven": build(d / "driven.blend", shape_key=DrivenShapeKey("upper", bulge(v), "X", 1.0)),
    }


def _edit(src: Path, dst: Path, fn) -> Path:
    """Open ``src`` in Blender, apply ``fn(bpy)``, save as ``dst``."""
    io_blender._OPEN["key"] = None
    with io_blender.quiet():
        bpy.ops.wm.open_mainfile(filepath=str(src))
        fn(bpy)
        bpy.ops.wm.save_as_mainfile(filepath=str(dst))
    return dst


# ---------------------------------------------------------------------------------------------- reading
def test_skeleton_weights_faces_and_clips_come_from_the_file(rigs):
    d = load_blender(rigs["dqs"], dtype=torch.float64)
    v, faces, heads, _, w = tube()
    sk = d.skeleton
    assert sk.names == BONES and sk.parents.tolist() == [-1, 0, 1]
    # rest TRS from the bones' rest matrices: each joint's rest global sits at its bone's head
    g = sk.forward_kinematics(sk.rest_pose(1))[0]
    assert torch.allclose(g[:, :3, 3], torch.as_tensor(heads), atol=1e-6)
    # vertex order and positions as in the file; quads triangulated; weights as the vertex groups hold them
    assert torch.allclose(d.bind_vertices, torch.as_tensor(v), atol=1e-6)
    assert d.faces.shape == (2 * len(faces), 3)
    dense = torch.zeros(len(v), 3, dtype=torch.float64).scatter_add_(1, d.weight_indices, d.weight_values)
    assert torch.allclose(dense, torch.as_tensor(w), atol=1e-6)
    # the action, sampled once a frame: local rotation = rest * pose-bone rotation
    clip = d.animations["bend"]
    want = torch.as_tensor(bend_clip())
    assert clip.shape == want.shape
    got_rel = sk.relative_rotations(clip)
    assert torch.allclose(got_rel.abs(), want.abs(), atol=1e-6)
    assert torch.allclose(d.clip_times["bend"][1], torch.tensor(1 / 24, dtype=torch.float64))
    # rest pose: Blender's evaluation is the stored mesh
    assert torch.allclose(d.rest_vertices(), d.bind_vertices, atol=1e-6)


def test_clips_of_an_action_made_for_another_object_name_still_move_the_armature(rigs, tmp_path):
    def rename(b):
        arm = b.data.objects["rig"]
        arm.animation_data_clear()  # no memory of the slot it last used
        arm.name = "skeleton"  # and the action's slot keeps the old object name

    d = load_blender(_edit(rigs["dqs"], tmp_path / "renamed.blend", rename), dtype=torch.float64)
    got_rel = d.skeleton.relative_rotations(d.animations["bend"])
    assert torch.allclose(got_rel.abs(), torch.as_tensor(bend_clip()).abs(), atol=1e-6)


def test_blender_dqs_agrees_with_torchrig_dqs(rigs):
    """Preserve Volume is dual-quaternion skinning: Blender's and torchrig's agree to float32 precision on the
    same weights, while LBS is far off on the same poses."""
    d = load_blender(rigs["dqs"])
    poses = random_poses(d.skeleton, 24, seed=3)
    ours, lbs = DQSDeformer(d.mesh)(poses), LBSDeformer(d.mesh)(poses)
    theirs = d(poses)
    diag = d.bbox_diagonal()
    assert (theirs - ours).abs().max() < 1e-5 * diag
    assert (theirs - lbs).abs().max() > 0.01 * diag


def test_corrective_smooth_and_the_driven_shape_key_are_evaluated(rigs):
    d = load_blender(rigs["driven"])
    bent = d.skeleton.rest_pose(1)
    bent[0, 1] = torch.tensor([math.sin(0.3), 0, 0, math.cos(0.3)])  # +0.6 rad about x: the key is on
    lbs = LBSDeformer(d.mesh)
    gap = (d(bent) - lbs(bent)).abs().max()
    opposite = bent.clone()
    opposite[0, 1, 0] *= -1  # -0.6 rad: max(0, angle) keeps the key off, so Blender is plain LBS
    assert gap > 0.05 and (d(opposite) - lbs(opposite)).abs().max() < 1e-5
    s = load_blender(rigs["smooth"])
    assert (s(bent) - LBSDeformer(s.mesh)(bent)).abs().max() > 0.005


def test_a_deformer_reopens_its_file_after_another_was_opened(rigs):
    a = load_blender(rigs["dqs"])
    poses = random_poses(a.skeleton, 4, seed=1)
    first = a(poses)
    b = load_blender(rigs["driven"])  # the process's Blender now holds another file
    assert not torch.allclose(b(poses), first, atol=1e-4)
    assert torch.equal(a(poses), first)
    assert torch.equal(copy.deepcopy(a)(poses), first)  # a source holds names, not Blender objects


def test_an_fbx_enters_through_blenders_importer(rigs, tmp_path):
    fbx = tmp_path / "tube.fbx"

    def export(b):
        b.ops.export_scene.fbx(filepath=str(fbx), bake_anim=False, add_leaf_bones=False)

    _edit(rigs["dqs"], tmp_path / "copy.blend", export)
    d = load_blender(fbx)
    assert sorted(d.skeleton.names) == sorted(BONES) and d.num_vertices == 300
    assert torch.allclose(d.rest_vertices(), d.bind_vertices, atol=1e-4)
    bent = random_poses(d.skeleton, 2, seed=0)
    assert (d(bent) - d.bind_vertices).abs().max() > 0.05  # the armature deforms it


def test_a_glb_enters_through_blenders_importer():
    d = load_blender(ROOT / "tests" / "assets" / "RiggedSimple.glb")
    assert d.num_joints == 2 and d.num_vertices > 0
    poses = random_poses(d.skeleton, 3, seed=0)
    out = d(poses)
    assert out.shape == (3, d.num_vertices, 3) and torch.isfinite(out).all()
    assert not torch.allclose(out[0], out[1])


# ---------------------------------------------------------------------------------------------- errors
def test_what_cannot_be_a_source_is_refused_clearly(rigs, tmp_path):
    def no_armature(b):
        b.data.objects.remove(b.data.objects["rig"])

    with pytest.raises(BlenderError, match="no armature object"):
        load_blender(_edit(rigs["dqs"], tmp_path / "no_arm.blend", no_armature))

    def second_armature(b):
        b.context.scene.collection.objects.link(b.data.objects.new("rig2", b.data.armatures.new("rig2")))

    two = _edit(rigs["dqs"], tmp_path / "two.blend", second_armature)
    with pytest.raises(BlenderError, match=r"several armature objects \['rig', 'rig2'\].*source.armature"):
        load_blender(two)
    assert load_blender(two, armature="rig").num_joints == 3

    def subdivide(b):
        b.data.objects["rig_mesh"].modifiers.new("Subdiv", "SUBSURF")

    with pytest.raises(BlenderError, match=r"'rig_mesh'.*Subdiv \(SUBSURF\).*change the vertex count.*expected"):
        load_blender(_edit(rigs["dqs"], tmp_path / "subdiv.blend", subdivide))

    junk = tmp_path / "junk.blend"
    junk.write_bytes(b"not a blend file at all")
    with pytest.raises(BlenderError, match="junk.blend: Blender cannot read this file"):
        load_blender(junk)
    with pytest.raises(BlenderError, match="no mesh object"):
        load_blender(rigs["dqs"], mesh="body")


def test_the_files_own_scripts_never_run(rigs, tmp_path):
    ran = tmp_path / "ran.txt"

    def script(b):
        t = b.data.texts.new("rig_ui.py")
        t.write(f"import pathlib\npathlib.Path({str(ran)!r}).write_text('ran')\n")
        t.use_module = True  # a registered script: Blender runs it on load when auto-run is on

    scripted = _edit(rigs["dqs"], tmp_path / "scripted.blend", script)
    with pytest.warns(UserWarning, match="Python scripts were not run"):
        d = load_blender(scripted)
    assert d.num_joints == 3 and not ran.exists()


def test_without_bpy_the_error_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "bpy", None)  # import bpy raises ImportError
    with pytest.raises(BlenderError, match=r"pip install 'torchrig\[blender\]'"):
        io_blender.import_bpy()


def test_inspect_shows_what_a_blend_holds(rigs, capsys):
    from torchrig.cli import main

    assert main(["inspect", str(rigs["dqs"]), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    entry = info["skinned_mesh_nodes"][0]
    assert entry["node"] == "armature rig" and [j["name"] for j in entry["joints"]] == BONES
    assert entry["clips"][0]["name"] == "bend" and entry["clips"][0]["frames"] == 12 and entry["bind_equals_rest"]
    assert info["convert"] == {"meshes": [{"name": "rig_mesh", "vertices": 300, "faces": 576}], "vertices": 300,
                               "joints": 3}  # fmt: skip


def test_inspect_of_a_glb_with_moving_bones_prints_one_line_per_kind_of_warning(rigs, tmp_path):
    """A Mixamo-like glTF (Blender's exporter, the bones' translations animated) through ``torchrig inspect``: one
    console line for the repeated warning (inspect reads the file per mesh node and as a whole), with its count;
    each one in ``--log FILE``."""
    glb = tmp_path / "moving.glb"

    def export(b):
        arm = b.data.objects["rig"]
        arm.animation_data.action = b.data.actions["bend"]
        for f in (1, 12):
            for k, pb in enumerate(arm.pose.bones):
                pb.location = (0.0, 0.01 * f * (k + 1), 0.0)
                pb.keyframe_insert("location", frame=f)
        b.ops.export_scene.gltf(filepath=str(glb), export_animations=True)

    _edit(rigs["dqs"], tmp_path / "copy.blend", export)
    log = tmp_path / "inspect.log"
    r = subprocess.run([sys.executable, "-m", "torchrig.cli", "--log", str(log), "inspect", str(glb)],
                       capture_output=True, text=True, cwd=tmp_path, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr
    lines = [x for x in r.stderr.splitlines() if "translation channel" in x]
    assert len(lines) == 1 and "warning x" in lines[0] and "worst" in lines[0], r.stderr
    count = int(lines[0].split("warning x")[1].split(" ")[0])
    assert count >= 2 and "UserWarning: " not in r.stderr  # repeated, summarised, no echoed source lines
    assert sum("translation channel" in x for x in log.read_text().splitlines()) == count


def test_the_cli_reports_a_bad_blend_in_one_line(tmp_path):
    junk = tmp_path / "junk.blend"
    junk.write_bytes(b"garbage")
    r = subprocess.run([sys.executable, "-m", "torchrig.cli", "convert", str(junk), f"run.dir={tmp_path / 'r'}"],
                       capture_output=True, text=True, cwd=tmp_path, timeout=300)  # fmt: skip
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("error: ") and "Traceback" not in r.stderr
    assert "cannot read this file" in r.stderr


# ---------------------------------------------------------------------------------------------- conversion
SMALL = ["sampling.budget=60", "sampling.per_joint=8", "sampling.test_poses=16", "fit.max_helpers=2",
         "fit.max_rounds=8", "fit.max_rounds_per_helper=3", "refine.iterations=10", "run.progress=false",
         "evaluate.image=false"]  # fmt: skip


@pytest.mark.parametrize("kind", ["dqs", "smooth", "driven"])
def test_each_rig_converts_end_to_end_and_beats_lbs_only(rigs, kind, tmp_path, one_thread):
    extra = ["sampling.rom=clips"] if kind == "driven" else []  # the clips' range comes from the file's actions
    cfg = load_config(None, ["source.kind=blender", f"source.path={rigs[kind]}", *SMALL, *extra,
                             f"run.dir={tmp_path / kind}"])  # fmt: skip
    run = convert(cfg)
    m = json.loads((run / "metrics.json").read_text())
    assert m["helpers"] >= 1
    assert m["sets"]["test"]["rmse"] < m["baseline_lbs"]["test"]["rmse"]
    assert m["source"]["file"] == f"{kind}.blend" and "clip:bend" in m["sets"]
    rig = json.loads((run / "export" / "rig.json").read_text())
    assert rig["joint_names"] == BONES
    runtime = RuntimeRig(run / "export")  # the file's vertex order and positions
    assert np.allclose(runtime.bind_vertices, tube()[0], atol=1e-5)
    assert (run / "source" / f"{kind}.blend").is_file()
    assert "stage fit done" in (run / "convert.log").read_text()  # the run's log file
    if kind == "driven":
        limits = json.loads((run / "limits.json").read_text())
        assert limits["rom"] == "clips" and limits["clips"] == ["bend"]
        # the run re-evaluates from its own copy of the .blend (torchrig evaluate RUN_DIR)
        again, _ = report_from_run(run)
        assert again["test"]["rmse"] == pytest.approx(m["sets"]["test"]["rmse"], rel=1e-4)


# ---------------------------------------------------------------------------------------------- the benchmark's rigs
CESIUMMAN = Path("/work/shared/assets/CesiumMan.glb")


def test_the_benchmark_rig_script_builds_a_character_and_cesiumman(tmp_path):
    """scripts/build_blender_rigs.py on a small case: Blender's biped with Preserve Volume is the demo biped_dqs
    (same mesh, weights and clips, to float32 precision), and CesiumMan comes in through Blender's importer."""
    from script_loader import load_script

    from torchrig.demos import make_demo

    script = load_script("build_blender_rigs")
    only = ["biped_dqs", "cesiumman_pv_cs"] if CESIUMMAN.is_file() else ["biped_dqs"]
    cesium = CESIUMMAN if CESIUMMAN.is_file() else ROOT / "tests" / "assets" / "RiggedSimple.glb"
    assert script.main(["--out", str(tmp_path), "--only", *only, "--cesiumman", str(cesium)]) == 0
    biped, demo = load_blender(tmp_path / "biped_dqs.blend"), make_demo("biped_dqs")
    assert sorted(biped.skeleton.names) == sorted(demo.skeleton.names)  # in Blender's bone order (depth first)
    assert sorted(biped.animations) == sorted(demo.animations)
    clip = biped.animations["walk"][::4]
    assert (biped(clip) - demo(demo.animations["walk"][::4])).abs().max() < 1e-5 * demo.bbox_diagonal()
    if "cesiumman_pv_cs" in only:
        with pytest.warns(UserWarning, match="only their rotations are kept"):
            cm = load_blender(tmp_path / "cesiumman_pv_cs.blend")
        assert cm.num_joints == 19 and cm.num_vertices == 3273 and list(cm.animations) == ["Anim_0"]
        mods = _modifier_types(tmp_path / "cesiumman_pv_cs.blend")
        assert mods == ["ARMATURE", "CORRECTIVE_SMOOTH"]


def _modifier_types(path: Path) -> list[str]:
    out: list[str] = []
    _edit(
        path, path.with_name("copy.blend"), lambda b: out.extend(m.type for m in b.data.objects["Cesium_Man"].modifiers)
    )
    return out
