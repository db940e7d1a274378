"""The side-by-side character benchmark (scripts/bench_characters.py): plan, report, and a tiny end-to-end run."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
import torch
from script_loader import load_script

from torchrig.bench.cases import load_sets
from torchrig.bench.characters import job_key, plan
from torchrig.bench.characters_report import BEGIN, END, criteria_lines, fidelity_rows, render, splice, timing_rows
from torchrig.rundir import load_checkpoint


def test_plan_puts_the_timed_units_first(tmp_path):
    units = plan(["biped_dqs", "quadruped_dqs"], [4, 8], [8, 16], str(tmp_path))
    keys = [[job_key(j) for j in u] for u in units]
    assert keys[0] == ["biped_dqs.torchrig.H4", "biped_dqs.peer.H4", "biped_dqs.torchrig.H8", "biped_dqs.peer.H8"]
    assert keys[1][0] == "quadruped_dqs.torchrig.H4"
    assert keys[2:] == [["biped_dqs.torchrig.H16", "biped_dqs.peer.H16"],
                        ["quadruped_dqs.torchrig.H16", "quadruped_dqs.peer.H16"]]  # fmt: skip
    assert all(j["timed"] for u in units[:2] for j in u) and not any(j["timed"] for u in units[2:] for j in u)
    with pytest.raises(KeyError, match="unknown benchmark case"):
        plan(["nope"], [4], [], str(tmp_path))


def _synthetic() -> dict:
    def tr(h, cpu, test, walk):
        return {"job": {"case": "biped_dqs", "method": "torchrig", "helpers": h, "timed": h < 16},
                "process": {"wall_seconds": 2 * cpu, "cpu_seconds": cpu, "max_rss_mb": 100.0},
                "stage_seconds": {"sampling": 1.0, "fit": 2.0}, "helpers": h, "rounds": 3, "fit_train_rmse_pct": 0.1,
                "errors": {"test": {"rmse_pct": test}, "clip:walk": {"rmse_pct": walk}},
                "sets": {"same_train_poses": True, "max_abs_diff": 0.0}}  # fmt: skip

    def peer(h, cpu, test, walk):
        cpu_s = {"fit": cpu, "controller": 1.0}
        row = {"seconds": {"fit": 2 * cpu, "controller": 1.0}, "detail": {"cpu_seconds": cpu_s},
               "errors": {"test": {"rmse_pct": test}, "clip:walk": {"rmse_pct": walk}}}  # fmt: skip
        return {"job": {"case": "biped_dqs", "method": "peer", "helpers": h, "timed": h < 16},
                "process": {"wall_seconds": 9.0, "cpu_seconds": cpu + 5, "max_rss_mb": 90.0},
                "rows": [dict(row, row="dembones"), dict(row, row="dembones_resolved")]}  # fmt: skip

    res = {"biped_dqs.torchrig.H4": tr(4, 50.0, 0.2, 0.1), "biped_dqs.peer.H4": peer(4, 99.0, 0.25, 0.05),
           "biped_dqs.torchrig.H16": tr(16, 80.0, 0.1, 0.02), "biped_dqs.peer.H16": peer(16, 300.0, 0.3, 0.05),
           "biped_dqs.torchrig.H8": {"job": {"case": "biped_dqs", "method": "torchrig", "helpers": 8, "timed": True},
                                     "error": "exit code 1; log x"}}  # fmt: skip
    return {"results": res, "command": "cmd", "load_samples": [[0, 1.0], [30, 3.0]]}


def test_report_ratios_criteria_and_splice(tmp_path):
    s = _synthetic()
    t = {(r["case"], r["H"]): r for r in timing_rows(s)}
    assert set(t) == {("biped_dqs", 4), ("biped_dqs", 8)}  # H = 16 is not timed
    assert t["biped_dqs", 4]["ratio_cpu"] == pytest.approx(50.0 / 100.0)  # peer CPU = its stages, not the process
    assert t["biped_dqs", 4]["ratio_wall"] == pytest.approx(100.0 / 199.0)
    assert t["biped_dqs", 8]["failed"] == ["torchrig"] and t["biped_dqs", 8]["ratio_cpu"] is None
    f = {(r["H"], r["set"]): r["ratio"] for r in fidelity_rows(s)}
    assert f[4, "test"] == pytest.approx(0.8) and f[4, "clip:walk"] == pytest.approx(2.0)
    assert f[16, "test"] == pytest.approx(1 / 3)
    crit = "\n".join(criteria_lines(s))
    assert "| biped_dqs | 4 | yes (0.50x) | no (0.80x) | no (2.00x) |" in crit
    md = render(s)
    assert "FAILED" not in md and "`biped_dqs.torchrig.H8`: exit code 1" in md and "min 1.00" in md
    doc = "# title\n\nhand-written\n"
    once = splice(doc, md)
    assert once.startswith(doc.rstrip()) and BEGIN in once and END in once
    twice = splice(once + "\ntail\n", "new")
    assert "hand-written" in twice and twice.endswith("tail\n") and "new" in twice and "Ratio" not in twice


@pytest.mark.skipif(importlib.util.find_spec("py_dem_bones") is None, reason="the peer needs py-dem-bones")
def test_the_command_end_to_end(tmp_path, capsys):
    work, out = tmp_path / "work", tmp_path / "doc.md"
    out.write_text("# doc\n\nkept\n")
    args = ["--cases", "simpleskin_dqs", "--helpers", "1", "--curve-helpers", "--work", str(work), "--out", str(out),
            "sampling.budget=30", "fit.max_rounds=2", "refine.iterations=2"]  # fmt: skip
    assert load_script("bench_characters").main(args) == 0
    res = {p.stem: json.loads(p.read_text()) for p in (work / "results").glob("*.json")}
    t, p = res["simpleskin_dqs.torchrig.H1"], res["simpleskin_dqs.peer.H1"]
    assert t["process"]["cpu_seconds"] > 0 and set(t["stage_seconds"]) >= {"sampling", "fit", "evaluate"}
    # the peer trained on the very poses train.py selected, and is evaluated on the run's held-out poses
    ck = load_checkpoint(Path(t["run_dir"]) / "checkpoints" / "state.pt")["sets"]
    assert torch.equal(load_sets(work, "simpleskin_dqs", "two_step")["poses"], ck["train_poses"])
    assert torch.equal(load_sets(work, "simpleskin_dqs", "eval")["sets"]["test"][0], ck["test_poses"])
    assert p["train_poses"] == ck["train_poses"].shape[0] == 30
    row = next(r for r in p["rows"] if r["row"] == "dembones_resolved")
    assert set(row["detail"]["cpu_seconds"]) == {"fit", "convert", "controller", "resolve"}
    assert set(row["errors"]) == set(t["errors"]) and any(k.startswith("clip:") for k in t["errors"])
    doc = out.read_text()
    assert doc.startswith("# doc\n\nkept") and BEGIN in doc and "| simpleskin_dqs | 1 | random" in doc
    assert (work / "bench_characters.png").stat().st_size > 0
    capsys.readouterr()
    mtime = (work / "results" / "simpleskin_dqs.peer.H1.json").stat().st_mtime_ns
    assert load_script("bench_characters").main([*args, "--render"]) == 0  # render only: no job runs, the same tables
    assert load_script("bench_characters").main(args) == 0  # resumed: both jobs reused
    assert capsys.readouterr().out.count(": reused") == 2
    assert (work / "results" / "simpleskin_dqs.peer.H1.json").stat().st_mtime_ns == mtime
    rows = [line for line in out.read_text().splitlines() if line.startswith("| simpleskin_dqs |")]
    assert rows == [line for line in doc.splitlines() if line.startswith("| simpleskin_dqs |")] and len(rows) >= 4
