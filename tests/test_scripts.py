"""Every file of ``scripts/`` run once at tiny settings (the benchmark scripts have their own tests:
test_bench.py, test_bench_scaling.py; train, evaluate and fit_sweep: test_pipeline.py; bake_example: test_report.py)."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest
from script_loader import SCRIPTS, load_script

from torchrig.config import load_config
from torchrig.pipeline import convert

ROOT = SCRIPTS.parent
ASSET = ROOT / "tests" / "assets" / "SimpleSkin.gltf"  # 10 vertices, 2 joints, one clip
TINY = ["sampling.budget=30", "sampling.per_joint=6", "sampling.test_poses=8", "fit.max_helpers=1", "fit.max_rounds=4",
        "refine.iterations=5", "run.progress=false", "evaluate.image=false", "evaluate.baseline=false"]  # fmt: skip
try:
    import py_dem_bones  # noqa: F401
except ImportError:
    HAS_DEM_BONES = False
else:
    HAS_DEM_BONES = True


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("scripts")
    return convert(load_config(None, ["source.kind=gltf", f"source.path={ASSET}", *TINY, f"run.dir={tmp / 'run'}"]))


def _lines(capsys) -> list[str]:
    return capsys.readouterr().out.strip().splitlines()


def test_fidelity_ablation(run_dir, capsys, one_thread):
    assert load_script("fidelity_ablation").main([str(run_dir), "", "iterations=2"]) == 0
    out = _lines(capsys)
    assert out[0].split()[1:3] == ["H", "1"] and out[1].startswith("no refine: train ")
    assert out[2].startswith("{}: train ") and out[3].startswith("{'iterations': 2}: ") and "clip:" in out[1]
    # the run's own refine from its own fit and controller: the run's errors, through the in-memory rig
    metrics = json.loads((run_dir / "metrics.json").read_text())
    row = dict(zip(out[2].split()[1::2], out[2].split()[2::2], strict=False))
    assert float(row["test"]) == pytest.approx(metrics["sets"]["test"]["rmse_pct"], abs=2e-4)
    assert load_script("fidelity_ablation").main([str(run_dir.parent)]) == 2


def test_profile_controller(run_dir, capsys, one_thread):
    assert load_script("profile_controller").main([str(run_dir), "--top", "0"]) == 0
    (line,) = _lines(capsys)
    assert "[this tree]: controller stage" in line and "1 helpers" in line
    metrics = json.loads((run_dir / "metrics.json").read_text())
    rmse = float(line.split("held-out RMSE before refine ")[1].split()[0])
    assert rmse == pytest.approx(metrics["before_refine"]["test"]["rmse_pct"], abs=1e-4)
    assert load_script("profile_controller").main([str(run_dir.parent)]) == 2


def test_oracle_floor(run_dir, capsys, one_thread):
    assert load_script("oracle_floor").main([str(run_dir), "fit.max_rounds=2"]) == 0
    out = _lines(capsys)
    assert out[0].startswith("run: the run's held-out RMSE through the controller")
    assert [line.split(" (")[0] for line in out[2:]] == ["oracle on test", "oracle on train+test"]


def test_summarize_runs(run_dir, capsys):
    assert load_script("summarize_runs").main([str(run_dir)]) == 0
    out = _lines(capsys)
    assert out[0].startswith("| run | source |") and out[2].startswith("| run | ") and len(out) == 3
    assert load_script("summarize_runs").main([str(run_dir.parent)]) == 2


def test_bench_insertion(tmp_path, capsys, one_thread):
    out = tmp_path / "ins.png"
    args = ["--cases", "simpleskin_dqs", "--helpers", "1", "--candidates", "1", "2", "--out", str(out), *TINY[:6]]
    assert load_script("bench_insertion").main(args) == 0
    rows = json.loads(out.with_suffix(".json").read_text())
    assert [(r["case"], r["candidates"]) for r in rows] == [("simpleskin_dqs", 1), ("simpleskin_dqs", 2)]
    assert all(r["H"] == 1 and 0 < r["test_rmse_pct"] < 50 for r in rows) and out.stat().st_size > 0


def test_profile_fit(capsys, one_thread):
    args = ["--cases", "muscle_leg", "--helpers", "1", "--poses", "12", "--max-rounds", "2"]
    assert load_script("profile_fit").main(args + (["--dembones"] if HAS_DEM_BONES else [])) == 0
    rows = [json.loads(line) for line in _lines(capsys)]
    assert rows[0]["case"] == "muscle_leg" and rows[0]["rounds"] == 2 and rows[0]["train_rmse_pct"] > 0
    assert [r["method"] for r in rows] == ["ssds", "dembones"][: len(rows)] and len(rows) == 1 + HAS_DEM_BONES
    src = load_script("profile_fit").snake24()  # the other case, built (its fit is the slow part)
    assert src.num_joints == 24 and src.num_vertices > 1000


def test_bench_deformers(capsys, one_thread):
    assert load_script("bench_deformers").main(["--poses", "2", "--repeats", "1", "--demos", "cylinder"]) == 0
    rows = [line for line in _lines(capsys) if line.startswith("| cylinder ")]
    assert len(rows) == 1


def test_measure_rom_margin(capsys, one_thread):
    args = [*TINY, "--margins", "10", "--assets", "SimpleSkin.gltf"]
    assert load_script("measure_rom_margin").main(args) == 0
    out = _lines(capsys)
    assert out[0].split()[:2] == ["asset", "margin"] and out[-1].split()[:2] == ["SimpleSkin.gltf", "10"]


def test_lbs_timing(capsys, one_thread):
    from torchrig.bench import lbs_timing

    assert lbs_timing.main(["--quick"]) == 0
    out = capsys.readouterr().out
    assert out.count("\n| float32 |") == out.count("\n| float64 |") == 16 and "ConvertedRig.deform, 400 poses" in out


def test_install_test_tools_is_valid_bash_and_installs_what_the_tests_use():
    script = SCRIPTS / "install_test_tools.sh"
    assert subprocess.run(["bash", "-n", str(script)], capture_output=True).returncode == 0
    text = script.read_text()
    validator = (ROOT / "tests" / "gltf_validator.py").read_text()
    assert "--prefix .validator" in text and ".validator" in validator
    assert (
        "--prefix .playwright" in text and ".playwright" in (ROOT / "tests" / "report" / "test_viewer.py").read_text()
    )


def test_error_by_joint(run_dir, capsys, one_thread):
    assert load_script("error_by_joint").main([str(run_dir), "--top", "0"]) == 0
    out = _lines(capsys)
    metrics = json.loads((run_dir / "metrics.json").read_text())
    head = out[0].split("RMSE ")[1].split(" %")[0]
    assert float(head) == pytest.approx(metrics["sets"]["test"]["rmse_pct"], abs=2e-4)  # the runtime's error
    rows = [line.strip("|").split("|") for line in out[3:]]
    assert len(rows) == 2  # SimpleSkin: two joints, every vertex in one of their regions
    assert sum(float(r[1]) for r in rows) == pytest.approx(100.0, abs=0.2)
    assert sum(int(r[2]) for r in rows) == metrics["num_vertices"]
    assert sum(int(r[4]) for r in rows) == metrics["helpers"]
    assert load_script("error_by_joint").main([str(run_dir), "--set", "clip:nope"]) == 2
    assert load_script("error_by_joint").main([str(run_dir.parent)]) == 2
