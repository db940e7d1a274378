"""A glTF whose bind pose is not its rest pose (the Mixamo / Blender / Maya layout) converts like its bind = rest
twin: the mesh is re-bound at the rest pose on load, so the fit, the baselines, the evaluation and the export start
from the rest mesh a viewer renders. The asset is ``CesiumMan.glb`` transformed in code (tests/bind_rest_asset.py:
a scaled, rotated parent node, ``POSITION`` in another frame, three joints bound off their rest).

Also here: the sanity guards (a source whose bind mesh is not its rest mesh, targets the skeleton cannot explain:
exit 2, no run directory) and ``sampling.budget: auto``.
"""

from __future__ import annotations

import functools
import http.server
import json
import os
import shutil
import subprocess
import threading
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from bind_rest_asset import CESIUM_MAN, FRAME_SCALE, OFF_REST, bind_not_rest

import torchrig.io.gltf as gltf_reader
from torchrig import stages
from torchrig.cli import main
from torchrig.config import load_config
from torchrig.controller import ControllerConfig
from torchrig.controller.features import num_features
from torchrig.io._gltf_rebind import Rebind
from torchrig.io.gltf import load_gltf, read_gltf
from torchrig.rig_glb import read_rig_glb
from torchrig.runtime import RuntimeRig
from torchrig.sampling.config import AUTO_BUDGET_MIN, SamplingConfig

ROOT = Path(__file__).resolve().parents[1].parent
CHROMIUM = os.environ.get("CHROMIUM", "/usr/bin/chromium")
PLAYWRIGHT = ROOT / ".playwright" / "node_modules"
VENDOR = ROOT / "torchrig" / "report" / "vendor" / "three-viewer.min.js"
# DQS (so the errors are not rounding noise), 19 joints: a degree-1 controller keeps the budget small
SMALL = ["source.deformer=dqs", "sampling.budget=80", "sampling.per_joint=6", "sampling.test_poses=20",
         "controller.degree=1", "fit.max_helpers=1", "fit.max_rounds=4", "fit.max_rounds_per_helper=2",
         "refine.iterations=5", "run.progress=false", "evaluate.image=false"]  # fmt: skip


