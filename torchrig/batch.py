"""``torchrig batch ROSTER``: a roster of conversions, each in its own run directory, run in parallel with Dask.

A roster is a YAML file::

    dir: runs/characters            # optional: where the runs go (relative to the roster), default runs/<roster stem>
    defaults:                       # optional: overrides of every job (dotted keys, or nested sections)
      sampling.budget: 120
    jobs:
      - asset: rigs/biped.blend     # an asset (as torchrig convert ASSET), or
      - config: configs/biped_dqs.yaml   # a config file (as torchrig convert --config FILE)
        name: biped_dqs_4           # optional: the run folder's name (default: the asset's or config's stem)
        overrides: {fit.max_helpers: 4}

Paths in the roster are relative to its folder. Precedence: the config file < the asset < ``defaults`` < the
job's ``overrides``; ``run.dir`` is always ``<dir>/<name>``.

Each job runs :func:`run_job` on a Dask worker (:func:`run_roster`): a ``LocalCluster`` of worker processes
(one thread each) by default, or the existing cluster of ``scheduler`` (``tcp://host:8786``; its workers must
see the same files at the same paths and have torchrig installed). A failing job does not stop the others: its
error is recorded. Running the roster again skips the finished jobs, resumes (``resume=true``) those that were
interrupted (a ``<name>.partial`` run directory) and runs the rest. After every job the summary is rewritten:
``<dir>/roster.json`` and ``<dir>/index.html`` (a table of every job: status, error, helpers, held-out error
against the source and against LBS-only, seconds, a link to each report; :mod:`torchrig.report.roster`).

Dask is an optional extra (``pip install 'torchrig[batch]'``); without it :func:`run_roster` raises a clear
:class:`BatchError`. A roster that cannot be read (not a mapping, no jobs, an unknown key, two jobs of one name)
is a :class:`~torchrig.configtools.ConfigError` naming the roster file and the job.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import os
import re
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch

from torchrig.configtools import ConfigError, load_yaml
from torchrig.convert_args import convert_config
from torchrig.errors import TorchrigError
from torchrig.pipeline import convert
from torchrig.report.roster import write_summary
from torchrig.rundir import PARTIAL, is_run_dir

__all__ = ["BatchError", "Job", "load_roster", "job_state", "run_job", "run_roster", "import_distributed"]

log = logging.getLogger("torchrig")

_ROSTER_KEYS = {"dir", "defaults", "jobs"}
_JOB_KEYS = {"name", "asset", "config", "overrides"}
_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")
_RESERVED = {"index.html", "roster.json"}


class BatchError(TorchrigError, RuntimeError):
    """The roster cannot run (Dask missing, the scheduler unreachable): the message says what to do."""


@dataclass
class Job:
    """One conversion of a roster: ``name`` (its run folder), ``asset`` or ``config`` (absolute paths), the
    ``overrides`` (``key=value`` strings, ``defaults`` first) and ``run_dir``."""

    name: str
    run_dir: str
    asset: str | None = None
    config: str | None = None
    overrides: list[str] = field(default_factory=list)


def _override_list(value: Any, where: str) -> list[str]:
    """``key=value`` strings of a mapping (dotted keys or nested sections) or of a list of such strings."""
    if value is None:
        return []
    if isinstance(value, list):
        bad = [v for v in value if not isinstance(v, str) or "=" not in v]
        if bad:
            raise ConfigError(f"{where}: expected key=value strings, got {bad}")
        return list(value)
    if not isinstance(value, dict):
        raise ConfigError(f"{where}: expected a mapping of config keys (or a list of key=value), got {value!r}")
    out: list[str] = []

    def walk(prefix: str, v: Any) -> None:
        if isinstance(v, dict):
            for k, x in v.items():
                walk(f"{prefix}.{k}" if prefix else str(k), x)
        else:
            out.append(f"{prefix}={json.dumps(v)}")

    walk("", value)
    return out


def load_roster(path: str | Path) -> tuple[Path, list[Job]]:
    """Read a roster: ``(output folder, jobs)`` (module docstring for the format).

    Raises:
        ConfigError: not a mapping, an unknown key, no jobs, a job with neither or both of ``asset`` and ``config``,
            a bad or repeated name; the message names the roster file and the job.
    """
    path = Path(path)
    data = load_yaml(path)
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a roster is a mapping with 'jobs' (a list), got {type(data).__name__}")
    unknown = sorted(set(data) - _ROSTER_KEYS)
    if unknown:
        raise ConfigError(f"{path}: unknown keys {unknown} (known: {sorted(_ROSTER_KEYS)})")
    jobs_data = data.get("jobs")
    if not isinstance(jobs_data, list) or not jobs_data:
        raise ConfigError(f"{path}: jobs: expected a non-empty list of jobs, got {jobs_data!r}")
    base = path.resolve().parent
    out_dir = Path(data["dir"]) if data.get("dir") else Path("runs") / path.stem
    if data.get("dir") and not out_dir.is_absolute():
        out_dir = base / out_dir
    defaults = _override_list(data.get("defaults"), f"{path}: defaults")
    jobs: list[Job] = []
    for i, j in enumerate(jobs_data):
        where = f"{path}: jobs[{i}]"
        if not isinstance(j, dict):
            raise ConfigError(f"{where}: expected a mapping with 'asset' or 'config', got {j!r}")
        unknown = sorted(set(j) - _JOB_KEYS)
        if unknown:
            raise ConfigError(f"{where}: unknown keys {unknown} (known: {sorted(_JOB_KEYS)})")
        if ("asset" in j) == ("config" in j):
            raise ConfigError(f"{where}: give exactly one of 'asset' and 'config', got {sorted(set(j) & _JOB_KEYS)}")
        file = str(j.get("asset") or j.get("config"))
        name = str(j.get("name") or Path(file).stem)
        if not _NAME.match(name) or name.endswith(".partial") or name in _RESERVED:
            raise ConfigError(f"{where}: name {name!r}: expected a plain folder name (letters, digits, _ . -)")
        if any(x.name == name for x in jobs):
            raise ConfigError(f"{where}: a second job named {name!r}; give one of them another 'name'")
        resolved = str(Path(file) if Path(file).is_absolute() else base / file)
        overrides = [*defaults, *_override_list(j.get("overrides"), f"{where}.overrides")]
        job = Job(name=name, run_dir=str(out_dir.resolve() / name), overrides=overrides)
        if "asset" in j:
            job.asset = resolved
        else:
            job.config = resolved
        jobs.append(job)
    return out_dir, jobs


def job_state(job: Job) -> str:
    """``"finished"`` (its run directory is complete), ``"interrupted"`` (a ``.partial`` to resume) or ``"new"``."""
    d = Path(job.run_dir)
    if is_run_dir(d) and (d / "metrics.json").is_file():
        return "finished"
    if is_run_dir(d.with_name(d.name + PARTIAL)):
        return "interrupted"
    return "new"


def _summary_of_metrics(run_dir: Path) -> dict:
    m = json.loads((run_dir / "metrics.json").read_text())
    test, base = m.get("sets", {}).get("test", {}), m.get("baseline_lbs", {}).get("test", {})
    return {
        "helpers": m.get("helpers"),
        "vertices": m.get("num_vertices"),
        "joints": m.get("num_joints"),
        "test_rmse_pct": test.get("rmse_pct"),
        "test_max_pct": test.get("max_pct"),
        "lbs_test_rmse_pct": base.get("rmse_pct"),
        "fit_seconds": m.get("fit_seconds", {}),
    }


def run_job(job: Job | dict, threads: int | None = None) -> dict:
    """Convert one job (on a worker); never raises for the job's own failure: returns its result, a dict with
    ``name``, ``status`` (``finished``, ``resumed``, ``skipped`` or ``failed``), ``error``, ``seconds``,
    ``run_dir`` and the metrics' summary (``helpers``, ``test_rmse_pct``, ``lbs_test_rmse_pct``, ...)."""
    job = Job(**job) if isinstance(job, dict) else job
    result: dict[str, Any] = {"name": job.name, "run_dir": job.run_dir, "status": "failed", "error": None}
    t0 = time.perf_counter()
    try:
        state = job_state(job)
        if state == "finished":
            result.update(status="skipped", **_summary_of_metrics(Path(job.run_dir)))
            return result
        if threads:
            torch.set_num_threads(int(threads))
        extra = [f"run.dir={json.dumps(job.run_dir)}", "run.progress=false"]
        if state == "interrupted":
            extra.append("resume=true")
        cfg = convert_config(job.asset, job.config, [*job.overrides, *extra])
        with contextlib.redirect_stdout(io.StringIO()):  # the metrics tables: the job's report and summary row
            run_dir = convert(cfg)
        result.update(status="resumed" if state == "interrupted" else "finished", **_summary_of_metrics(run_dir))
    except TorchrigError as e:
        result["error"] = str(e)
    except Exception as e:  # noqa: BLE001 - a job's bug is reported in the summary, the other jobs go on
        result["error"] = f"{type(e).__name__}: {e}"
        result["traceback"] = traceback.format_exc()
    finally:
        result["seconds"] = time.perf_counter() - t0
    return result


