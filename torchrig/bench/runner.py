"""The benchmark's job list, run one job at a time (each in a fresh process by default), results collected.

Jobs (see :mod:`torchrig.bench.worker`):

1. ``prepare`` per case: the pose sets every method of the case shares;
2. the main table: every selected method on every selected case, on the two-step training poses, at the
   case's helper budget (``lbs`` at 0); the ``nonrigid`` job also exports its refined rig, checks the
   standalone runtime against it and times the runtime cost;
3. the sampling ablation: ``nonrigid`` on uniformly random training poses of the same budget;
4. the error-vs-helpers sweep: ``rigid``, ``nonrigid`` and ``dembones`` at each helper count on a few
   cases (``H = 0`` is the ``lbs`` job for torchrig's methods).

Identical jobs are run once. Results are JSON files in ``<work>/results``; with ``reuse`` a job whose
stored result was produced by the same job description is not run again.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path

from torchrig.bench.cases import CASES, case_config, get_case
from torchrig.bench.report import machine_info
from torchrig.bench.worker import run_job, write_json

__all__ = ["BenchOptions", "plan_jobs", "run_jobs", "run_benchmark", "job_key"]

#: the sweep's methods
SWEEP_METHODS = ("nonrigid", "rigid", "dembones")


@dataclass
class BenchOptions:
    """What to run.

    Attributes:
        cases: cases of the main table.
        methods: methods of the main table (subset of ``lbs, rigid, nonrigid, dembones``).
        sampling_ablation: also fit ``nonrigid`` on random training poses of the same budget.
        sweep_cases, sweep_helpers: the error-vs-helpers sweep (empty: none).
        threads: torch / OpenMP threads of every job (the same for every method).
        work: work directory (pose sets, job files, logs, results).
        isolate: run each job in a fresh process (peak memory per job); False runs them in this process.
        reuse: keep stored results of identical jobs.
        overrides: config ``key=value`` overrides for every case (e.g. ``refine.iterations=50``).
        test_poses: held-out random poses per case (default: the config's ``sampling.test_poses``).
        timing_rounds, timing_seconds: runtime-cost timing (see :func:`torchrig.bench.timing.round_robin`).
        batches: runtime-cost batch sizes.
        job_timeout: seconds before a job is killed (reported as failed).
    """

    cases: list[str] = field(default_factory=lambda: list(CASES))
    methods: list[str] = field(default_factory=lambda: ["lbs", "rigid", "nonrigid", "dembones"])
    sampling_ablation: bool = True
    sweep_cases: list[str] = field(default_factory=lambda: ["cylinder", "psd_arm"])
    sweep_helpers: list[int] = field(default_factory=lambda: [0, 1, 2, 4])
    threads: int = 1
    work: str = "runs/bench"
    isolate: bool = True
    reuse: bool = False
    overrides: list[str] = field(default_factory=list)
    test_poses: int | None = None
    timing_rounds: int = 7
    timing_seconds: float = 1.0
    batches: list[int] = field(default_factory=lambda: [1, 256])
    job_timeout: float = 3600.0


def job_key(job: dict) -> str:
    """A job's file-name key: ``<case>.prepare`` or ``<case>.<method>.<sampling>.H<helpers>``."""
    if job["kind"] == "prepare":
        return f"{job['case']}.prepare"
    return f"{job['case']}.{job['method']}.{job['sampling']}.H{job['helpers']}"


def _helpers(case: str, opts: BenchOptions) -> int:
    return case_config(get_case(case), tuple(opts.overrides)).fit.helper_budget()


def plan_jobs(opts: BenchOptions) -> list[dict]:
    """The job list of ``opts`` (prepare jobs first), deduplicated, in run order."""
    for c in [*opts.cases, *opts.sweep_cases]:
        get_case(c)
    bad = sorted(set(opts.methods) - {"lbs", "rigid", "nonrigid", "dembones"})
    if bad:
        raise ValueError(f"unknown benchmark methods {bad}; valid: lbs, rigid, nonrigid, dembones")
    work = str(Path(opts.work).resolve())
    common = {"work": work, "threads": opts.threads, "overrides": list(opts.overrides)}
    jobs: dict[str, dict] = {}
    cases = list(dict.fromkeys([*opts.cases, *opts.sweep_cases]))
    budgets = {c: _helpers(c, opts) for c in cases}

    def add(job: dict) -> None:
        job = {**common, "case_helpers": budgets[job["case"]], **job}
        key = job_key(job)
        if key in jobs:
            jobs[key]["runtime"] = bool(jobs[key].get("runtime")) or bool(job.get("runtime"))
        else:
            jobs[key] = job

    for c in cases:
        add({"kind": "prepare", "case": c, "test_poses": opts.test_poses})
    timing = {"timing_rounds": opts.timing_rounds, "timing_seconds": opts.timing_seconds, "batches": opts.batches}
    for c in opts.cases:
        H = budgets[c]
        for m in opts.methods:
            h = 0 if m == "lbs" else H
            add({"kind": "method", "case": c, "method": m, "sampling": "two_step", "helpers": h,
                 "runtime": m == "nonrigid", **timing})  # fmt: skip
        if opts.sampling_ablation and "nonrigid" in opts.methods:
            add({"kind": "method", "case": c, "method": "nonrigid", "sampling": "random", "helpers": H, **timing})
    for c in opts.sweep_cases:
        for h in opts.sweep_helpers:
            for m in SWEEP_METHODS:
                if m not in opts.methods:
                    continue
                m_job = "lbs" if (h == 0 and m != "dembones") else m
                add({"kind": "method", "case": c, "method": m_job, "sampling": "two_step", "helpers": int(h), **timing})
    return list(jobs.values())


def _same_job(a: dict, b: dict) -> bool:
    strip = {"out"}
    return {k: v for k, v in a.items() if k not in strip} == {k: v for k, v in b.items() if k not in strip}


def _run_isolated(job: dict, job_file: Path, log_file: Path, threads: int, timeout: float) -> dict:
    """Run ``job`` in a fresh ``python -m torchrig.bench.worker`` process; returns its result dict."""
    env = dict(os.environ)
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        env[var] = str(threads)
    job_file.write_text(json.dumps(job, indent=1))
    t0 = time.perf_counter()
    with open(log_file, "w") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "torchrig.bench.worker", str(job_file)],
            stdout=log,
            stderr=subprocess.STDOUT,
            env=env,
        )
        timer = threading.Timer(timeout, proc.kill)
        timer.start()
        try:
            _, status, usage = os.wait4(proc.pid, 0)  # this child's own rusage (its peak RSS)
        finally:
            timer.cancel()
        proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t0
    out = Path(job["out"])
    if proc.returncode != 0 or not out.is_file():
        tail = log_file.read_text(errors="replace").splitlines()[-15:]
        why = "timed out" if wall >= timeout else f"exit code {proc.returncode}"
        return {"job": job, "error": f"{why}; log {log_file}:\n" + "\n".join(tail)}
    res = json.loads(out.read_text())
    cpu = usage.ru_utime + usage.ru_stime
    res["process"] = {"max_rss_mb": usage.ru_maxrss / 1024.0, "wall_seconds": wall, "cpu_seconds": cpu}
    write_json(out, res)
    return res


