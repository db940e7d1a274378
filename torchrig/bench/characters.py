"""Side by side on the character cases (issue 10 "done when", issue 11's table): torchrig vs the strongest peer.

Per case and helper count ``H`` two jobs, one after the other, each a fresh process with one thread:

- ``torchrig``: the whole ``scripts/train.py --config configs/<case>.yaml fit.max_helpers=H`` command (wall and
  CPU seconds of the process from ``os.wait4``; each stage's wall seconds and the held-out errors through the
  runtime path, ``rig.glb`` + ``controller.onnx``, from its ``metrics.json``);
- ``peer``: Dem Bones with the skeleton locked + the LASSO controller + one NNLS weight re-solve
  (the ``dembones`` method of :mod:`torchrig.bench.methods`, row ``dembones_resolved``) in a
  :mod:`torchrig.bench.worker` process, fitted on **the training poses that run selected** (read back from its
  ``checkpoints/state.pt``) and evaluated through its controller on the same held-out sets (the run's 200
  random poses of ``sampling.test_seed`` and every clip of the source).

The first ``torchrig`` job of a case writes its pose sets into ``<work>/sets`` (the benchmark's format,
:func:`torchrig.bench.cases.load_sets`); every later ``torchrig`` job of the case checks that it trained on the
same poses. Each job's result is a JSON file in ``<work>/results``; a stored result of the same job
description is reused, so a killed run resumes where it stopped. The load average is sampled every 30 s.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import torch

from torchrig import stages
from torchrig.bench.cases import case_config, configs_dir, get_case, load_sets, set_path
from torchrig.bench.report import machine_info
from torchrig.bench.runner import _run_isolated
from torchrig.bench.worker import write_json
from torchrig.pipeline import load_source
from torchrig.rundir import load_checkpoint

__all__ = ["METHODS", "CHARACTER_CASES", "plan", "job_key", "run_torchrig", "export_sets", "run_all", "load_results"]

#: the two methods, in run order: torchrig's command (it writes the pose sets), then the peer
METHODS = ("torchrig", "peer")
#: the multi-joint character cases: the procedural biped and quadruped (6-7k vertices), CesiumMan (3,273 vertices,
#: a real asset) and the quadruped meshed coarser (1,728 vertices, the size many games ship)
CHARACTER_CASES = ("biped_dqs", "biped_deltamush", "quadruped_dqs", "quadruped_deltamush", "cesiumman_dqs",
                   "cesiumman_deltamush", "quadruped_small_deltamush")  # fmt: skip


def job_key(job: dict) -> str:
    """``<case>.<method>.H<helpers>`` (method ``torchrig`` or ``peer``)."""
    return f"{job['case']}.{job['method']}.H{job['helpers']}"


def plan(cases: list[str], helpers: list[int], curve_helpers: list[int], work: str, threads: int = 1,
         overrides: list[str] | None = None, methods: tuple[str, ...] = METHODS) -> list[list[dict]]:  # fmt: skip
    """The job list as units of jobs that must run in order, in priority order.

    First one unit per case: ``torchrig`` then ``peer`` at each of ``helpers`` (the timed comparison); then one
    unit per case at the ``curve_helpers`` not in ``helpers`` (the error-vs-H curve), so that when time runs out
    the curve of the last cases is what is missing. A case's first ``torchrig`` job writes the pose sets its
    ``peer`` jobs train on.

    Returns:
        ``[[job, ...], ...]``; a job is ``{"case", "method", "helpers", "timed", "work", "threads", "overrides"}``.
    """
    for c in cases:
        get_case(c)
    bad = sorted(set(methods) - set(METHODS))
    if bad or not methods:
        raise KeyError(f"unknown methods {bad or methods}; valid: {', '.join(METHODS)}")
    common = {"work": str(Path(work).resolve()), "threads": int(threads), "overrides": list(overrides or [])}
    extra = [h for h in curve_helpers if h not in helpers]

    def unit(c: str, hs: list[int], timed: bool) -> list[dict]:
        return [{**common, "case": c, "method": m, "helpers": int(h), "timed": timed} for h in hs
                for m in METHODS if m in methods]  # fmt: skip

    return [unit(c, list(helpers), True) for c in cases] + [unit(c, extra, False) for c in cases if extra]


def _commit() -> str:
    root = Path(__file__).resolve().parents[2]
    try:
        r = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                           timeout=10)  # fmt: skip
        return r.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _train_command(job: dict, run_dir: Path) -> list[str]:
    case = get_case(job["case"])
    root = configs_dir().parent
    return [sys.executable, str(root / "scripts" / "train.py"), "--config", str(configs_dir() / case.config),
            *case.overrides, f"fit.max_helpers={job['helpers']}", f"run.dir={run_dir}", "run.overwrite=true",
            "run.progress=false", *job["overrides"]]  # fmt: skip


def run_torchrig(job: dict, timeout: float = 7200.0) -> dict:
    """Run the whole ``scripts/train.py`` command of ``job`` in a fresh process; its result dict.

    Returns:
        ``{"job", "command", "process": {wall_seconds, cpu_seconds, max_rss_mb}, "stage_seconds",
        "errors": {set: {rmse_pct, max_pct}}, "before_refine", "baseline_lbs", "helpers", "rounds",
        "fit_train_rmse_pct", "run_dir"}`` or ``{"job", "error"}``.
    """
    work = Path(job["work"])
    run_dir = work / "runs" / f"{job['case']}.H{job['helpers']}"
    shutil.rmtree(run_dir.with_name(run_dir.name + ".partial"), ignore_errors=True)  # a killed earlier try
    cmd = _train_command(job, run_dir)
    env = dict(os.environ)
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        env[var] = str(job["threads"])
    root = str(configs_dir().parent)
    env["PYTHONPATH"] = os.pathsep.join([root, *[p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]])
    log_file = work / "logs" / f"{job_key(job)}.log"
    log_file.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with open(log_file, "w") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=root)
        timer = threading.Timer(timeout, proc.kill)
        timer.start()
        try:
            _, status, usage = os.wait4(proc.pid, 0)
        finally:
            timer.cancel()
    wall = time.perf_counter() - t0
    rc = os.waitstatus_to_exitcode(status)
    metrics = run_dir / "metrics.json"
    if rc != 0 or not metrics.is_file():
        tail = log_file.read_text(errors="replace").splitlines()[-15:]
        return {"job": job, "error": f"exit code {rc}; log {log_file}:\n" + "\n".join(tail)}
    m = json.loads(metrics.read_text())
    short = {"rmse_pct", "max_pct", "poses"}
    hist = m.get("fit_history") or [{}]
    return {
        "job": job,
        "command": " ".join(cmd[1:]),
        "run_dir": str(run_dir),
        "process": {
            "wall_seconds": wall,
            "cpu_seconds": usage.ru_utime + usage.ru_stime,
            "max_rss_mb": usage.ru_maxrss / 1024.0,
        },  # fmt: skip
        "stage_seconds": m["fit_seconds"],
        "timing": m.get("timing", {}),
        "errors": {k: {f: v[f] for f in short if f in v} for k, v in m["sets"].items()},
        "baseline_lbs": {k: {f: v[f] for f in short if f in v} for k, v in m.get("baseline_lbs", {}).items()},
        "before_refine": {k: {f: v[f] for f in short if f in v} for k, v in m.get("before_refine", {}).items()},
        "helpers": m["helpers"],
        "influences": m["influences"],
        "rounds": len(m.get("fit_history", [])),
        "fit_train_rmse_pct": hist[-1].get("rmse_pct_bbox"),
        "load_after": list(os.getloadavg()),
    }


def _run_sets(run_dir: Path) -> dict:
    state = load_checkpoint(Path(run_dir) / "checkpoints" / "state.pt")
    if "sets" not in state:
        raise KeyError(f"{run_dir}/checkpoints/state.pt: no 'sets' entry (the run's pose sets)")
    return state["sets"]


def export_sets(job: dict, run_dir: Path) -> dict:
    """Write the run's pose sets as the benchmark's ``two_step`` and ``eval`` sets of its case (first run of a
    case), or compare them with the stored ones (later runs). Returns ``{"same_train_poses", "max_abs_diff"}``."""
    work, case = Path(job["work"]), job["case"]
    sets = _run_sets(run_dir)
    p_train = set_path(work, case, "two_step")
    if p_train.is_file():
        stored = load_sets(work, case, "two_step")
        a, b = stored["poses"], sets["train_poses"]
        same = a.shape == b.shape and bool(torch.equal(a, b))
        diff = float((a - b).abs().max()) if a.shape == b.shape else float("inf")
        return {"same_train_poses": same, "max_abs_diff": diff, "train_poses": int(b.shape[0])}
    p_train.parent.mkdir(parents=True, exist_ok=True)
    train = {"poses": sets["train_poses"], "vertices": sets["train_vertices"], "dependency": sets["dependency"],
             "kind": sets["kind"]}  # fmt: skip
    source = load_source(case_config(get_case(case), tuple(job["overrides"])))
    ev = {"test": (sets["test_poses"], sets["test_vertices"]), **stages.clip_sets(source)}
    torch.save({"sets": ev, "bbox_diagonal": float(source.bbox_diagonal())}, set_path(work, case, "eval"))
    torch.save(train, p_train)
    return {"same_train_poses": True, "max_abs_diff": 0.0, "train_poses": int(sets["train_poses"].shape[0]),
            "wrote_sets": True}  # fmt: skip


def _peer(job: dict, timeout: float) -> dict:
    work = Path(job["work"])
    wjob = {"kind": "method", "case": job["case"], "method": "dembones", "sampling": "two_step",
            "helpers": job["helpers"], "work": job["work"], "threads": job["threads"],
            "overrides": job["overrides"], "out": str(work / "peer" / f"{job_key(job)}.json")}  # fmt: skip
    (work / "peer").mkdir(parents=True, exist_ok=True)
    res = _run_isolated(wjob, work / "jobs" / f"{job_key(job)}.json", work / "logs" / f"{job_key(job)}.log",
                        job["threads"], timeout)  # fmt: skip
    res["job"] = job
    res["load_after"] = list(os.getloadavg())
    return res


def _same(a: dict, b: dict) -> bool:
    return {k: v for k, v in a.items() if k != "timed"} == {k: v for k, v in b.items() if k != "timed"}


def run_stream(jobs: list[dict], reuse: bool, timeout: float, log=print) -> dict[str, dict]:
    """Run one case's jobs in order (stored results of the same job reused with ``reuse``)."""
    out: dict[str, dict] = {}
    for job in jobs:
        work = Path(job["work"])
        for sub in ("results", "logs", "jobs"):
            (work / sub).mkdir(parents=True, exist_ok=True)
        key = job_key(job)
        path = work / "results" / f"{key}.json"
        if reuse and path.is_file():
            stored = json.loads(path.read_text())
            if "error" not in stored and _same(stored.get("job", {}), job):
                out[key] = stored
                log(f"{key}: reused")
                continue
        if job["method"] == "peer" and not set_path(work, job["case"], "two_step").is_file():
            out[key] = {"job": job, "error": "no pose sets: the case's torchrig job did not finish"}
            log(f"{key}: SKIPPED ({out[key]['error']})")
            continue
        log(f"{key}: started at {time.strftime('%H:%M:%S')}, load {os.getloadavg()[0]:.2f}")
        t0 = time.perf_counter()
        if job["method"] == "torchrig":
            res = run_torchrig(job, timeout)
            if "error" not in res:
                res["sets"] = export_sets(job, Path(res["run_dir"]))
        else:
            res = _peer(job, timeout)
        write_json(path, res)
        out[key] = res
        status = "FAILED" if "error" in res else "ok"
        log(f"{key}: {status} in {time.perf_counter() - t0:.1f} s wall")
        if "error" in res:
            log(res["error"])
    return out