def import_distributed():
    """``dask.distributed``, or a :class:`BatchError` saying how to install it."""
    try:
        import dask.distributed  # lazy: dask, the optional extra torchrig[batch] (and ~1 s to import)
    except ImportError as e:
        raise BatchError(
            f"torchrig batch needs Dask distributed, which is not importable here ({e}); install it with: "
            "pip install 'torchrig[batch]'"
        ) from None
    return dask.distributed


def _client(distributed, scheduler: str | None, workers: int | None, n_jobs: int):
    """A Dask client: of ``scheduler``, or of a new ``LocalCluster``; ``(client, cluster or None)``."""
    Client, LocalCluster = distributed.Client, distributed.LocalCluster
    if scheduler:
        try:
            return Client(scheduler, timeout="20s"), None
        except (OSError, TimeoutError) as e:
            raise BatchError(f"--scheduler {scheduler}: cannot reach the Dask scheduler ({e})") from None
    n = workers or max(1, min(n_jobs, os.cpu_count() or 1))
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                           silence_logs=logging.WARNING)  # fmt: skip
    return Client(cluster), cluster


def run_roster(
    roster: str | Path, scheduler: str | None = None, workers: int | None = None, threads: int | None = None
) -> dict:
    """Run every job of ``roster`` on Dask (module docstring); returns the summary written to ``roster.json``
    (each job's ``run_dir`` relative to the roster's folder), with ``index`` the path of its ``index.html``.

    Args:
        roster: the roster file.
        scheduler: address of an existing Dask scheduler (``tcp://host:8786``); None: a ``LocalCluster``.
        workers: the ``LocalCluster``'s worker processes (default: one per job, at most one per CPU).
        threads: torch threads per job (default: the CPUs shared among a LocalCluster's workers; unset on a
            cluster given by ``scheduler``).

    Raises:
        ConfigError: the roster cannot be read; BatchError: no Dask, or the scheduler cannot be reached.
    """
    roster = Path(roster)
    out_dir, jobs = load_roster(roster)
    distributed = import_distributed()
    logging.getLogger("distributed").setLevel(logging.WARNING)  # Dask's connection chatter stays off the console
    out_dir.mkdir(parents=True, exist_ok=True)
    client, cluster = _client(distributed, scheduler, workers, len(jobs))
    if threads is None and cluster is not None:
        threads = max(1, (os.cpu_count() or 1) // len(cluster.workers))
    results: dict[str, dict] = {j.name: {"name": j.name, "run_dir": j.run_dir, "status": "pending"} for j in jobs}
    t0 = time.perf_counter()
    try:
        futures = {client.submit(run_job, asdict(j), threads, pure=False, key=f"torchrig-{j.name}-{time.time_ns()}"):
                   j for j in jobs}  # fmt: skip
        write_summary(out_dir, roster, list(results.values()), time.perf_counter() - t0)
        for fut in distributed.as_completed(futures):
            job = futures[fut]
            try:
                res = fut.result()
            except Exception as e:  # noqa: BLE001 - the worker died (or the cluster lost it): this job failed
                res = {
                    "name": job.name,
                    "run_dir": job.run_dir,
                    "status": "failed",
                    "error": f"{type(e).__name__}: {e}",
                }
            results[job.name] = res
            log.info("job %s: %s%s", job.name, res["status"], f" ({res['error']})" if res.get("error") else "")
            write_summary(out_dir, roster, list(results.values()), time.perf_counter() - t0)
    finally:
        logging.getLogger("distributed").setLevel(logging.ERROR)  # workers still in torch are killed on close
        client.close()
        if cluster is not None:
            cluster.close()
    summary = json.loads((out_dir / "roster.json").read_text())
    summary["index"] = str(out_dir / "index.html")  # not in the file: a path of this machine
    return summary