def _read(path: Path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the transformed asset's joint-by-joint bind is warned about
        return read_gltf(path, dtype=torch.float64)


@pytest.fixture(scope="module")
def asset(tmp_path_factory) -> Path:
    return bind_not_rest(tmp_path_factory.mktemp("bind_rest") / "CesiumMan_bind_not_rest.glb")


# ------------------------------------------------------------------------------------------------- reading
def test_the_asset_really_is_bound_off_its_rest_in_another_frame(asset):
    src = _read(asset)
    stored = src.stored_mesh
    m = src.to_deformer("lbs").skin_transforms(src.skeleton.rest_pose(1))[0]  # re-bound: identity at rest
    torch.testing.assert_close(m, torch.eye(4, dtype=m.dtype).expand_as(m), atol=1e-9, rtol=0)
    # as stored: the rest skinning matrices inv(W_mesh) G_j IBM_j scale by FRAME_SCALE and rotate joint by joint
    n = stored.mesh_inverse @ src.skeleton.rest_globals() @ stored.inverse_bind
    scale = torch.linalg.det(n[:, :3, :3]).abs() ** (1 / 3)
    torch.testing.assert_close(scale, torch.full_like(scale, FRAME_SCALE), rtol=1e-5, atol=0)
    rot = n[:, :3, :3] / scale[:, None, None]
    angle = torch.acos(((rot[0].T @ rot).diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1).rad2deg()
    assert (angle > 10).sum() == len(OFF_REST)  # the joints bound off their rest
    assert float(src.mesh_transform[:3, :3].det().abs() ** (1 / 3)) == pytest.approx(0.0012, rel=1e-6)
    span = stored.bind_vertices.max(0).values - stored.bind_vertices.min(0).values
    assert src.rebind.rebound and float(span.max()) < 0.01 < src.rebind.diagonal  # POSITION: ~0.0015 across
    assert src.rebind.spread_max > 1e-2 * src.rebind.diagonal  # bound joint by joint: the spread is reported
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        read_gltf(asset)
    assert any("joint by joint" in str(w.message) for w in caught)


def test_rebound_asset_is_the_original_rest_binding(asset):
    """Re-bound at rest, the transformed asset is CesiumMan again: bind vertices, bind matrices (up to float32),
    joint names and order, vertex order, faces and weights; its DQS and LBS deform the clip like the original."""
    a, b = _read(CESIUM_MAN), _read(asset)
    diag = a.rebind.diagonal
    assert b.skeleton.names == a.skeleton.names and b.skin_joint_order == a.skin_joint_order
    torch.testing.assert_close(b.bind_vertices, a.bind_vertices, atol=1e-6 * diag, rtol=0)
    torch.testing.assert_close(b.inverse_bind, a.inverse_bind, atol=1e-5, rtol=0)
    assert torch.equal(b.faces, a.faces) and torch.equal(b.weight_indices, a.weight_indices)
    clip = a.animations["animation_0"]
    for kind in ("lbs", "dqs"):
        da, db = a.to_deformer(kind), b.to_deformer(kind)
        torch.testing.assert_close(db(clip), da(clip), atol=1e-6 * diag, rtol=0)
        assert db.bbox_diagonal() == pytest.approx(da.bbox_diagonal(), rel=1e-6)


def test_two_skins_on_one_joint_list_read_as_the_original_twice(tmp_path):
    """A second mesh node on a second skin (the same joints reversed, bound ``IBM_ref @ D``), beside the scaled,
    rotated ``Character`` node: both meshes re-bound at rest are the original rest mesh, deformed like it."""
    a = _read(CESIUM_MAN)
    b = _read(bind_not_rest(tmp_path / "two_skins.glb", second_skin=True))
    assert [p.name for p in b.meshes] == ["Cesium_Man", "Cesium_Man.copy"] and b.skeleton.names == a.skeleton.names
    V, diag = a.bind_vertices.shape[0], a.rebind.diagonal
    for part in (b.bind_vertices[:V], b.bind_vertices[V:]):
        torch.testing.assert_close(part, a.bind_vertices, atol=1e-6 * diag, rtol=0)
    torch.testing.assert_close(b.weight_indices[V:], b.weight_indices[:V], atol=0, rtol=0)  # remapped to one order
    clip = a.animations["animation_0"][::6]
    want = a.to_deformer("dqs")(clip)
    got = b.to_deformer("dqs")(clip)
    torch.testing.assert_close(got[:, :V], want, atol=1e-6 * diag, rtol=0)
    torch.testing.assert_close(got[:, V:], want, atol=1e-6 * diag, rtol=0)


def test_inspect_says_bind_is_not_rest_and_what_converts(asset, capsys):
    assert main(["inspect", str(asset)]) == 0
    text = capsys.readouterr().out
    assert "bind pose equals rest pose: no" in text
    assert "converted re-bound at the rest pose: equal to the asset at rest, up to" in text
    assert main(["inspect", str(ROOT / "tests" / "assets" / "RiggedSimple.glb")]) == 0
    assert "converted re-bound at the rest pose: equal to the asset's skinning in every pose" in capsys.readouterr().out


# ---------------------------------------------------------------------------------------------- conversion
@pytest.fixture(scope="module")
def runs(asset, tmp_path_factory):
    """``torchrig convert`` of the original and of the transformed asset, the same small DQS settings."""
    tmp = tmp_path_factory.mktemp("bind_rest_runs")
    out = {}
    for name, path in (("original", CESIUM_MAN), ("transformed", asset)):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            assert main(["convert", str(path), f"run.dir={tmp / name}", *SMALL]) == 0
        out[name] = tmp / name
    return out


def test_transformed_asset_converts_to_the_same_held_out_errors(runs):
    a, b = (json.loads((runs[k] / "metrics.json").read_text()) for k in ("original", "transformed"))
    assert b["bbox_diagonal"] == pytest.approx(a["bbox_diagonal"], rel=1e-6)
    for table in ("sets", "baseline_lbs"):
        assert set(b[table]) == set(a[table]) == {"train", "test", "clip:animation_0"}
        for name in a[table]:
            for key in ("rmse_pct", "max_pct", "mean_pct"):
                # the same to 3 significant digits (% of the bbox diagonal)
                assert b[table][name][key] == pytest.approx(a[table][name][key], rel=5e-4), (table, name, key)
    assert 0.01 < a["sets"]["test"]["rmse_pct"] < 1.0  # a real fit, not rounding noise


def test_exported_rig_is_the_source_at_rest_with_its_joints_and_vertex_order(asset, runs):
    src = _read(asset)
    rig = read_rig_glb(runs["transformed"] / "export" / "rig.glb")
    assert list(rig["joint_names"]) == src.skeleton.names
    rest = src.to_deformer("dqs").rest_vertices().numpy()
    diag = src.rebind.diagonal
    np.testing.assert_allclose(rig["bind_vertices"], rest, atol=1e-6 * diag)  # vertex order kept
    np.testing.assert_array_equal(rig["faces"], src.faces.numpy())
    # the file at rest, helper nodes at their rest TRS: inv(W_mesh) G_b IBM_b is the identity for every bone
    runtime = RuntimeRig(runs["transformed"] / "export")
    rest_pose = src.skeleton.rest_pose(1).numpy()
    helpers = (rig[f"helper_rest_{k}"][None] for k in ("translation", "rotation", "scale"))
    m = runtime.skin_matrices(rest_pose, *helpers)[0]
    np.testing.assert_allclose(m, np.broadcast_to(np.eye(4), m.shape), atol=1e-5)
    # through the runtime (controller at the rest pose) it is the source's rest mesh up to the fit's error
    got = runtime.deform(rest_pose)[0]
    assert np.linalg.norm(got - rest, axis=1).max() < 0.01 * diag


# ---------------------------------------------------------------------------------------- three.js at rest
def _three_rest(folder: Path, files: list[str]) -> dict:
    """World positions of every skinned vertex at rest, as three.js (the viewer's GLTFLoader) renders each file."""
    if not Path(CHROMIUM).is_file():
        if os.environ.get("CI") == "true":
            pytest.fail(f"CI=true but Chromium is not installed ({CHROMIUM})")
        pytest.skip(f"SKIPPED: Chromium is not installed ({CHROMIUM} missing; apt-get install -y chromium)")
    assert (PLAYWRIGHT / "playwright-core").is_dir() and shutil.which("node")
    shutil.copy(VENDOR, folder / "three-viewer.min.js")
    shutil.copy(ROOT / "tests" / "rest_pose.html", folder / "rest_pose.html")
    handler = functools.partial(_Quiet, directory=str(folder))
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    out = {}
    try:
        for f in files:
            url = f"http://127.0.0.1:{httpd.server_address[1]}/rest_pose.html?asset={f}"
            env = {**os.environ, "NODE_PATH": str(PLAYWRIGHT), "CHROMIUM": CHROMIUM}
            r = subprocess.run(["node", str(ROOT / "tests" / "rest_pose_check.js"), url], capture_output=True,
                               text=True, env=env, timeout=180)  # fmt: skip
            assert r.returncode == 0, r.stdout + r.stderr
            res = json.loads(r.stdout.strip().splitlines()[-1])
            assert not res.get("error") and res["errors"] == [], res
            out[f] = np.concatenate([np.reshape(m["positions"], (-1, 3)) for m in res["meshes"]])
    finally:
        httpd.shutdown()
        httpd.server_close()
    return out


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args) -> None:
        pass


def test_three_js_renders_the_asset_and_its_rig_at_rest_as_torchrig(asset, runs, tmp_path):
    """three.js skins the transformed source file and the exported rig.glb at rest to torchrig's source rest
    mesh (world space: the mesh node's global applied), to float32 precision."""
    folder = tmp_path / "served"
    folder.mkdir()
    shutil.copy(asset, folder / "source.glb")
    shutil.copy(runs["transformed"] / "export" / "rig.glb", folder / "rig.glb")
    got = _three_rest(folder, ["source.glb", "rig.glb"])
    src = _read(asset)
    rest = src.to_deformer("lbs").rest_vertices().numpy()
    w = src.mesh_transform.numpy()
    world = rest @ w[:3, :3].T + w[:3, 3]
    tol = 1e-5 * float(np.linalg.norm(world.max(0) - world.min(0)))
    np.testing.assert_allclose(got["source.glb"], world, atol=tol)
    np.testing.assert_allclose(got["rig.glb"], world, atol=tol)  # helper nodes at their rest TRS


# -------------------------------------------------------------------------------------------- sanity guards
def test_a_bind_mesh_that_is_not_the_rest_mesh_fails_the_run(asset, tmp_path, monkeypatch, capsys):
    """Without the re-bind (the stored POSITION and bind matrices, as before it), DQS skins the bind mesh to
    another mesh than LBS at rest: the run stops before sampling, exit 2, no run directory."""

    def stored(positions, wi, wv, ibm, rest_globals, mesh_global):
        return Rebind(np.asarray(positions, np.float64), np.asarray(ibm, np.float64), False, 0.0, 0.0, 1.0)

    monkeypatch.setattr(gltf_reader, "rebind_at_rest", stored)
    run = tmp_path / "run"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["convert", str(asset), f"run.dir={run}", *SMALL]) == 2
    err = capsys.readouterr().err
    assert "the rest pose does not reproduce the source" in err and "CesiumMan_bind_not_rest" in err, err
    assert len(err.strip().splitlines()) == 1, err
    assert not run.exists() and not run.with_name("run.partial").exists()


