"""One benchmark job, normally in a fresh process: ``python -m torchrig.bench.worker JOB.json``.

A job is a JSON dict:

- ``{"kind": "prepare", "case", "work", "out", "threads", "overrides", "test_poses"}``: compute and
  store the case's pose sets (:func:`torchrig.bench.cases.prepare_sets`);
- ``{"kind": "method", "case", "method", "sampling", "helpers", "work", "out", "threads", "overrides",
  "runtime"}``: fit one method on the stored training set, evaluate its rows on the held-out sets
  through their controllers; with ``runtime`` also export the last row, check the standalone runtime
  against it (parity) and time the source against the converted rig (:mod:`torchrig.bench.timing`);
- ``{"kind": "convert", "case", "helpers", "work", "out", "threads", "overrides"}``: the whole conversion
  command, ``torchrig convert --config configs/<case>.yaml fit.max_helpers=H ...`` (:func:`torchrig.cli.main`),
  timed (wall and CPU seconds of the call); its ``metrics.json`` errors and stage seconds, and its pose sets
  stored as the case's (:func:`torchrig.bench.cases.store_run_sets`).

A Blender case's ``.blend`` is built first when it is missing (:func:`torchrig.bench.cases.ensure_source`),
outside every timing (the result then names it as ``built_source``).

The result is written, atomically, as JSON to ``out``.

**Memory.** Each job runs in its own process, so its peak resident set size (``ru_maxrss``) belongs
to that job alone. It counts everything the process touched (Python, torch's CPU allocator, which
``tracemalloc`` cannot see, and Dem Bones' native Eigen buffers), so it is the one measure that is
comparable across methods. Reported: ``rss_mb.start`` (after imports, the source rig and the pose sets
are loaded, before fitting) and ``rss_mb.<stage>`` = the peak so far after each stage; the fit's own
footprint is ``rss_mb.fit - rss_mb.start`` (a peak cannot be smaller than what was already resident).

**Warm-up.** One-time costs of the first call in a process (torch's lazy import of its compiler stack
on the first optimiser step, about 2 s) are paid before the clock starts, for every method alike.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from torchrig import stages
from torchrig.bench.cases import (
    case_config,
    configs_dir,
    ensure_source,
    get_case,
    load_sets,
    prepare_sets,
    store_run_sets,
)
from torchrig.bench.methods import evaluate_rows, run_method
from torchrig.bench.timing import runtime_cost
from torchrig.cli import main as torchrig_command
from torchrig.errors import RunError
from torchrig.evaluate import error_metrics
from torchrig.pipeline import load_source
from torchrig.rundir import load_checkpoint
from torchrig.runtime import RuntimeRig
from torchrig.sampling import random_poses

__all__ = ["run_job", "convert_args", "max_rss_mb", "main"]


def max_rss_mb() -> float:
    """This process's peak resident set size so far, in MiB (Linux reports ``ru_maxrss`` in KiB)."""
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / 1024.0 if sys.platform != "darwin" else r / 2**20


