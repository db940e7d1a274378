"""A roster's summary: ``roster.json`` and ``index.html`` (one table row per job, a link to each report).

Written by :func:`torchrig.batch.run_roster` after every job, so it shows the roster's progress while it runs.
Links are relative (``<job>/report/index.html``): the folder moves as a whole.
"""

from __future__ import annotations

import html
import json
import os
from pathlib import Path

__all__ = ["write_summary", "render_summary"]

_CSS = """
body{font-family:system-ui,sans-serif;margin:2em auto;max-width:1200px;color:#222}
table{border-collapse:collapse;margin:0.5em 0 1.5em}
td,th{border:1px solid #ccc;padding:3px 8px;font-size:13px;vertical-align:top}
th{background:#f0f0f0} td.n{text-align:right} .failed{background:#fde8e8} .error{max-width:480px;white-space:pre-wrap}
"""
_COLUMNS = ["job", "status", "helpers", "vertices", "joints", "test RMSE %", "LBS-only RMSE %", "test max %",
            "fit s", "job s", "report", "error"]  # fmt: skip


def _num(v, digits: str = ".4g") -> str:
    return "-" if v is None else format(v, digits) if isinstance(v, float) else str(v)


def _row(r: dict, folder: Path) -> str:
    report = Path(r["run_dir"]) / "report" / "index.html"
    link = "-"
    if r.get("status") in ("finished", "resumed", "skipped") and report.is_file():
        rel = os.path.relpath(report, folder)
        link = f'<a href="{html.escape(rel)}">{html.escape(r["name"])}</a>'
    fit = sum((r.get("fit_seconds") or {}).values()) if r.get("fit_seconds") else None
    cells = [
        html.escape(r["name"]), html.escape(r.get("status", "?")), _num(r.get("helpers")), _num(r.get("vertices")),
        _num(r.get("joints")), _num(r.get("test_rmse_pct")), _num(r.get("lbs_test_rmse_pct")),
        _num(r.get("test_max_pct")), _num(fit, ".1f"), _num(r.get("seconds"), ".1f"), link,
    ]  # fmt: skip
    tds = "".join(f'<td class="n">{c}</td>' if i in range(2, 10) else f"<td>{c}</td>" for i, c in enumerate(cells))
    err = html.escape(r.get("error") or "")
    cls = ' class="failed"' if r.get("status") == "failed" else ""
    return f'<tr{cls}>{tds}<td class="error">{err}</td></tr>'


def render_summary(folder: Path, roster: Path, results: list[dict], seconds: float) -> str:
    """The summary page of a roster's ``results`` (:func:`torchrig.batch.run_job`'s dicts)."""
    counts: dict[str, int] = {}
    for r in results:
        counts[r.get("status", "?")] = counts.get(r.get("status", "?"), 0) + 1
    said = ", ".join(f"{n} {s}" for s, n in sorted(counts.items()))
    head = "".join(f"<th>{html.escape(c)}</th>" for c in _COLUMNS)
    rows = "\n".join(_row(r, folder) for r in results)
    return (
        f"<!doctype html><html><head><meta charset='utf-8'><title>torchrig roster {html.escape(roster.name)}</title>"
        f"<style>{_CSS}</style></head><body><h1>Roster {html.escape(roster.name)}</h1>"
        f"<p>{len(results)} jobs: {html.escape(said)}; {seconds:.1f} s. Errors are % of each rest mesh's "
        f"bounding-box diagonal, on the held-out poses, against the source rig.</p>"
        f"<table><tr>{head}</tr>\n{rows}</table></body></html>\n"
    )


def write_summary(folder: Path, roster: Path, results: list[dict], seconds: float) -> None:
    """``folder/roster.json`` (``roster``: its file name, ``seconds``, ``jobs``: the results, each ``run_dir``
    relative to ``folder``) and ``folder/index.html``."""
    folder = Path(folder)
    jobs = [{**r, "run_dir": os.path.relpath(r["run_dir"], folder)} for r in results]
    data = {"roster": Path(roster).name, "seconds": seconds, "jobs": jobs}
    page = render_summary(folder, Path(roster), results, seconds)
    for name, text in (("roster.json", json.dumps(data, indent=2)), ("index.html", page)):
        tmp = folder / f".{name}.tmp"
        tmp.write_text(text)
        tmp.replace(folder / name)
