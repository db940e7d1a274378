"""torchrig.bench.machine: what a measurement ran on, the checkout's commit, the load sampled while it ran."""

from __future__ import annotations

import json
import os
import re
import time
from importlib.metadata import PackageNotFoundError

from torchrig.bench.machine import LoadSampler, commit, machine_info


def test_machine_info_is_json_and_names_what_it_ran_on():
    info = machine_info(threads=3)
    assert json.loads(json.dumps(info)) == info  # written to a result file as is
    assert info["threads"] == 3
    assert info["cores"] == os.cpu_count()
    assert len(info["load_before"]) == 3 and all(x >= 0 for x in info["load_before"])
    assert re.fullmatch(r"\d+\.\d+\.\d+\S*", info["python"])
    assert info["torch"] != "not installed"
    assert isinstance(info["cpu"], str) and info["cpu"]
    assert info["memory"] == "unknown" or re.fullmatch(r"\d+\.\d GiB", info["memory"])


def test_machine_info_reports_a_missing_package_as_such(monkeypatch):
    import torchrig.bench.machine as machine

    def missing(name):
        raise PackageNotFoundError(name)

    monkeypatch.setattr(machine, "version", missing)
    info = machine_info(1)
    assert info["torch"] == info["onnxruntime"] == info["py-dem-bones"] == "not installed"


def test_commit_is_a_short_hash_or_unknown():
    c = commit()
    assert c == "unknown" or re.fullmatch(r"[0-9a-f]{4,40}( \(with uncommitted changes\))?", c), c


def test_load_sampler_appends_samples_while_it_runs_and_keeps_them_across_restarts(tmp_path):
    path = tmp_path / "sub" / "load.txt"
    sampler = LoadSampler(path, every=0.01)
    assert sampler.samples() == []  # no file yet
    t0 = time.time()
    with sampler:
        deadline = time.time() + 5
        while len(sampler.samples()) < 2 and time.time() < deadline:
            time.sleep(0.01)
    first = sampler.samples()
    assert len(first) >= 2
    assert all(len(s) == 2 and s[1] >= 0 and abs(s[0] - t0) < 60 for s in first)
    with LoadSampler(path, every=60.0) as again:  # a resumed measurement: appended, not overwritten
        pass
    assert again.samples()[: len(first)] == first and len(again.samples()) == len(first) + 1


def test_load_sampler_samples_skip_lines_that_are_not_a_time_and_a_load(tmp_path):
    path = tmp_path / "load.txt"
    path.write_text("100 0.50\n\ngarbage\n200 1.25\n1 2 3\n")
    assert LoadSampler(path).samples() == [[100.0, 0.5], [200.0, 1.25]]