def run_jobs(jobs: list[dict], opts: BenchOptions, log=print) -> dict[str, dict]:
    """Run ``jobs`` in order (prepare jobs must come first); ``{key: result}`` (failed jobs: ``{"error"}``)."""
    work = Path(opts.work).resolve()
    for sub in ("jobs", "logs", "results"):
        (work / sub).mkdir(parents=True, exist_ok=True)
    results: dict[str, dict] = {}
    failed_prepare: set[str] = set()
    for i, job in enumerate(jobs):
        key = job_key(job)
        job = dict(job, out=str(work / "results" / f"{key}.json"))
        if job["case"] in failed_prepare:
            results[key] = {"job": job, "error": f"the pose sets of {job['case']} could not be prepared"}
            continue
        out = Path(job["out"])
        if opts.reuse and out.is_file():
            stored = json.loads(out.read_text())
            if "error" not in stored and _same_job(stored.get("job", {}), job):
                results[key] = stored
                log(f"[{i + 1}/{len(jobs)}] {key}: reused")
                continue
        out.unlink(missing_ok=True)
        t0 = time.perf_counter()
        if opts.isolate:
            res = _run_isolated(job, work / "jobs" / f"{key}.json", work / "logs" / f"{key}.log", opts.threads,
                                opts.job_timeout)  # fmt: skip
        else:
            try:
                res = run_job(job)
                write_json(out, res)
            except Exception:  # noqa: BLE001 - one failed job must not stop the benchmark
                res = {"job": job, "error": traceback.format_exc(limit=8)}
        results[key] = res
        status = "FAILED" if "error" in res else "ok"
        log(f"[{i + 1}/{len(jobs)}] {key}: {status} in {time.perf_counter() - t0:.1f} s")
        if "error" in res:
            log(res["error"])
            if job["kind"] == "prepare":
                failed_prepare.add(job["case"])
    return results


def run_benchmark(opts: BenchOptions, log=print) -> dict:
    """Plan and run every job; returns the summary dict the report is made from."""
    t0 = time.perf_counter()
    machine = machine_info(opts.threads)
    jobs = plan_jobs(opts)
    log(f"{len(jobs)} jobs; work directory {Path(opts.work).resolve()}")
    results = run_jobs(jobs, opts, log)
    machine["load_after"] = list(os.getloadavg())
    return {
        "machine": machine,
        "options": asdict(opts),
        "results": results,
        "wall_seconds": time.perf_counter() - t0,
    }
