"""The whole conversion: run-directory contract, resume after an interruption, clear failures."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from script_loader import load_script

from torchrig.config import ConfigError, load_config
from torchrig.fit.ssds import FitDivergedError
from torchrig.pipeline import RunError, convert

ROOT = Path(__file__).resolve().parent.parent
ASSET = ROOT / "tests" / "assets" / "RiggedSimple.glb"

# a small, quick conversion of the shared RiggedSimple asset as a DQS source
SMALL = [
    "source.kind=gltf",
    f"source.path={ASSET}",
    "source.deformer=dqs",
    "sampling.budget=80",
    "sampling.per_joint=8",
    "sampling.test_poses=16",
    "fit.max_helpers=1",
    "fit.max_rounds=6",
    "fit.max_rounds_per_helper=3",
    "refine.iterations=10",
    "run.progress=false",
]


def _cfg(tmp_path: Path, *extra: str, name: str = "run"):
    return load_config(None, [*SMALL, f"run.dir={tmp_path / name}", *extra])


def _leftovers(tmp_path: Path) -> list[str]:
    return sorted(p.name for p in tmp_path.iterdir())


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("pipeline")
    return convert(_cfg(tmp, name="full"))


def test_run_directory_contract(finished_run: Path):
    d = finished_run
    for f in ["config.yaml", "metrics.json", "worst_pose.png", "export/rig.glb", "export/controller.onnx",
              "export/rig.json", "checkpoints/state.pt"]:  # fmt: skip
        assert (d / f).is_file(), f
    assert list((d / "tb").glob("events.out.tfevents.*"))
    assert not (d.parent / (d.name + ".partial")).exists()
    # config.yaml is the resolved config, enough to rerun
    cfg = load_config(d / "config.yaml")
    assert cfg.fit.max_helpers == 1 and cfg.source.path == str((d / "source" / ASSET.name).resolve())
    assert Path(cfg.source.path).read_bytes() == ASSET.read_bytes()  # a copy in the run directory, by name
    rig_json = json.loads((d / "export" / "rig.json").read_text())
    for key in ["joint_names", "helper_names", "helper_parents", "max_influences", "onnx", "units", "source",
                "torchrig_version"]:  # fmt: skip
        assert key in rig_json, key
    assert rig_json["joint_names"] == ["Bone", "Bone.001"]
    assert [i["name"] for i in rig_json["onnx"]["inputs"]] == ["rotations"]
    m = json.loads((d / "metrics.json").read_text())
    assert {"train", "test"} <= set(m["sets"]) and any(k.startswith("clip:") for k in m["sets"])
    for s in m["sets"].values():
        for key in ["rmse", "max", "mean", "rmse_pct", "max_pct", "mean_pct", "helpers", "influences"]:
            assert key in s and s[key] == s[key], key  # present and not NaN
    assert m["helpers"] == 1 and m["influences"] == 3  # K = min(4, J + H) with 2 joints + 1 helper
    assert set(m["fit_seconds"]) >= {"sampling", "fit", "controller", "export", "evaluate"}
    # timing: wall and CPU seconds of every stage, the fit_seconds stages included with the same wall seconds
    stages = {"source", "sampling", "fit", "controller", "refine", "export", "evaluate", "report"}
    assert set(m["timing"]) == stages
    for name, t in m["timing"].items():
        assert set(t) == {"wall_s", "cpu_s"} and t["wall_s"] > 0 and t["cpu_s"] > 0, name
        if name in m["fit_seconds"]:
            assert t["wall_s"] == m["fit_seconds"][name], name
    # the helper rig, through the runtime path, is better than the LBS-only baseline on held-out poses
    assert m["sets"]["test"]["rmse"] < m["baseline_lbs"]["test"]["rmse"]
    assert m["sets"]["test"]["rmse"] <= m["before_refine"]["test"]["rmse"] * 1.05


def test_train_script_cli(tmp_path):
    """The command line refuses an unknown key with a message naming it, and exits 2."""
    r = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "train.py"), "--config", str(ROOT / "configs" / "cylinder.yaml"),
         "fit.max_helperz=2", f"run.dir={tmp_path / 'x'}"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 2
    assert "unknown key 'fit.max_helperz'" in r.stderr
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "x").exists()


def test_existing_run_dir_is_refused(tmp_path):
    (tmp_path / "run").mkdir()
    with pytest.raises(RunError, match="exists"):
        convert(_cfg(tmp_path))


def test_missing_asset(tmp_path):
    with pytest.raises(RunError, match="file not found"):
        convert(_cfg(tmp_path, f"source.path={tmp_path / 'nope.glb'}"))
    assert _leftovers(tmp_path) == []


def test_fewer_poses_than_parameters(tmp_path):
    with pytest.raises(RunError, match="fewer than the controller's"):
        convert(_cfg(tmp_path, "sampling.budget=6"))
    assert _leftovers(tmp_path) == []


def test_bad_config_value():
    with pytest.raises(ConfigError, match=r"'fit\.max_influences' expects an integer"):
        load_config(None, ["fit.max_influences=four"])


def test_diverging_fit_is_a_clear_error(tmp_path):
    with pytest.raises(FitDivergedError, match="diverged"):
        convert(_cfg(tmp_path, "fit.helper_optimizer=adam", "fit.helper_lr=1e30", "fit.weights_optimizer=adam",
                     "fit.weights_lr=1e30"))  # fmt: skip
    assert _leftovers(tmp_path) == []


def test_interrupted_run_resumes_to_the_same_result(tmp_path):
    fast = ["evaluate.baseline=false", "evaluate.image=false", "refine.enabled=false", "export.bake_animations=false"]
    ref = convert(_cfg(tmp_path, *fast, name="ref"))

    class Stop(KeyboardInterrupt):
        pass

    def stop_after_two(info):
        if info["round"] >= 2:
            raise Stop

    cfg = _cfg(tmp_path, *fast, name="cut")
    with pytest.raises(Stop):
        convert(cfg, on_round=stop_after_two)
    partial = tmp_path / "cut.partial"
    assert (partial / "checkpoints" / "state.pt").is_file()  # kept for resume
    assert not (tmp_path / "cut").exists()
    done = convert(_cfg(tmp_path, *fast, "resume=true", name="cut"))
    a = torch.load(ref / "checkpoints" / "state.pt", weights_only=True)["fit"]
    b = torch.load(done / "checkpoints" / "state.pt", weights_only=True)["fit"]
    ma = json.loads((ref / "metrics.json").read_text())["sets"]
    mb = json.loads((done / "metrics.json").read_text())["sets"]
    assert ma["train"]["rmse"] == pytest.approx(mb["train"]["rmse"], rel=1e-5)
    assert ma["test"]["rmse"] == pytest.approx(mb["test"]["rmse"], rel=1e-5)
    assert len(a["history"]) == len(b["history"])


@pytest.mark.parametrize("seconds, saved", [(0, True), (1e9, False)])
def test_fit_round_checkpoints_are_at_most_checkpoint_seconds_apart(tmp_path, seconds, saved):
    fast = ["evaluate.baseline=false", "evaluate.image=false", "refine.enabled=false", "export.bake_animations=false"]

    class Stop(KeyboardInterrupt):
        pass

    def stop_after_two(info):
        if info["round"] >= 2:
            raise Stop

    with pytest.raises(Stop):
        convert(_cfg(tmp_path, *fast, f"run.checkpoint_seconds={seconds}", name="cut"), on_round=stop_after_two)
    state = torch.load(tmp_path / "cut.partial" / "checkpoints" / "state.pt", weights_only=True)
    assert "sets" in state  # a finished stage's checkpoint is always written
    assert ("fit" in state) == saved  # 0: every round; 1e9: none during the fit


def test_evaluate_run_reproduces_metrics(finished_run: Path, tmp_path):
    from torchrig.pipeline import evaluate_run

    again = evaluate_run(finished_run)
    saved = json.loads((finished_run / "metrics.json").read_text())["sets"]
    assert set(again) == set(saved)
    for name in saved:
        assert again[name]["rmse"] == pytest.approx(saved[name]["rmse"], rel=1e-6)
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "evaluate.py"), str(tmp_path)],
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 2 and "not a finished run directory" in r.stderr


def test_report_from_run_and_evaluate_run_share_the_loading(finished_run: Path, tmp_path):
    import shutil

    from torchrig.pipeline import evaluate_run, report_from_run
    from torchrig.rundir import load_checkpoint

    run = tmp_path / "copy"
    shutil.copytree(finished_run, run)
    metrics, index = report_from_run(run)
    assert index.is_file() and metrics == evaluate_run(run)
    state = load_checkpoint(run / "checkpoints" / "state.pt")
    del state["sets"]
    torch.save(state, run / "checkpoints" / "state.pt")
    for f in (evaluate_run, report_from_run):  # a clear RunError from both (report_from_run raised KeyError)
        with pytest.raises(RunError, match="no 'sets'"):
            f(run)
    (run / "metrics.json").unlink()
    with pytest.raises(RunError, match="metrics.json is missing"):
        report_from_run(run)


def test_tensorboard_has_losses_histograms_and_the_error_mesh(finished_run: Path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.util.tensor_util import make_ndarray

    acc = EventAccumulator(str(finished_run / "tb"), size_guidance={"tensors": 0, "histograms": 0, "scalars": 0})
    acc.Reload()
    scalars = set(acc.Tags()["scalars"])
    assert {"fit/loss", "fit/rmse", "fit/rmse_pct_bbox", "fit/helpers"} <= scalars, scalars
    assert any(t.startswith("refine/") for t in scalars) and any(t.startswith("time/") for t in scalars)
    assert any(t.startswith("fit/") and "lr" in t for t in scalars), "learning rates are logged"
    assert "weights/nonzero" in acc.Tags()["histograms"]
    assert any("error_mesh" in t for t in acc.Tags()["tensors"])  # add_mesh writes tensor summaries
    # the values: one point per fit round, equal to the fit history in metrics.json
    m = json.loads((finished_run / "metrics.json").read_text())
    hist, diag, V = m["fit_history"], m["bbox_diagonal"], m["num_vertices"]

    def series(tag):
        return {e.step: e.value for e in acc.Scalars(tag)}

    assert series("fit/rmse") == pytest.approx({h["round"]: h["rmse"] for h in hist}, rel=1e-6)
    assert series("fit/loss") == pytest.approx({h["round"]: h["loss"] for h in hist}, rel=1e-6)
    assert series("fit/helpers") == {h["round"]: h["helpers"] for h in hist} and hist[-1]["helpers"] == m["helpers"]
    pct = series("fit/rmse_pct_bbox")
    assert pct == pytest.approx({k: 100 * v / diag for k, v in series("fit/rmse").items()}, rel=1e-5)
    for step, worst in series("fit/max_vertex_rmse_pct").items():  # the worst vertex is no better than the mean
        assert worst >= pct[step] * (1 - 1e-6)
    for stage, seconds in m["fit_seconds"].items():
        assert acc.Scalars(f"time/{stage}_seconds")[-1].value == pytest.approx(seconds, rel=1e-6), stage
    assert all(0 < e.value < 100 for e in acc.Scalars("refine/val_rmse_pct"))
    # the last weight histogram: the non-zero weights of V vertices, each vertex's summing to 1
    h = acc.Histograms("weights/nonzero")[-1]
    assert h.step == hist[-1]["round"] and h.histogram_value.sum == pytest.approx(V, rel=1e-6)
    assert V <= h.histogram_value.num <= V * m["influences"] and 0 < h.histogram_value.min <= h.histogram_value.max <= 1
    # the error mesh: the rest mesh (V vertices, the source's faces), one RGB colour per vertex
    mesh = {k: make_ndarray(acc.Tensors(f"error_mesh_{k}")[-1].tensor_proto)[0] for k in ("VERTEX", "FACE", "COLOR")}
    assert mesh["VERTEX"].shape == (V, 3) and mesh["COLOR"].shape == (V, 3) and mesh["FACE"].shape[1] == 3
    assert mesh["FACE"].min() == 0 and mesh["FACE"].max() == V - 1
    assert mesh["COLOR"].min() >= 0 and mesh["COLOR"].max() <= 255 and len(set(mesh["COLOR"][:, 0])) > 1


@pytest.mark.parametrize(
    "override, key",
    [("run.checkpoint_every=0", "run.checkpoint_every"), ("export.fps=0", "export.fps"),
     ("refine.lr=nan", "refine.lr"), ("sampling.test_poses=0", "sampling.test_poses"),
     ("fit.device=bogus", "run.device"), ("sampling.budget=1000000000", "sampling.budget")],
)  # fmt: skip
def test_cli_refuses_bad_values_before_any_work(tmp_path, capsys, override, key):
    rc = load_script("train").main(
        ["--config", str(ROOT / "configs" / "cylinder.yaml"), override, f"run.dir={tmp_path / 'x'}"]
    )
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("error: ") and key in err and "Traceback" not in err
    assert _leftovers(tmp_path) == []  # refused before the run directory is created


def test_convert_validates_a_programmatic_config_first(tmp_path):
    cfg = _cfg(tmp_path)
    cfg.export.fps = 0.0  # used to fail only after the whole fit, at export
    with pytest.raises(ConfigError, match=r"export\.fps must be a number in \(0, 10000\], got 0\.0"):
        convert(cfg)
    assert _leftovers(tmp_path) == []


def test_cli_catches_only_the_package_errors(tmp_path, monkeypatch, capsys):
    import torchrig.pipeline

    args = ["--config", str(ROOT / "configs" / "cylinder.yaml"), f"run.dir={tmp_path / 'x'}"]

    def bug(cfg):
        raise ValueError("a real bug")

    monkeypatch.setattr(torchrig.pipeline, "convert", bug)
    with pytest.raises(ValueError, match="a real bug"):  # not swallowed: its traceback shows
        load_script("train").main(args)

    def refused(cfg):
        raise RunError("cannot go on")

    monkeypatch.setattr(torchrig.pipeline, "convert", refused)
    assert load_script("train").main(args) == 2 and "error: cannot go on" in capsys.readouterr().err
    monkeypatch.setattr(torchrig.pipeline, "report_from_run", bug)
    with pytest.raises(ValueError, match="a real bug"):
        load_script("evaluate").main([str(tmp_path)])


def test_old_fit_dtype_key_sets_the_run_precision(tmp_path):
    from torchrig.pipeline import load_source

    cfg = _cfg(tmp_path, "fit.dtype=float64")
    assert cfg.run.dtype == "float64" and load_source(cfg).bind_vertices.dtype == torch.float64
    assert cfg.fit_config().dtype == "float64"


def test_float64_run_goes_through_every_stage(tmp_path):
    """run.dtype=float64 (formerly fit.dtype): a float32 controller drives the float64 rig (used to crash)."""
    simple = ROOT / "tests" / "assets" / "SimpleSkin.gltf"
    cfg = load_config(None, ["source.kind=gltf", f"source.path={simple}", "sampling.budget=30", "sampling.per_joint=6",
                             "sampling.test_poses=8", "fit.max_helpers=1", "fit.max_rounds=4", "refine.iterations=5",
                             "run.progress=false", "evaluate.baseline=false", "evaluate.image=false",
                             "run.dtype=float64", f"run.dir={tmp_path / 'f64'}"])  # fmt: skip
    m = json.loads((convert(cfg) / "metrics.json").read_text())
    assert m["helpers"] == 1 and m["sets"]["test"]["rmse_pct"] < 5


def test_fit_sweep_script_refits_the_run_and_applies_overrides(finished_run: Path):
    """scripts/fit_sweep.py: the run's own fit again from its checkpoint (same poses, dependency and config)."""
    script = ROOT / "scripts" / "fit_sweep.py"

    def sweep(*overrides: str) -> dict:
        env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
        cmd = [sys.executable, str(script), str(finished_run), *overrides]
        out = subprocess.run(cmd, capture_output=True, text=True, check=True, cwd=ROOT, env=env)
        return json.loads(out.stdout.strip().splitlines()[-1])

    m = json.loads((finished_run / "metrics.json").read_text())
    same = sweep()
    assert same["rmse_at_insertions"][-1] == pytest.approx(m["fit_history"][-1]["rmse_pct_bbox"], abs=1e-4)
    assert same["rounds"] == len(m["fit_history"]) and len(same["helper_parents"]) == m["helpers"] == 1
    assert set(same["helper_parents"]) <= {"Bone", "Bone.001"}
    assert sum(same["sse_share_by_joint"].values()) == pytest.approx(1.0, abs=1e-2)
    none = sweep("fit.max_helpers=0")
    assert none["helper_parents"] == [] and none["train_per_pose_rmse_pct"] > same["train_per_pose_rmse_pct"]
    bad = subprocess.run([sys.executable, str(script), str(finished_run.parent)], capture_output=True, text=True,
                         cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})  # fmt: skip
    assert bad.returncode == 2 and "is not a finished run directory: config.yaml is missing" in bad.stderr
    assert "Traceback" not in bad.stderr


