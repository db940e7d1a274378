"""The ``torchrig`` command: convert without a config file, evaluate a moved run, inspect, help, errors;
and the portable run directory (no absolute path of this machine in any of its files)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
import yaml

from torchrig.cli import convert_config, main
from torchrig.portable import file_sha256

ROOT = Path(__file__).resolve().parent.parent
RIGGED = ROOT / "tests" / "assets" / "RiggedSimple.glb"
SIMPLE = ROOT / "tests" / "assets" / "SimpleSkin.gltf"
SMALL = ["sampling.budget=40", "sampling.per_joint=6", "sampling.test_poses=12", "fit.max_helpers=1",
         "fit.max_rounds=3", "fit.max_rounds_per_helper=2", "refine.iterations=5", "run.progress=false",
         "evaluate.image=false"]  # fmt: skip


@pytest.fixture(scope="module")
def converted(tmp_path_factory) -> Path:
    """``torchrig convert RiggedSimple.glb sampling.rom=clips ...`` in an empty working directory."""
    cwd = tmp_path_factory.mktemp("cli")
    old = os.getcwd()
    os.chdir(cwd)
    try:
        assert main(["convert", str(RIGGED), "sampling.rom=clips", *SMALL]) == 0
    finally:
        os.chdir(old)
    return cwd / "runs" / "RiggedSimple"  # run.name defaults to the asset's stem


@pytest.mark.parametrize("cmd", [[], ["convert"], ["evaluate"], ["inspect"], ["view"]])
def test_help_of_each_command(cmd, capsys):
    with pytest.raises(SystemExit) as e:
        main([*cmd, "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert f"usage: torchrig {' '.join(cmd)}".strip() in out
    if cmd == ["convert"]:
        assert "sampling.rom=clips" in out and "--config" in out


def test_console_script_is_declared():
    text = (ROOT / "pyproject.toml").read_text()
    assert '[project.scripts]\ntorchrig = "torchrig.cli:main"\n' in text
    assert '"torchrig.report" = ["viewer.html", "vendor/*"]' in text  # the viewer's files ship with the package


def test_inspect_shared_assets(capsys):
    assert main(["inspect", str(SIMPLE), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert [s["joints"] for s in info["skins"]] == [2]
    (node,) = info["skinned_mesh_nodes"]
    assert node["vertices"] == 10 and node["distinct_positions"] == 10
    assert [(j["name"], j["parent"]) for j in node["joints"]] == [("joint_0", None), ("joint_1", "joint_0")]
    assert [(c["name"], c["frames"]) for c in node["clips"]] == [("animation_0", 166)]
    assert node["clips"][0]["duration_s"] == pytest.approx(5.5)
    assert node["bind_equals_rest"] is False  # SimpleSkin's bind shifts the mesh (docs/design.md section 3)
    assert node["joints"][1]["max_swing_deg"] == pytest.approx(90.0, abs=0.5)
    assert main(["inspect", str(RIGGED)]) == 0
    text = capsys.readouterr().out
    assert "Cylinder: 1 primitive(s), 160 vertices" in text
    assert "vertices 160, distinct positions 96" in text  # vertices split at seams
    assert "animation_0: 63 frames, 2.042 s" in text
    assert "bind pose equals rest pose: no" in text
    assert "    Bone  swing <= 0.0" in text and "      Bone.001  swing <= 34.4" in text  # the tree, indented


def test_errors_exit_2_with_a_message(tmp_path, capsys):
    assert main(["inspect", str(tmp_path / "nope.glb")]) == 2
    assert "error: ASSET" in capsys.readouterr().err
    (tmp_path / "mesh.obj").write_text("v 0 0 0\n")
    assert main(["convert", str(tmp_path / "mesh.obj")]) == 2
    assert "expected a .glb, .gltf, .npz, .blend or .fbx" in capsys.readouterr().err
    assert main(["convert", str(RIGGED), "fit.max_helperz=2", f"run.dir={tmp_path / 'r'}"]) == 2
    assert "unknown key 'fit.max_helperz'" in capsys.readouterr().err
    assert main(["convert"]) == 2
    assert "give an ASSET" in capsys.readouterr().err
    assert main(["evaluate", str(tmp_path)]) == 2
    assert "not a finished run directory" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_overrides_may_follow_the_config_option(tmp_path, capsys):
    f = tmp_path / "c.yaml"
    f.write_text("fit: {max_helpers: 3}\n")
    # parsed in full (the unknown key fails after parsing, before any work): ASSET --config FILE key=value
    assert main(["convert", str(RIGGED), "--config", str(f), "fit.max_helperz=4"]) == 2
    assert "unknown key 'fit.max_helperz'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["inspect", str(RIGGED), "extra"])
    assert e.value.code == 2 and "unrecognized arguments: extra" in capsys.readouterr().err


def test_convert_config_precedence(tmp_path):
    cfg = convert_config(str(RIGGED), None, ["source.deformer=lbs"])
    assert (cfg.source.kind, cfg.source.path, cfg.run.name) == ("gltf", str(RIGGED), "RiggedSimple")
    f = tmp_path / "my.yaml"
    f.write_text(
        yaml.safe_dump({"run": {"name": "fromfile"}, "source": {"deformer": "delta_mush"}, "fit": {"max_helpers": 3}})
    )
    cfg = convert_config(str(SIMPLE), str(f), ["fit.max_helpers=2"])
    assert (cfg.source.kind, cfg.source.path, cfg.source.deformer) == ("gltf", str(SIMPLE), "delta_mush")
    assert cfg.run.name == "fromfile" and cfg.fit.max_helpers == 2  # the file names the run; overrides win
    assert convert_config(str(SIMPLE), None, ["run.name=x"]).run.name == "x"


def test_convert_without_a_config_file(converted: Path):
    d = converted
    for f in ["config.yaml", "limits.json", "metrics.json", "export/rig.glb", "export/controller.onnx",
              "export/rig.json", "report/index.html", "report/clip_animation_0.png", "report/rom.png",
              "report/viewer.html", "source/RiggedSimple.glb"]:  # fmt: skip
        assert (d / f).is_file(), f
    cfg = yaml.safe_load((d / "config.yaml").read_text())
    assert cfg["run"]["name"] == "RiggedSimple" and cfg["source"]["kind"] == "gltf"
    assert cfg["sampling"]["rom"] == "clips"
    lim = json.loads((d / "limits.json").read_text())
    assert lim["rom"] == "clips" and {r["name"] for r in lim["joints"]} == {"Bone", "Bone.001"}
    # training and held-out poses of the run stay within those limits (clip range + 10 degrees)
    import torch

    from torchrig.io.gltf import load_gltf
    from torchrig.rotations import swing_twist

    sk = load_gltf(RIGGED, "lbs", dtype=torch.float64).skeleton
    sets = torch.load(d / "checkpoints" / "state.pt", weights_only=False)["sets"]
    swing_max = torch.tensor([r["swing_deg"] for r in lim["joints"]], dtype=torch.float64) * (torch.pi / 180)
    for key in ("train_poses", "test_poses"):
        sw, _ = swing_twist(sk.relative_rotations(sets[key].double()), sk.limits.twist_axis)
        assert bool((sw <= swing_max + 1e-4).all()), key
    assert lim["joints"][1]["swing_deg"] == pytest.approx(lim["joints"][1]["clip_swing_deg"] + 10, abs=1e-4)


def _forbidden() -> list[bytes]:
    """Absolute paths of this machine that a portable run directory must not contain."""
    paths = {str(ROOT), str(Path.home()), os.getcwd(), tempfile.gettempdir() + os.sep}
    return sorted(p.encode() for p in paths if len(p) > 1)


def test_run_directory_is_portable(converted: Path):
    """config.yaml and rig.json name the source by file name + SHA-256; no file of the run directory (config,
    rig.json, metrics.json, rig.glb, report, checkpoints, TensorBoard; controller.onnx: the next test) holds a
    path of this machine: the repository root, the home folder, the working directory, the temporary folder."""
    d = converted
    sha = file_sha256(RIGGED)
    cfg = yaml.safe_load((d / "config.yaml").read_text())
    assert cfg["source"]["path"] == "source/RiggedSimple.glb" and cfg["source"]["sha256"] == sha
    assert cfg["run"]["dir"] is None
    rig = json.loads((d / "export" / "rig.json").read_text())
    assert rig["source"]["file"] == "RiggedSimple.glb" and rig["source"]["sha256"] == sha
    assert "path" not in rig["source"]
    assert json.loads((d / "metrics.json").read_text())["source"] == rig["source"]
    found = _paths_in(d, [f for f in sorted(d.rglob("*")) if f.is_file() and f.name != "controller.onnx"])
    assert not found, found


def _paths_in(run: Path, files: list[Path]) -> list[str]:
    bad = _forbidden() + [str(run.resolve()).encode(), str(RIGGED).encode()]
    return [f"{f.relative_to(run)}: {p.decode()}" for f in files for p in bad if p in f.read_bytes()]


def test_controller_onnx_has_no_build_machine_path(converted: Path):
    """controller.onnx carries no path of this machine (e.g. source locations in node metadata)."""
    assert not _paths_in(converted, [converted / "export" / "controller.onnx"])


def test_evaluate_a_moved_run_as_a_subprocess(converted: Path, tmp_path, capsys):
    """The run directory moves elsewhere and is re-evaluated by ``python -m torchrig.cli evaluate`` from its own
    files (the source copy checked by SHA-256); a changed source copy is refused."""
    moved = tmp_path / "elsewhere" / "run"
    shutil.copytree(converted, moved)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    r = subprocess.run(
        [sys.executable, "-m", "torchrig.cli", "evaluate", str(moved), "--json"],
        capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout)
    want = json.loads((converted / "metrics.json").read_text())["sets"]
    assert set(got) == set(want) and "clip:animation_0" in got
    for k in want:
        assert got[k]["rmse"] == pytest.approx(want[k]["rmse"], rel=1e-5), k
    curves = json.loads((moved / "report" / "clip_errors.json").read_text())["clip:animation_0"]
    assert set(curves) == {"fps", "converted", "LBS-only"}  # the recorded LBS-only curves are kept
    copy = moved / "source" / "RiggedSimple.glb"
    copy.write_bytes(copy.read_bytes() + b"\0")
    assert main(["evaluate", str(moved)]) == 2
    err = capsys.readouterr().err
    assert "SHA-256" in err and "RiggedSimple.glb" in err


def test_view_serves_the_run_directory(converted: Path):
    """``torchrig view RUN_DIR --port 0`` serves the run directory; the viewer page and rig.glb load over http."""
    import urllib.request

    env = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}
    p = subprocess.Popen(
        [sys.executable, "-m", "torchrig.cli", "view", str(converted), "--port", "0"],
        stdout=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    try:
        line = p.stdout.readline()
        assert line.startswith("viewer: http://127.0.0.1:") and "/report/viewer.html" in line, line
        url = line.split()[1]
        with urllib.request.urlopen(url, timeout=30) as r:
            assert b"three-viewer.min.js" in r.read()
        with urllib.request.urlopen(url.replace("report/viewer.html", "export/rig.glb"), timeout=30) as r:
            assert r.read(4) == b"glTF"
    finally:
        p.terminate()
        p.wait(timeout=30)


def test_portable_config_copies_a_gltf_with_its_external_buffers(tmp_path):
    """A .gltf whose buffers are separate files: they are copied beside it into source/, and the copy loads."""
    import base64

    import torch

    from torchrig.config import load_config
    from torchrig.io.gltf import load_gltf
    from torchrig.portable import portable_config

    doc = json.loads(SIMPLE.read_text())
    asset = tmp_path / "asset"
    (asset / "bin").mkdir(parents=True)
    for i, b in enumerate(doc["buffers"]):
        (asset / "bin" / f"b{i}.bin").write_bytes(base64.b64decode(b["uri"].split(",", 1)[1]))
        b["uri"] = f"bin/b{i}.bin"
    (asset / "skin.gltf").write_text(json.dumps(doc))
    cfg = load_config(None, ["source.kind=gltf", f"source.path={asset / 'skin.gltf'}"])
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yaml").write_text(portable_config(cfg, run))
    assert cfg.source.path == str(asset / "skin.gltf")  # the config in memory is unchanged
    shutil.rmtree(asset)  # the run no longer needs the original
    again = load_config(run / "config.yaml")
    assert again.source.path == str((run / "source" / "skin.gltf").resolve())
    assert sorted(p.name for p in (run / "source" / "bin").iterdir()) == [
        f"b{i}.bin" for i in range(len(doc["buffers"]))
    ]
    src = load_gltf(again.source.path, "lbs", dtype=torch.float64)
    assert src.num_vertices == 10 and "animation_0" in src.animations


def test_source_info_is_recorded_by_name_and_hash():
    from torchrig.portable import portable_source_info

    info = portable_source_info({"path": str(RIGGED), "kind": "dqs"})
    assert info == {"kind": "dqs", "file": "RiggedSimple.glb", "sha256": file_sha256(RIGGED)}
    assert portable_source_info({"kind": "demo", "name": "cylinder"}) == {"kind": "demo", "name": "cylinder"}
