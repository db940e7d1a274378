"""The benchmark on a Blender source: ``scripts/bench.py --versus blender_cesiumman_pv_cs`` builds the ``.blend``
where the config points, runs the whole conversion and the peer on the poses it selected, and reports both.

Needs Blender's Python module (the extra ``torchrig[blender]``) and the peer's ``py-dem-bones`` (the extra
``bench``). Without bpy the module is skipped, saying so, except under ``CI=true``, where a missing bpy is a
failure; without py-dem-bones it is skipped.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import torch
from script_loader import load_script

from torchrig.bench.cases import BLENDER_CASES, CASES, CHARACTER_CASES, case_config, get_case, load_sets
from torchrig.bench.runner import BenchOptions, plan_jobs
from torchrig.io import blender as io_blender
from torchrig.io.blender import BlenderError
from torchrig.rundir import load_checkpoint

CASE = "blender_cesiumman_pv_cs"


def test_blender_cases_are_in_no_default_list(tmp_path):
    assert set(BLENDER_CASES).isdisjoint(CASES) and set(BLENDER_CASES).isdisjoint(CHARACTER_CASES)
    plain = {j["case"] for j in plan_jobs(BenchOptions(work=str(tmp_path)))}
    assert plain and plain.isdisjoint(BLENDER_CASES)  # a plain benchmark run never needs bpy
    for name, case in BLENDER_CASES.items():
        cfg = case_config(get_case(name))
        assert cfg.source.kind == "blender" and Path(cfg.source.path).name == f"{case.blender_rig}.blend", name
    keys = [j["case"] + "." + j["method"] for j in plan_jobs(BenchOptions(cases=[], sweep_cases=[],
            versus_cases=[CASE], versus_helpers=[4], curve_helpers=[], work=str(tmp_path)))]  # fmt: skip
    assert keys == [f"{CASE}.convert", f"{CASE}.dembones"]


def _need_bpy_and_peer() -> None:
    try:
        io_blender.import_bpy()
    except BlenderError as e:
        if os.environ.get("CI") == "true":
            raise
        pytest.skip(f"Blender benchmark test skipped: {e}")
    pytest.importorskip("py_dem_bones", reason="the peer (Dem Bones) needs py-dem-bones (the extra 'bench')")


def test_the_benchmark_runs_a_blender_case_beside_the_peer(tmp_path, capsys):
    _need_bpy_and_peer()
    work, out, blend = tmp_path / "work", tmp_path / "doc.md", tmp_path / "rigs" / "cesiumman_pv_cs.blend"
    args = ["--versus", CASE, "--versus-helpers", "1", "--curve-helpers", "--cases", "--no-sweep", "--inprocess",
            "--work", str(work), "--out", str(out), "--section", "blender", f"source.path={blend}",
            "sampling.budget=64", "sampling.test_poses=8", "controller.degree=1", "fit.max_rounds=5",
            "fit.max_rounds_per_helper=3", "refine.iterations=2",
            "evaluate.image=false", "export.bake_animations=false"]  # fmt: skip
    assert load_script("bench").main(args) == 0
    assert blend.is_file()  # built on demand where the (overridden) config points
    res = {p.stem: json.loads(p.read_text()) for p in (work / "results").glob("*.json")}
    t, p = res[f"{CASE}.convert.two_step.H1"], res[f"{CASE}.dembones.two_step.H1"]
    assert t["built_source"] == str(blend) and "built_source" not in p  # built once, by the first job
    assert t["helpers"] == 1 and set(t["errors"]) >= {"test", "clip:Anim_0"}
    assert t["errors"]["test"]["rmse_pct"] < t["baseline_lbs"]["test"]["rmse_pct"]  # Blender's smoothing is learnt
    # the peer trained on the very poses the conversion selected, and is evaluated on its held-out poses
    ck = load_checkpoint(Path(t["run_dir"]) / "checkpoints" / "state.pt")["sets"]
    assert torch.equal(load_sets(work, CASE, "two_step")["poses"], ck["train_poses"])
    assert p["train_poses"] == ck["train_poses"].shape[0] and p["vertices"] == 3273 and p["joints"] == 19
    row = next(r for r in p["rows"] if r["row"] == "dembones_resolved")
    assert set(row["errors"]) - {"train"} == set(t["errors"]) - {"train"}
    assert 0 < row["errors"]["test"]["rmse_pct"] < 100
    doc = out.read_text()
    assert "<!-- blender:begin -->" in doc and f"| {CASE} | 1 | random" in doc
    capsys.readouterr()