def load_results(work: str) -> dict[str, dict]:
    """Every stored job result of ``work`` (``{key: result}``)."""
    d = Path(work) / "results"
    return {p.stem: json.loads(p.read_text()) for p in sorted(d.glob("*.json"))} if d.is_dir() else {}


def run_all(streams: list[list[dict]], work: str, reuse: bool = True, parallel: int = 1, timeout: float = 7200.0,
            log=print) -> dict:  # fmt: skip
    """Run the units of :func:`plan` (``parallel`` at a time, each unit's jobs in order, a case's curve unit
    after its timed unit); the summary dict.

    Returns:
        ``{"machine", "commit", "load_samples": [[unix time, load1], ...], "results": {key: result},
        "wall_seconds", "parallel"}``.
    """
    t0 = time.perf_counter()
    machine = machine_info(1)
    samples: list[list[float]] = []
    stop = threading.Event()

    load_log = Path(work) / "load.txt"
    load_log.parent.mkdir(parents=True, exist_ok=True)

    def sample() -> None:
        while not stop.is_set():
            samples.append([time.time(), os.getloadavg()[0]])
            with open(load_log, "a") as f:  # kept across restarts: the load of the whole measurement
                f.write(f"{samples[-1][0]:.0f} {samples[-1][1]:.2f}\n")
            stop.wait(30.0)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    lock = threading.Lock()
    pending = list(streams)
    timed_cases = {u[0]["case"] for u in streams if u and u[0]["timed"]}
    done = {c: threading.Event() for c in {u[0]["case"] for u in streams if u}}
    for c in set(done) - timed_cases:
        done[c].set()

    def worker() -> None:
        while True:
            with lock:
                if not pending:
                    return
                jobs = pending.pop(0)
            if not jobs:
                continue
            case = jobs[0]["case"]
            if not jobs[0]["timed"]:
                done[case].wait()  # the case's timed unit writes the pose sets first
            try:
                run_stream(jobs, reuse, timeout, log)
            finally:
                if jobs[0]["timed"]:
                    done[case].set()

    threads = [threading.Thread(target=worker) for _ in range(max(1, int(parallel)))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    stop.set()
    sampler.join()
    machine["load_after"] = list(os.getloadavg())
    return {"machine": machine, "commit": _commit(), "load_samples": samples, "results": load_results(work),
            "wall_seconds": time.perf_counter() - t0, "parallel": int(parallel)}  # fmt: skip
