"""``torchrig batch``: a roster converted on a two-worker Dask LocalCluster, a broken job reported, reruns resume.

The cluster test needs Dask (the extra ``torchrig[batch]``); without it it is skipped, saying so, except under
``CI=true``.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest
import yaml

from torchrig import cli
from torchrig.batch import BatchError, import_distributed, job_state, load_roster, run_roster
from torchrig.configtools import ConfigError
from torchrig.pipeline import convert

try:
    import_distributed()
    NO_DASK = ""
except BatchError as e:
    if os.environ.get("CI") == "true":  # CI installs the extra torchrig[batch]: a missing Dask is a failure there
        raise
    NO_DASK = f"the LocalCluster test is skipped: {e}"

ROOT = Path(__file__).resolve().parent.parent
ASSET = ROOT / "tests" / "assets" / "RiggedSimple.glb"
SMALL = {"sampling.budget": 40, "sampling.per_joint": 6, "sampling.test_poses": 8, "fit.max_helpers": 1,
         "fit.max_rounds": 4, "refine.iterations": 5, "evaluate.image": False}  # fmt: skip


def _roster(tmp_path: Path) -> Path:
    (tmp_path / "broken.glb").write_bytes(b"glTF but not really")
    (tmp_path / "branched.yaml").write_text(yaml.safe_dump({"source": {"kind": "demo", "demo": "branched"}}))
    roster = {
        "dir": "out",
        "defaults": SMALL,
        "jobs": [
            {"asset": str(ASSET), "name": "simple"},
            {"config": "branched.yaml", "overrides": {"fit": {"max_helpers": 2}, "sampling.budget": 60}},
            {"asset": "broken.glb"},
        ],
    }
    path = tmp_path / "roster.yaml"
    path.write_text(yaml.safe_dump(roster, sort_keys=False))
    return path


def test_a_roster_is_read_with_paths_relative_to_it(tmp_path):
    out, jobs = load_roster(_roster(tmp_path))
    assert out == tmp_path / "out" and [j.name for j in jobs] == ["simple", "branched", "broken"]
    assert jobs[1].config == str(tmp_path / "branched.yaml") and jobs[1].overrides[-2] == "fit.max_helpers=2"
    assert jobs[0].run_dir == str(tmp_path / "out" / "simple") and "sampling.budget=40" in jobs[0].overrides
    bad = tmp_path / "bad.yaml"
    for data, msg in [
        ({"jobs": []}, "non-empty list"),
        ({"jobs": [{"asset": "a.glb", "config": "c.yaml"}]}, r"jobs\[0\]: give exactly one"),
        ({"jobs": [{"asset": "a.glb"}, {"asset": "x/a.glb"}]}, "a second job named 'a'"),
        ({"jobs": [{"asset": "a.glb", "overides": {}}]}, r"unknown keys \['overides'\]"),
        ({"job": []}, r"unknown keys \['job'\]"),
    ]:
        bad.write_text(yaml.safe_dump(data))
        with pytest.raises(ConfigError, match=msg):
            load_roster(bad)


def test_without_dask_the_error_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "dask.distributed", None)
    with pytest.raises(BatchError, match=r"pip install 'torchrig\[batch\]'"):
        import_distributed()


@pytest.mark.skipif(bool(NO_DASK), reason=NO_DASK)
def test_three_jobs_on_a_two_worker_local_cluster_one_broken_then_rerun(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    roster = _roster(tmp_path)
    _, jobs = load_roster(roster)
    # the branched job was interrupted in an earlier attempt: its .partial run directory is resumed
    from torchrig.cli import convert_config

    cfg = convert_config(None, jobs[1].config, [*jobs[1].overrides, f"run.dir={jobs[1].run_dir}", "run.progress=false"])

    def interrupt(info):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        convert(cfg, on_round=interrupt)
    assert job_state(jobs[1]) == "interrupted"

    summary = run_roster(roster, workers=2, threads=1)
    by = {j["name"]: j for j in summary["jobs"]}
    assert [j["name"] for j in summary["jobs"]] == ["simple", "branched", "broken"]
    assert by["simple"]["status"] == "finished" and by["branched"]["status"] == "resumed"
    assert by["simple"]["helpers"] == 1 and 1 <= by["branched"]["helpers"] <= 2
    assert by["simple"]["test_rmse_pct"] < by["simple"]["lbs_test_rmse_pct"] * 1.5
    assert by["broken"]["status"] == "failed" and "broken.glb" in by["broken"]["error"]
    out = tmp_path / "out"
    assert (out / "simple" / "metrics.json").is_file() and not (out / "broken").exists()
    page = (out / "index.html").read_text()
    assert page.count("<tr") == 4 and 'href="simple/report/index.html"' in page
    assert 'href="branched/report/index.html"' in page and "broken.glb" in page and 'class="failed"' in page
    assert json.loads((out / "roster.json").read_text())["jobs"] == summary["jobs"]
    assert by["simple"]["run_dir"] == "simple" and summary["index"] == str(out / "index.html")

    # rerun from the command line on an existing cluster (--scheduler): the finished jobs are skipped, the broken one
    # fails again (exit status 1)
    before = (out / "simple" / "metrics.json").stat().st_mtime_ns
    distributed = import_distributed()
    with distributed.LocalCluster(n_workers=1, processes=False, dashboard_address=None) as existing:
        assert cli.main(["batch", str(roster), "--scheduler", existing.scheduler_address]) == 1
    again = {j["name"]: j["status"] for j in json.loads((out / "roster.json").read_text())["jobs"]}
    assert again == {"simple": "skipped", "branched": "skipped", "broken": "failed"}
    assert (out / "simple" / "metrics.json").stat().st_mtime_ns == before


def test_the_example_roster_reads():
    out, jobs = load_roster(ROOT / "configs" / "rosters" / "example.yaml")
    assert out == Path("runs") / "example" and [j.name for j in jobs] == [
        "riggedsimple_dqs", "riggedsimple_dqs_h1", "simpleskin_dqs"]  # fmt: skip
    assert all(Path(j.config).is_file() for j in jobs) and "fit.max_helpers=1" in jobs[1].overrides
