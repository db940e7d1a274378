"""Smoke test of the benchmark machinery on the smallest case, and the report's logic on a synthetic summary."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest
from script_loader import load_script

from torchrig.bench.report import (
    BEGIN,
    END,
    MAIN_ROWS,
    case_rows,
    render_markdown,
    splice_report,
    sweep_table,
    verdicts,
)
from torchrig.bench.runner import BenchOptions, job_key, plan_jobs, run_benchmark, run_jobs
from torchrig.bench.timing import round_robin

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
    from torchrig.bench.report import plot_error_vs_helpers

    png = plot_error_vs_helpers(summary, tmp_path / "plot.png")
    assert png is not None and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_render_keeps_the_hand_written_text(summary, tmp_path):
    script = load_script("bench")
    stored = tmp_path / "summary.json"
    stored.write_text(json.dumps(dict(summary, command="python scripts/bench.py --smoke")))
    doc = tmp_path / "doc.md"
    doc.write_text(f"# intro\n\n{BEGIN}\nold numbers\n{END}\n\n## analysis\n")
    assert script.main(["--render", str(stored), "--out", str(doc), "--plot", str(tmp_path / "p.png")]) == 0
    text = doc.read_text()
    assert text.startswith("# intro") and text.rstrip().endswith("## analysis") and "old numbers" not in text
    assert "`python scripts/bench.py --smoke`" in text and "![held-out error vs helpers](p.png)" in text
    assert splice_report("", "x") == f"{BEGIN}\nx\n{END}\n"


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
    res = run_jobs([job], opts, log=lambda s: None)["simpleskin_dqs.lbs.two_step.H0"]
    assert "error" not in res, res.get("error")
    assert res["process"]["max_rss_mb"] >= res["rss_mb"]["fit"] > 50  # torch alone is resident
    assert res["pid"] != __import__("os").getpid()
    stored = json.loads((work / "results" / "simpleskin_dqs.lbs.two_step.H0.json").read_text())
    assert stored["rows"][0]["errors"]["test"]["rmse"] == res["rows"][0]["errors"]["test"]["rmse"]
    assert stored["process"]["max_rss_mb"] == res["process"]["max_rss_mb"]
    reused = run_jobs([job], BenchOptions(work=str(work), reuse=True, overrides=SMALL), log=lambda s: None)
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


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))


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