def _warm_up() -> None:
    x = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([x], max_iter=3, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = ((x - 1.0) ** 2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    adam = torch.optim.Adam([x], lr=1e-3)
    adam.zero_grad()
    (x**2).sum().backward()
    adam.step()


def _prepare(job: dict, case, cfg) -> dict:
    return {"prepare": prepare_sets(case, cfg, Path(job["work"]), test_poses=job.get("test_poses"))}


def _runtime_checks(job: dict, source, cfg, row, ev: dict, diag: float) -> dict:
    """Export ``row``'s rig, evaluate the exported files with RuntimeRig (parity), time the runtime cost."""
    out: dict = {}
    runtime = None
    with tempfile.TemporaryDirectory(prefix="torchrig-bench-") as tmp:
        if row.module is not None:
            no_clips = replace(cfg.export, bake_animations=False)
            converted = stages.Converted(row.rig, row.module)
            stages.export(Path(tmp) / "export", source, converted, no_clips, cfg.source.units)
            runtime = RuntimeRig(Path(tmp) / "export", threads=job.get("threads") or None)
            test_p, test_y = ev["test"]
            got = runtime.deform(test_p.double().cpu().numpy())
            ref = stages.predict(row.rig, row.module, test_p).double().cpu().numpy()
            out["parity"] = {
                "row": row.row,
                "max_abs_vs_torch": float(np.abs(got - ref).max()),
                "max_pct_vs_torch": 100.0 * float(np.abs(got - ref).max()) / diag,
                "errors": {
                    name: error_metrics(runtime.deform(p.double().cpu().numpy()), y, diag)
                    for name, (p, y) in ev.items()
                },  # fmt: skip
            }
        n = max(job.get("batches", [1, 256]))
        poses = random_poses(source.skeleton, n, seed=cfg.sampling.test_seed + 1)
        out["runtime"] = {
            "row": row.row,
            "threads": job.get("threads"),
            "cost": runtime_cost(
                source,
                row.rig,
                row.module,
                poses,
                runtime=runtime,
                batches=tuple(job.get("batches", [1, 256])),
                min_rounds=int(job.get("timing_rounds", 7)),
                min_seconds=float(job.get("timing_seconds", 1.0)),
            ),  # fmt: skip
        }
    return out


def _method(job: dict, case, cfg) -> dict:
    if job["method"] == "dembones":  # its imports (scipy, py_dem_bones) before the clock and rss_mb.start
        from torchrig.baselines.dembones import import_dem_bones  # lazy: scipy, only the Dem Bones jobs load it

        import_dem_bones()
    source = load_source(cfg)
    train = load_sets(job["work"], case.name, job.get("sampling", "two_step"))
    ev_data = load_sets(job["work"], case.name, "eval")
    ev, diag = ev_data["sets"], float(ev_data["bbox_diagonal"])
    _warm_up()
    rss = {"start": max_rss_mb()}

    def probe(stage: str) -> None:
        rss[stage] = max_rss_mb()

    t0 = time.perf_counter()
    rows = run_method(job["method"], source, train, cfg, int(job.get("helpers", cfg.fit.helper_budget())), probe=probe)
    wall = time.perf_counter() - t0
    errors = evaluate_rows(rows, {"train": (train["poses"], train["vertices"]), **ev}, diag)
    out = {
        "rows": [
            {
                "row": r.row,
                "helpers": r.helpers,
                "influences": r.influences,
                "seconds": r.seconds,
                "detail": r.detail,
                "errors": errors[r.row],
            }
            for r in rows
        ],
        "rss_mb": rss,
        "method_wall_seconds": wall,
        "train_poses": int(train["poses"].shape[0]),
        "vertices": int(source.num_vertices),
        "joints": int(source.num_joints),
        "bbox_diagonal": diag,
        "torch_threads": torch.get_num_threads(),
    }
    if job.get("runtime"):
        out.update(_runtime_checks(job, source, cfg, rows[-1], ev, diag))
    rss["end"] = max_rss_mb()
    return out


def convert_args(job: dict, run_dir: Path) -> list[str]:
    """The ``torchrig`` command line of a ``convert`` job (without the program name)."""
    case = get_case(job["case"])
    config = str(configs_dir() / case.config)
    return ["convert", "--config", config, *case.overrides, f"fit.max_helpers={job['helpers']}", f"run.dir={run_dir}",
            "run.overwrite=true", "run.progress=false", *job["overrides"]]  # fmt: skip


def _convert(job: dict, case, cfg) -> dict:
    run_dir = Path(job["work"]) / "runs" / f"{case.name}.H{job['helpers']}"
    shutil.rmtree(run_dir.with_name(run_dir.name + ".partial"), ignore_errors=True)  # a killed earlier try
    args = convert_args(job, run_dir)
    t0, c0 = time.perf_counter(), time.process_time()
    code = torchrig_command(args)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    if code != 0:
        raise RunError(f"torchrig {' '.join(args)} exited with status {code}")
    m = json.loads((run_dir / "metrics.json").read_text())
    short = {"rmse_pct", "max_pct", "poses"}

    def errors(sets: dict) -> dict:
        return {k: {f: v[f] for f in short if f in v} for k, v in sets.items()}

    hist = m.get("fit_history") or [{}]
    sets = load_checkpoint(run_dir / "checkpoints" / "state.pt")["sets"]
    return {
        "command": "torchrig " + " ".join(args),
        "run_dir": str(run_dir),
        "convert": {"wall_seconds": wall, "cpu_seconds": cpu, "max_rss_mb": max_rss_mb()},
        "stage_seconds": m["fit_seconds"],
        "errors": errors(m["sets"]),
        "baseline_lbs": errors(m.get("baseline_lbs", {})),
        "before_refine": errors(m.get("before_refine", {})),
        "helpers": m["helpers"],
        "influences": m["influences"],
        "rounds": len(m.get("fit_history", [])),
        "fit_train_rmse_pct": hist[-1].get("rmse_pct_bbox"),
        "fit": m.get("fit", {}),  # helper parents, regions, held-back gains, the fit -> controller loss
        "num_vertices": m.get("num_vertices"),
        "sets": store_run_sets(Path(job["work"]), case, cfg, sets),
    }


def run_job(job: dict) -> dict:
    """Run one job (module docstring) in this process and return its result dict (``job`` included)."""
    if job.get("threads"):
        torch.set_num_threads(int(job["threads"]))
    case = get_case(job["case"])
    cfg = case_config(case, tuple(job.get("overrides", ())))
    built = ensure_source(case, cfg)  # a Blender case's .blend, built once, before any clock starts
    t0 = time.perf_counter()
    if job["kind"] == "prepare":
        res = _prepare(job, case, cfg)
    elif job["kind"] == "method":
        res = _method(job, case, cfg)
    elif job["kind"] == "convert":
        res = _convert(job, case, cfg)
    else:
        raise KeyError(f"unknown job kind {job['kind']!r}: expected 'prepare', 'method' or 'convert'")
    res.update(job=job, wall_seconds=time.perf_counter() - t0, pid=os.getpid())
    if built:
        res["built_source"] = str(cfg.source.path)
    return res


def write_json(path: Path, data: dict) -> None:
    """Write ``data`` as JSON atomically (a temporary file renamed into place)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    tmp.replace(path)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m torchrig.bench.worker JOB.json", file=sys.stderr)
        return 2
    job = json.loads(Path(args[0]).read_text())
    res = run_job(job)
    write_json(Path(job["out"]), res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