def test_the_thread_count_does_not_change_the_result(tmp_path):
    # the same conversion on 1 and on 2 threads (every stage's num_threads): the fit runs on that many threads and
    # every error of metrics.json agrees to 0.1 % (threads only reorder floating-point sums)
    seen: dict[int, set[int]] = {}
    metrics = {}
    for n in (1, 2):
        seen[n] = set()
        cfg = _cfg(tmp_path, "source.deformer=delta_mush", f"run.num_threads={n}", f"fit.num_threads={n}",
                   f"refine.num_threads={n}", name=f"threads{n}")  # fmt: skip
        run = convert(cfg, on_round=lambda info, n=n: seen[n].add(torch.get_num_threads()))
        metrics[n] = json.loads((run / "metrics.json").read_text())
    assert seen == {1: {1}, 2: {2}}
    one, two = metrics[1], metrics[2]
    assert two["helpers"] == one["helpers"] and set(two["sets"]) == set(one["sets"])
    for name, m in one["sets"].items():
        for key in ("rmse", "max", "mean"):
            assert two["sets"][name][key] == pytest.approx(m[key], rel=1e-3), (name, key)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_a_cuda_run_keeps_every_stage_on_the_device_and_matches_the_cpu_run(tmp_path):
    # Delta Mush source (sparse smoothing), fit, controller, joint refine with its NNLS re-solves, export, evaluate
    runs = {dev: convert(_cfg(tmp_path, "source.deformer=delta_mush", f"run.device={dev}", name=dev))
            for dev in ("cpu", "cuda")}  # fmt: skip
    cpu, gpu = (json.loads((runs[d] / "metrics.json").read_text()) for d in ("cpu", "cuda"))
    assert gpu["helpers"] == cpu["helpers"]
    for name in ("train", "test"):
        assert gpu["sets"][name]["rmse"] == pytest.approx(cpu["sets"][name]["rmse"], rel=2e-2), name
