"""The benchmark (scripts/bench.py, torchrig.bench): the machinery on the smallest case, the plan, the report's logic
on synthetic summaries, and the side-by-side comparison end to end."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from script_loader import load_script

from torchrig.bench.cases import load_sets
from torchrig.bench.report import MAIN_ROWS, case_rows, markers, render_markdown, splice, sweep_table, verdicts
from torchrig.bench.runner import BenchOptions, job_key, plan_jobs, plan_units, run_benchmark, run_units
from torchrig.bench.timing import round_robin
from torchrig.bench.versus import criteria_lines, fidelity_rows, placement_lines, timing_rows
from torchrig.rundir import load_checkpoint

# 10 vertices, 2 joints; few poses and iterations: the machinery, not the numbers, is under test
SMALL = ["sampling.budget=40", "refine.iterations=20", "controller.alpha=0.01"]


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


@pytest.fixture(scope="module")
def summary(tmp_path_factory) -> dict:
    pytest.importorskip("py_dem_bones")  # the benchmark runs Dem Bones; the tests without this fixture do not
    work = tmp_path_factory.mktemp("bench")
    opts = BenchOptions(
        cases=["simpleskin_dqs"], sweep_cases=["simpleskin_dqs"], sweep_helpers=[0, 1], work=str(work),
        isolate=False, overrides=SMALL, test_poses=16, timing_rounds=2, timing_seconds=0.01, batches=[1, 8],
    )  # fmt: skip
    return run_benchmark(opts, log=lambda s: None)


def test_every_method_has_finite_numbers(summary):
    assert not [k for k, r in summary["results"].items() if "error" in r], "a benchmark job failed"
    rows = case_rows(summary, "simpleskin_dqs")
    assert list(rows) == list(MAIN_ROWS)
    for name, row in rows.items():
        assert isinstance(row, dict), name
        assert row["helpers"] == (0 if name == "lbs" else 1), name
        for set_name, m in row["errors"].items():
            for k in ("rmse", "max", "rmse_pct", "max_pct"):
                assert _finite(m[k]) and m[k] >= 0, (name, set_name, k)
            assert m["max"] >= m["rmse"], (name, set_name)
        assert set(row["errors"]) == {"train", "test", "clip:animation_0"}
        assert all(_finite(s) and s >= 0 for s in row["seconds"].values()), name
        assert row["seconds"]["fit"] > 0
        assert row["rss_peak"] >= row["rss_start"] > 0


def test_orderings_that_must_hold(summary):
    rows = case_rows(summary, "simpleskin_dqs")
    # the SSDS loss never increases through insertions: a helper cannot raise the (per-pose) training error
    assert rows["nonrigid"]["detail"]["fit_train_rmse_pct"] <= rows["lbs"]["detail"]["fit_train_rmse_pct"] + 1e-9
    assert rows["rigid"]["detail"]["fit_train_rmse_pct"] <= rows["lbs"]["detail"]["fit_train_rmse_pct"] + 1e-9
    # Dem Bones' seeded re-solve: its training RMSE history is non-increasing in the helper count
    hist = rows["dembones"]["detail"]["rmse_history"]
    assert len(hist) == 2 and hist[1] <= hist[0] * (1 + 1e-9)
    # the NNLS re-solve against the predicted helpers never raises the training error through the controller
    train = rows["dembones_resolved"]["errors"]["train"]["rmse"]
    assert train <= rows["dembones"]["errors"]["train"]["rmse"] * (1 + 1e-6)
    # refined rigid helpers stay rigid (the anchored controller's scale coefficients are masked to zero)
    assert rows["rigid_refined"]["detail"]["max_scale_deviation"] < 1e-5
    # refine is a later stage of the same fit: its time includes the fit, the refined row adds refine time
    assert rows["nonrigid_refined"]["seconds"]["fit"] == rows["nonrigid"]["seconds"]["fit"]
    assert rows["nonrigid_refined"]["seconds"]["refine"] > 0


def test_runtime_parity_and_cost(summary):
    res = summary["results"]["simpleskin_dqs.nonrigid.two_step.H1"]
    assert res["parity"]["max_pct_vs_torch"] < 1e-3  # the exported files reproduce the in-memory rig
    assert math.isclose(
        res["parity"]["errors"]["test"]["rmse_pct"], res["rows"][-1]["errors"]["test"]["rmse_pct"], rel_tol=1e-3
    )
    for b in ("1", "8"):
        cost = res["runtime"]["cost"][b]
        assert set(cost["ms_per_frame"]) == {"source", "converted_torch", "converted_runtime"}
        assert all(_finite(v) and v > 0 for v in cost["ms_per_frame"].values())
        assert math.isclose(
            cost["ratio"]["converted_torch"], cost["ms_per_frame"]["source"] / cost["ms_per_frame"]["converted_torch"]
        )


def test_sweep_and_report(summary, tmp_path):
    sweep = sweep_table(summary)["simpleskin_dqs"]
    assert set(sweep) == {"nonrigid", "nonrigid_refined", "rigid", "rigid_refined", "dembones", "dembones_resolved"}
    assert all(set(pts) == {0, 1} for pts in sweep.values())
    # H = 0 is the same LBS fit for torchrig's methods
    assert sweep["nonrigid"][0] == sweep["rigid"][0] == sweep["nonrigid_refined"][0] == sweep["rigid_refined"][0]
    md = render_markdown(summary, "python scripts/bench.py --test")
    assert "`python scripts/bench.py --test`" in md and "Load average" in md
    for label in ("LBS only", "rigid helpers", "non-rigid helpers + refine", "Dem Bones", "random poses"):
        assert label in md
    assert "Failed jobs" not in md
    from torchrig.bench.plots import plot_error_vs_helpers

    png = plot_error_vs_helpers(summary, tmp_path / "plot.png")
    assert png is not None and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_render_keeps_the_hand_written_text(summary, tmp_path):
    work = Path(summary["options"]["work"])
    (work / "summary.json").write_text(json.dumps(dict(summary, command="python scripts/bench.py --smoke")))
    begin, end = markers()
    doc = tmp_path / "doc.md"
    doc.write_text(f"# intro\n\n{begin}\nold numbers\n{end}\n\n## analysis\n")
    args = ["--cases", "simpleskin_dqs", "--sweep-cases", "simpleskin_dqs", "--sweep-helpers", "0", "1", "--work",
            str(work), "--render", "--out", str(doc), "--plot", str(tmp_path / "p.png"), *SMALL]  # fmt: skip
    assert load_script("bench").main(args) == 0
    text = doc.read_text()
    assert text.startswith("# intro") and text.rstrip().endswith("## analysis") and "old numbers" not in text
    assert "`python scripts/bench.py --smoke`" in text and "![held-out error vs helpers](p.png)" in text
    assert splice("", "x") == f"{begin}\nx\n{end}\n"
    assert splice("# doc\n", "x", "other") == "# doc\n\n<!-- other:begin -->\nx\n<!-- other:end -->\n"


def test_plan_deduplicates_and_reuses(tmp_path):
    opts = BenchOptions(cases=["cylinder"], sweep_cases=["cylinder"], sweep_helpers=[0, 4], work=str(tmp_path))
    jobs = plan_jobs(opts)
    keys = [job_key(j) for j in jobs]
    assert len(keys) == len(set(keys)) and keys[0] == "cylinder.prepare"
    # the sweep's H=4 nonrigid job is the main table's job (with the runtime checks); H=0 is the lbs job
    assert keys.count("cylinder.nonrigid.two_step.H4") == 1
    assert next(j for j in jobs if job_key(j) == "cylinder.nonrigid.two_step.H4")["runtime"] is True
    assert "cylinder.lbs.two_step.H0" in keys and "cylinder.dembones.two_step.H0" in keys
    assert "cylinder.nonrigid.random.H4" in keys
    with pytest.raises(KeyError, match="valid cases"):
        plan_jobs(BenchOptions(cases=["nope"], work=str(tmp_path)))


def test_isolated_job_reports_its_own_peak_memory(summary, tmp_path):
    """A job in a fresh process (the default): its result file, max RSS from wait4, and reuse of the result."""
    work = Path(summary["options"]["work"])
    opts = BenchOptions(work=str(work), isolate=True, overrides=SMALL, threads=1)
    job = {"kind": "method", "case": "simpleskin_dqs", "method": "lbs", "sampling": "two_step", "helpers": 0,
           "work": str(work.resolve()), "threads": 1, "overrides": SMALL, "case_helpers": 1}  # fmt: skip
    res = run_units([[job]], opts, log=lambda s: None)["simpleskin_dqs.lbs.two_step.H0"]
    assert "error" not in res, res.get("error")
    assert res["process"]["max_rss_mb"] >= res["rss_mb"]["fit"] > 50  # torch alone is resident
    assert res["pid"] != __import__("os").getpid()
    stored = json.loads((work / "results" / "simpleskin_dqs.lbs.two_step.H0.json").read_text())
    assert stored["rows"][0]["errors"]["test"]["rmse"] == res["rows"][0]["errors"]["test"]["rmse"]
    assert stored["process"]["max_rss_mb"] == res["process"]["max_rss_mb"]
    reused = run_units([[job]], BenchOptions(work=str(work), reuse=True, overrides=SMALL), log=lambda s: None)
    assert reused["simpleskin_dqs.lbs.two_step.H0"]["pid"] == res["pid"]


def test_round_robin_times_every_call():
    calls = {"a": lambda: sum(range(100)), "b": lambda: sum(range(1000))}
    t = round_robin(calls, min_rounds=3, min_seconds=0.0)
    assert set(t) == {"a", "b"} and all(v["rounds"] == 3 and 0 < v["best"] <= v["median"] for v in t.values())
    with pytest.raises(ValueError, match="min_rounds"):
        round_robin(calls, min_rounds=0)


def test_verdicts_on_a_synthetic_summary():
    def row(name, rmse, fit=1.0, **sec):
        return {"row": name, "helpers": 2, "influences": 4, "seconds": {"fit": fit, **sec}, "detail": {},
                "errors": {"test": {"rmse_pct": rmse, "rmse": rmse, "max": 2 * rmse, "max_pct": 2 * rmse,
                                    "poses": 4}, "train": {"rmse_pct": rmse, "poses": 4}}}  # fmt: skip

    def res(method, sampling, h, rows):
        job = {"kind": "method", "case": "cylinder", "method": method, "sampling": sampling, "helpers": h,
               "case_helpers": 2}  # fmt: skip
        return {"job": job, "rows": rows, "rss_mb": {"start": 100.0, "fit": 120.0}}

    results = {
        "cylinder.lbs.two_step.H0": res("lbs", "two_step", 0, [row("lbs", 1.0)]),
        "cylinder.rigid.two_step.H2": res("rigid", "two_step", 2, [row("rigid", 0.5)]),
        "cylinder.nonrigid.two_step.H2": res("nonrigid", "two_step", 2, [
            row("nonrigid", 0.6, fit=3.0, controller=1.0), row("nonrigid_refined", 0.4, fit=3.0, refine=2.0)]),
        "cylinder.dembones.two_step.H2": res("dembones", "two_step", 2, [row("dembones", 0.7, fit=2.0)]),
        "cylinder.nonrigid.random.H2": res("nonrigid", "random", 2, [
            row("nonrigid", 0.55), row("nonrigid_refined", 0.45)]),
    }  # fmt: skip
    summary = {"results": results, "options": {"sweep_cases": [], "methods": []}}
    (v,) = verdicts(summary)
    assert v["beats_lbs"] and v["beats_rigid"] and not v["unrefined_beats_rigid"]
    assert v["two_step_beats_random"] and not v["two_step_beats_random_unrefined"]
    assert v["time_ratio_vs_dembones"] == pytest.approx(4.0 / 2.0) and v["error_le_dembones"]
    assert v["final_time_ratio_vs_dembones"] == pytest.approx(5.0 / 2.0)


@pytest.mark.filterwarnings("ignore:LassoController.fit. .* training poses for .* features:UserWarning")  # parent d3
def test_controller_features_script_runs(tmp_path, capsys):
    """``python -m torchrig.bench.controller_features`` on the smallest case: one table row per feature set."""
    from torchrig.bench import controller_features

    assert controller_features.main(["--cases", "simpleskin_dqs", "--work", str(tmp_path)]) == 0
    table = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| simpleskin_dqs |")]
    assert [line.split(" | ")[1] for line in table] == list(controller_features.FEATURE_SETS)
    for line in table:
        held, train = (float(x) for x in line.split(" | ")[4:6])
        assert math.isfinite(held) and math.isfinite(train) and held > 0


def test_the_timed_comparison_runs_first(tmp_path):
    opts = BenchOptions(cases=[], sweep_cases=[], versus_cases=["biped_dqs", "quadruped_dqs"], versus_helpers=[4, 8],
                        curve_helpers=[8, 16], work=str(tmp_path))  # fmt: skip
    keys = [[job_key(j) for j in u] for u in plan_units(opts)]
    assert keys[0] == ["biped_dqs.convert.two_step.H4", "biped_dqs.dembones.two_step.H4",
                       "biped_dqs.convert.two_step.H8", "biped_dqs.dembones.two_step.H8"]  # fmt: skip
    assert keys[1][0] == "quadruped_dqs.convert.two_step.H4"  # no prepare job: the first run's poses are the sets
    assert keys[2:] == [["biped_dqs.convert.two_step.H16", "biped_dqs.dembones.two_step.H16"],
                        ["quadruped_dqs.convert.two_step.H16", "quadruped_dqs.dembones.two_step.H16"]]  # fmt: skip
    units = plan_units(opts)
    assert all(j["timed"] for u in units[:2] for j in u) and not any(j["timed"] for u in units[2:] for j in u)
    mixed = BenchOptions(cases=["cylinder"], sweep_cases=[], versus_cases=["cylinder"], versus_helpers=[2],
                         curve_helpers=[], work=str(tmp_path))  # fmt: skip
    both = [job_key(j) for j in plan_jobs(mixed)]
    assert both[0] == "cylinder.prepare" and both.count("cylinder.dembones.two_step.H2") == 1  # the main table's job
    with pytest.raises(KeyError, match="unknown benchmark case"):
        plan_units(BenchOptions(cases=[], versus_cases=["nope"], work=str(tmp_path)))


def _versus_summary() -> dict:
    def tr(h, cpu, test, walk):
        return {"job": {"case": "biped_dqs", "method": "convert", "helpers": h, "timed": h < 16},
                "convert": {"wall_seconds": 2 * cpu, "cpu_seconds": cpu, "max_rss_mb": 100.0},
                "stage_seconds": {"sampling": 1.0, "fit": 2.0}, "helpers": h, "rounds": 3, "fit_train_rmse_pct": 0.1,
                "errors": {"test": {"rmse_pct": test}, "clip:walk": {"rmse_pct": walk}},
                "sets": {"same_train_poses": True, "max_abs_diff": 0.0}}  # fmt: skip

    def peer(h, cpu, test, walk):
        cpu_s = {"fit": cpu, "controller": 1.0}
        row = {"seconds": {"fit": 2 * cpu, "controller": 1.0}, "detail": {"cpu_seconds": cpu_s},
               "errors": {"test": {"rmse_pct": test}, "clip:walk": {"rmse_pct": walk}}}  # fmt: skip
        return {"job": {"case": "biped_dqs", "method": "dembones", "helpers": h, "timed": h < 16},
                "process": {"wall_seconds": 9.0, "cpu_seconds": cpu + 5, "max_rss_mb": 90.0},
                "rows": [dict(row, row="dembones"), dict(row, row="dembones_resolved")]}  # fmt: skip

    k = "biped_dqs.{}.two_step.H{}".format
    res = {k("convert", 4): tr(4, 50.0, 0.2, 0.1), k("dembones", 4): peer(4, 99.0, 0.25, 0.05),
           k("convert", 16): tr(16, 80.0, 0.1, 0.02), k("dembones", 16): peer(16, 300.0, 0.3, 0.05),
           k("convert", 8): {"job": {"case": "biped_dqs", "method": "convert", "helpers": 8, "timed": True},
                             "error": "exit code 1; log x"}}  # fmt: skip
    opts = {"versus_cases": ["biped_dqs"], "versus_helpers": [4, 8], "curve_helpers": [16]}
    return {"results": res, "options": opts, "machine": {}, "load_samples": [[0, 1.0], [30, 3.0]]}


def test_the_comparison_report_ratios_and_targets():
    s = _versus_summary()
    t = {(r["case"], r["H"]): r for r in timing_rows(s)}
    assert set(t) == {("biped_dqs", 4), ("biped_dqs", 8)}  # H = 16 is not timed
    assert t["biped_dqs", 4]["ratio_cpu"] == pytest.approx(50.0 / 100.0)  # peer CPU = its stages, not the process
    assert t["biped_dqs", 4]["ratio_wall"] == pytest.approx(100.0 / 199.0)
    assert t["biped_dqs", 8]["failed"] == ["torchrig"] and t["biped_dqs", 8]["ratio_cpu"] is None
    f = {(r["H"], r["set"]): r["ratio"] for r in fidelity_rows(s)}
    assert f[4, "test"] == pytest.approx(0.8) and f[4, "clip:walk"] == pytest.approx(2.0)
    assert f[16, "test"] == pytest.approx(1 / 3)
    crit = "\n".join(criteria_lines(s))
    assert "| biped_dqs | - | 4 | yes (0.50x) | - | - | - |" in crit  # fidelity targets: at the largest timed H
    md = render_markdown(s, "cmd")
    assert "`biped_dqs.convert.two_step.H8`" in md and "min 1.00" in md and "### Targets of the comparison" in md


def test_the_comparison_targets_and_placements():
    s = _versus_summary()
    k = "biped_dqs.{}.two_step.H{}".format
    fit = {"helpers": [{"parent": "thigh_l", "region_size": 40, "heldback_gain": 0.05},
                       {"parent": "thigh_r", "region_size": 41, "heldback_gain": -0.01}],
           "rejected_helpers": [{"parent": "head", "parent_index": 5, "heldback_gain": -0.027}],
           "controller_loss_ratio": 1.25}  # fmt: skip
    for h, test in ((4, 0.2), (8, 0.15)):
        r = s["results"][k("convert", 4)]
        s["results"][k("convert", h)] = dict(
            r,
            job=dict(r["job"], helpers=h),
            num_vertices=6000,
            fit=fit,
            convert=dict(r["convert"], wall_seconds=80.0),
            errors={"test": {"rmse_pct": test}, "clip:walk": {"rmse_pct": 0.04}},
        )
    peer8 = s["results"][k("dembones", 4)]
    rows = [
        dict(
            row,
            errors={"test": {"rmse_pct": 0.2}, "clip:walk": {"rmse_pct": 0.05}},
            detail=dict(row["detail"], helper_parents=["pelvis", "head"]),
        )
        for row in peer8["rows"]
    ]
    s["results"][k("dembones", 8)] = dict(peer8, job=dict(peer8["job"], helpers=8), rows=rows)
    crit = {line.split(" | ")[2]: line for line in criteria_lines(s)[2:]}
    # 6,000 vertices: the wall target is 0.5x; 80 / 199 s passes it
    assert crit["4"] == "| biped_dqs | 6,000 | 4 | yes (0.40x) | - | - | - |"
    # H = 8: random 0.15 / 0.2 = 0.75x > 0.7x; worst set 0.8x; gain 4 -> 8: torchrig 25 %, peer 20 %
    assert crit["8"] == "| biped_dqs | 6,000 | 8 | yes (0.40x) | no (0.75x) | yes (0.80x) | 25.0 % / 20.0 %: yes |"
    place = "\n".join(placement_lines(s))
    assert "| biped_dqs | 8 | thigh_l (40, +5.0), thigh_r (41, -1.0) | head (-2.7) | 1.25 | pelvis, head |" in place


def test_the_comparison_end_to_end(tmp_path, capsys):
    pytest.importorskip("py_dem_bones")  # the peer
    work, out = tmp_path / "work", tmp_path / "doc.md"
    out.write_text("# doc\n\nkept\n")
    args = ["--versus", "simpleskin_dqs", "--versus-helpers", "1", "--curve-helpers", "--cases", "--no-sweep",
            "--work", str(work), "--out", str(out), "--section", "cmp", "sampling.budget=30", "fit.max_rounds=2",
            "refine.iterations=2", "evaluate.image=false"]  # fmt: skip
    assert load_script("bench").main(args) == 0
    res = {p.stem: json.loads(p.read_text()) for p in (work / "results").glob("*.json")}
    t, p = res["simpleskin_dqs.convert.two_step.H1"], res["simpleskin_dqs.dembones.two_step.H1"]
    assert t["convert"]["cpu_seconds"] > 0 and set(t["stage_seconds"]) >= {"sampling", "fit", "evaluate"}
    assert t["process"]["max_rss_mb"] > 50 and t["command"].startswith("torchrig convert --config ")
    # the peer trained on the very poses the conversion selected, and is evaluated on its held-out poses
    ck = load_checkpoint(Path(t["run_dir"]) / "checkpoints" / "state.pt")["sets"]
    assert torch.equal(load_sets(work, "simpleskin_dqs", "two_step")["poses"], ck["train_poses"])
    assert torch.equal(load_sets(work, "simpleskin_dqs", "eval")["sets"]["test"][0], ck["test_poses"])
    assert p["train_poses"] == ck["train_poses"].shape[0] == 30
    row = next(r for r in p["rows"] if r["row"] == "dembones_resolved")
    assert set(row["detail"]["cpu_seconds"]) == {"fit", "convert", "controller", "resolve"}
    assert set(row["errors"]) - {"train"} == set(t["errors"]) - {"train"}
    doc = out.read_text()
    assert doc.startswith("# doc\n\nkept") and "<!-- cmp:begin -->" in doc and "| simpleskin_dqs | 1 | random" in doc
    assert (work / "bench_characters.png").stat().st_size > 0
    capsys.readouterr()
    mtime = (work / "results" / "simpleskin_dqs.dembones.two_step.H1.json").stat().st_mtime_ns
    assert load_script("bench").main([*args, "--render"]) == 0  # render only: no job runs, the same tables
    assert load_script("bench").main([*args, "--reuse"]) == 0  # resumed: both jobs reused
    assert capsys.readouterr().out.count(": reused") == 2
    assert (work / "results" / "simpleskin_dqs.dembones.two_step.H1.json").stat().st_mtime_ns == mtime
    rows = [line for line in out.read_text().splitlines() if line.startswith("| simpleskin_dqs |")]
    assert rows == [line for line in doc.splitlines() if line.startswith("| simpleskin_dqs |")] and len(rows) >= 4