def test_targets_the_skeleton_cannot_explain_fail_the_run(tmp_path, capsys):
    """Baked samples whose vertices belong to other poses than their poses (shuffled): the LBS-only refit misses by
    about the whole motion, the run stops after the fit, exit 2, no run directory."""
    from torchrig.io.npz import save_baked
    from torchrig.sampling import random_poses

    src = load_gltf(ROOT / "tests" / "assets" / "RiggedSimple.glb", "lbs", dtype=torch.float64)
    poses = random_poses(src.skeleton, 40, seed=3).to(torch.float64)
    npz = save_baked(tmp_path / "baked.npz", src, poses)
    data = dict(np.load(npz))
    data["vertices"] = data["vertices"][np.random.default_rng(0).permutation(40)]  # pose q gets another pose's mesh
    np.savez(npz, **data)
    run = tmp_path / "run"
    args = ["convert", str(npz), "source.kind=npz", f"run.dir={run}", "fit.max_helpers=0", "run.progress=false",
            "evaluate.image=false"]  # fmt: skip
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "LBS-only refit on the training poses" in err and "baked" in err, err
    assert not run.exists() and not run.with_name("run.partial").exists()


def test_consistent_sources_pass_the_guards(runs):
    """The converted runs above passed both guards; their LBS-only training RMSE is far below the limit."""
    for run in runs.values():
        m = json.loads((run / "metrics.json").read_text())
        assert m["baseline_lbs"]["train"]["rmse_pct"] < 1.0


