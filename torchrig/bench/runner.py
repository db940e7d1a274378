"""The benchmark's job list and its scheduler: jobs run one at a time per case (each in a fresh process by
default), a few cases at a time, results collected.

Jobs (see :mod:`torchrig.bench.worker`), per case, in this order:

1. the case's pose sets, which every method of the case shares: a ``prepare`` job, or for a case only in the
   side-by-side comparison its first ``convert`` job (the peer then trains on the poses that run selected);
2. the main table: every selected method on the two-step training poses at the case's helper budget (``lbs``
   at 0); the ``nonrigid`` job also exports its refined rig, checks the standalone runtime against it and times
   the runtime cost; the sampling ablation: ``nonrigid`` on uniformly random training poses of the same budget;
3. the side-by-side comparison: at each ``versus_helpers`` H the whole ``torchrig convert`` command, then
   the peer (``dembones``: Dem Bones + LASSO + NNLS re-solve) on the same poses;

then, once every case has had those, per case: the error-vs-helpers sweep (``rigid``, ``nonrigid`` and
``dembones`` at each helper count; ``H = 0`` is the ``lbs`` job for torchrig's methods) and the comparison's
``curve_helpers`` (``convert`` and peer, untimed), so that when time runs out the curves of the last cases are
what is missing. A case's later jobs wait for its pose sets.

Identical jobs are run once. Results are JSON files in ``<work>/results``; with ``reuse`` a job whose stored
result was produced by the same job description is not run again (a killed benchmark resumes).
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

from torchrig.bench.cases import CASES, case_config, get_case, set_path
from torchrig.bench.common import result_key
from torchrig.bench.machine import LoadSampler, machine_info
from torchrig.bench.methods import METHODS
from torchrig.bench.worker import run_job, write_json

__all__ = ["BenchOptions", "plan_units", "plan_jobs", "run_units", "run_benchmark", "job_key", "load_results"]

#: the sweep's methods
SWEEP_METHODS = ("nonrigid", "rigid", "dembones")
#: the side-by-side comparison's peer (its ``dembones_resolved`` row)
PEER = "dembones"


@dataclass
class BenchOptions:
    """What to run.

    Attributes:
        cases: cases of the main table.
        methods: methods of the main table (subset of ``lbs, rigid, nonrigid, dembones``; without ``dembones``
            the side-by-side comparison runs torchrig's command alone).
        sampling_ablation: also fit ``nonrigid`` on random training poses of the same budget.
        sweep_cases, sweep_helpers: the error-vs-helpers sweep (empty: none).
        versus_cases: cases of the side-by-side comparison (the whole ``torchrig convert`` command vs the peer).
        versus_helpers: its timed helper counts; curve_helpers: its further helper counts (the error-vs-H curve).
        threads: torch / OpenMP threads of every job (the same for every method).
        parallel: cases run at the same time (one job at a time per case).
        work: work directory (pose sets, job files, logs, results, the comparison's run directories).
        isolate: run each job in a fresh process (peak memory per job); False runs them in this process.
        reuse: keep stored results of identical jobs.
        overrides: config ``key=value`` overrides for every case (e.g. ``refine.iterations=50``).
        test_poses: held-out random poses per case of the ``prepare`` jobs (default: the config's).
        timing_rounds, timing_seconds: runtime-cost timing (see :func:`torchrig.bench.timing.round_robin`).
        batches: runtime-cost batch sizes.
        job_timeout: seconds before a job is killed (reported as failed).
    """

    cases: list[str] = field(default_factory=lambda: list(CASES))
    methods: list[str] = field(default_factory=lambda: ["lbs", "rigid", "nonrigid", "dembones"])
    sampling_ablation: bool = True
    sweep_cases: list[str] = field(default_factory=lambda: ["cylinder", "psd_arm"])
    sweep_helpers: list[int] = field(default_factory=lambda: [0, 1, 2, 4])
    versus_cases: list[str] = field(default_factory=list)
    versus_helpers: list[int] = field(default_factory=lambda: [4, 8])
    curve_helpers: list[int] = field(default_factory=lambda: [16])
    threads: int = 1
    parallel: int = 1
    work: str = "runs/bench"
    isolate: bool = True
    reuse: bool = False
    overrides: list[str] = field(default_factory=list)
    test_poses: int | None = None
    timing_rounds: int = 7
    timing_seconds: float = 1.0
    batches: list[int] = field(default_factory=lambda: [1, 256])
    job_timeout: float = 7200.0


def job_key(job: dict) -> str:
    """A job's file-name key: ``<case>.prepare`` or ``<case>.<method>.<sampling>.H<helpers>`` (method ``convert``
    for the whole conversion command)."""
    if job["kind"] == "prepare":
        return f"{job['case']}.prepare"
    return result_key(job["case"], job["method"], job["sampling"], job["helpers"])


def _helpers(case: str, opts: BenchOptions) -> int:
    return case_config(get_case(case), tuple(opts.overrides)).fit.helper_budget()


def plan_units(opts: BenchOptions) -> list[list[dict]]:
    """The jobs of ``opts`` as units, each a case's jobs that run in order, in priority order (module docstring);
    identical jobs once (the first keeps its place).

    Raises:
        KeyError: an unknown case or method.
    """
    cases = list(dict.fromkeys([*opts.cases, *opts.sweep_cases, *opts.versus_cases]))
    for c in cases:
        get_case(c)
    bad = sorted(set(opts.methods) - set(METHODS))
    if bad:
        raise KeyError(f"unknown benchmark methods {bad}; valid: {', '.join(METHODS)}")
    common = {"work": str(Path(opts.work).resolve()), "threads": opts.threads, "overrides": list(opts.overrides)}
    timing = {"timing_rounds": opts.timing_rounds, "timing_seconds": opts.timing_seconds, "batches": opts.batches}
    budgets = {c: _helpers(c, opts) for c in [*opts.cases, *opts.sweep_cases]}
    seen: dict[str, dict] = {}

    def job(case: str, **kw) -> dict:
        return {**common, "case": case, "case_helpers": budgets.get(case), **kw}

    def method(case: str, m: str, h: int, sampling: str = "two_step", **kw) -> dict:
        return job(case, kind="method", method=m, sampling=sampling, helpers=int(h), **timing, **kw)

    def versus(case: str, hs: list[int], timed: bool) -> list[dict]:
        out = []
        for h in hs:
            out.append(job(case, kind="convert", method="convert", sampling="two_step", helpers=int(h), timed=timed))
            if PEER in opts.methods:
                out.append(method(case, PEER, h, timed=timed))
        return out

    first: list[list[dict]] = []
    for c in cases:
        unit = []
        if c in opts.cases or c in opts.sweep_cases:
            unit.append(job(c, kind="prepare", test_poses=opts.test_poses))
        if c in opts.cases:
            for m in opts.methods:
                unit.append(method(c, m, 0 if m == "lbs" else budgets[c], runtime=m == "nonrigid"))
            if opts.sampling_ablation and "nonrigid" in opts.methods:
                unit.append(method(c, "nonrigid", budgets[c], "random"))
        if c in opts.versus_cases:
            unit += versus(c, list(opts.versus_helpers), True)
        first.append(unit)
    later: list[list[dict]] = []
    for c in cases:
        unit = []
        if c in opts.sweep_cases:
            for h in opts.sweep_helpers:
                for m in SWEEP_METHODS:
                    if m in opts.methods:
                        unit.append(method(c, "lbs" if (h == 0 and m != "dembones") else m, h))
        if c in opts.versus_cases:
            unit += versus(c, [h for h in opts.curve_helpers if h not in opts.versus_helpers], False)
        later.append(unit)
    units = []
    for unit in first + later:
        kept = []
        for j in unit:
            key = job_key(j)
            if key in seen:  # the same job planned twice: run once, with the union of what each asked for
                for flag in ("runtime", "timed"):
                    seen[key][flag] = bool(seen[key].get(flag)) or bool(j.get(flag))
            else:
                seen[key] = j
                kept.append(j)
        if kept:
            units.append(kept)
    return units


def plan_jobs(opts: BenchOptions) -> list[dict]:
    """Every job of :func:`plan_units`, in run order when one case runs at a time."""
    return [j for u in plan_units(opts) for j in u]


def _same_job(a: dict, b: dict) -> bool:
    strip = {"out"}
    return {k: v for k, v in a.items() if k not in strip} == {k: v for k, v in b.items() if k not in strip}


def _run_isolated(job: dict, job_file: Path, log_file: Path, threads: int, timeout: float) -> dict:
    """Run ``job`` in a fresh ``python -m torchrig.bench.worker`` process; returns its result dict."""
    env = dict(os.environ)
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        env[var] = str(threads)
    root = str(Path(__file__).resolve().parents[2])  # this checkout's torchrig, whatever is installed
    env["PYTHONPATH"] = os.pathsep.join([root, *[p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]])
    job_file.write_text(json.dumps(job, indent=1))
    t0 = time.perf_counter()
    with open(log_file, "w") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "torchrig.bench.worker", str(job_file)],
            stdout=log,
            stderr=subprocess.STDOUT,
            env=env,
            cwd=root,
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


def _run_one(job: dict, opts: BenchOptions, work: Path) -> dict:
    key = job_key(job)
    if job["kind"] == "method" and not set_path(work, job["case"], job["sampling"]).is_file():
        return {"job": job, "error": f"no pose sets of {job['case']}: the job that makes them did not finish"}
    if opts.isolate:
        return _run_isolated(job, work / "jobs" / f"{key}.json", work / "logs" / f"{key}.log", opts.threads,
                             opts.job_timeout)  # fmt: skip
    try:
        res = run_job(job)
        write_json(Path(job["out"]), res)
        return res
    except Exception:  # noqa: BLE001 - one failed job must not stop the benchmark
        return {"job": job, "error": traceback.format_exc(limit=8)}


def run_units(units: list[list[dict]], opts: BenchOptions, log=print) -> dict[str, dict]:
    """Run the units of :func:`plan_units`, ``opts.parallel`` at a time, each unit's jobs in order, a case's later
    units after its first; ``{key: result}`` (failed jobs: ``{"job", "error"}``)."""
    work = Path(opts.work).resolve()
    for sub in ("jobs", "logs", "results"):
        (work / sub).mkdir(parents=True, exist_ok=True)
    results: dict[str, dict] = {}
    total = sum(len(u) for u in units)
    lock = threading.Lock()
    pending = list(units)
    first = {}
    for u in units:
        first.setdefault(u[0]["case"], id(u))
    ready = {c: threading.Event() for c in first}

    def run(unit: list[dict]) -> None:
        for job in unit:
            key = job_key(job)
            job = dict(job, out=str(work / "results" / f"{key}.json"))
            out = Path(job["out"])
            if opts.reuse and out.is_file():
                stored = json.loads(out.read_text())
                if "error" not in stored and _same_job(stored.get("job", {}), job):
                    with lock:
                        results[key] = stored
                    log(f"[{len(results)}/{total}] {key}: reused")
                    continue
            out.unlink(missing_ok=True)
            t0 = time.perf_counter()
            res = _run_one(job, opts, work)
            res["load_after"] = list(os.getloadavg())
            if "error" in res:  # the job's own file says why, for a later --render or --reuse
                write_json(out, res)
            with lock:
                results[key] = res
            status = "FAILED" if "error" in res else "ok"
            log(f"[{len(results)}/{total}] {key}: {status} in {time.perf_counter() - t0:.1f} s")
            if "error" in res:
                log(res["error"])

    def worker() -> None:
        while True:
            with lock:
                if not pending:
                    return
                unit = pending.pop(0)
            case = unit[0]["case"]
            if first[case] != id(unit):
                ready[case].wait()  # the case's first unit makes its pose sets
            try:
                run(unit)
            finally:
                if first[case] == id(unit):
                    ready[case].set()

    if int(opts.parallel) <= 1:
        worker()  # in this thread: an in-process job may use Blender, which runs on the main thread only
    else:
        threads = [threading.Thread(target=worker) for _ in range(int(opts.parallel))]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    return {job_key(j): results[job_key(j)] for u in units for j in u if job_key(j) in results}


def load_results(work: str | Path) -> dict[str, dict]:
    """Every stored job result of ``work`` (``{key: result}``)."""
    d = Path(work) / "results"
    return {p.stem: json.loads(p.read_text()) for p in sorted(d.glob("*.json"))} if d.is_dir() else {}


def run_benchmark(opts: BenchOptions, log=print) -> dict:
    """Plan and run every job; returns the summary dict the report is made from.

    Returns:
        ``{"machine", "options", "results": {key: result}, "load_samples": [[unix time, load], ...],
        "wall_seconds"}``.
    """
    t0 = time.perf_counter()
    machine = machine_info(opts.threads)
    units = plan_units(opts)
    log(f"{sum(len(u) for u in units)} jobs; work directory {Path(opts.work).resolve()}")
    with LoadSampler(Path(opts.work) / "load.txt") as load:
        results = run_units(units, opts, log)
    machine["load_after"] = list(os.getloadavg())
    return {
        "machine": machine,
        "options": asdict(opts),
        "results": results,
        "load_samples": load.samples(),
        "wall_seconds": time.perf_counter() - t0,
    }