# ------------------------------------------------------------------------------------ sampling.budget: auto
def test_auto_budget_grows_with_the_controller_features_and_an_explicit_budget_wins():
    cfg = load_config(None, [])
    assert cfg.sampling.budget == "auto"
    src = _read(CESIUM_MAN).to_deformer("lbs")
    P = num_features(19, 2, "joint", src.skeleton.parents)
    assert P == 171 and stages.training_budget(src, cfg.sampling, cfg.controller) == AUTO_BUDGET_MIN  # 19 joints
    assert SamplingConfig().resolve_budget(9 * 49) == 663  # a 49-joint character: 441 features
    assert SamplingConfig().resolve_budget(9 * 49) > 9 * 49 + 1  # enough for check_enough_poses
    assert SamplingConfig(budget=120).resolve_budget(9 * 49) == 120  # explicit wins
    lin = ControllerConfig(degree=1)
    assert stages.training_budget(src, SamplingConfig(), lin) == AUTO_BUDGET_MIN  # 57 features: the floor
    assert load_config(None, ["sampling.budget=800"]).sampling.budget == 800
    assert load_config(None, ["sampling.budget=auto"]).sampling.budget == "auto"


def test_auto_budget_passes_the_enough_poses_check_on_a_49_joint_skeleton():
    """A 49-joint chain skeleton with the default controller: ``auto`` samples more poses than its features."""
    from torchrig.skeleton import Skeleton

    J = 49
    sk = Skeleton(names=[f"j{i}" for i in range(J)], parents=torch.arange(-1, J - 1),
                  rest_translations=torch.tensor([[0.0, 1.0, 0.0]]).repeat(J, 1),
                  rest_rotations=torch.tensor([[0.0, 0.0, 0.0, 1.0]]).repeat(J, 1))  # fmt: skip
    cfg = ControllerConfig()
    P = num_features(J, cfg.degree, cfg.interactions, sk.parents)
    budget = SamplingConfig().resolve_budget(P)
    assert P == 441 and budget >= P + 1
    train = stages.TrainingPoses(torch.zeros(budget, J, 4), torch.zeros(budget, 1, 3))

    class Src:
        num_joints = J
        skeleton = sk

    stages.check_enough_poses(train, Src(), cfg, max_helpers=4)  # no error
    with pytest.raises(Exception, match="raise sampling.budget to at least 442"):
        stages.check_enough_poses(stages.TrainingPoses(torch.zeros(300, J, 4), torch.zeros(300, 1, 3)), Src(), cfg, 4)
