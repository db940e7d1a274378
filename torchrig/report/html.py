"""The one-page, self-contained HTML report ``report/index.html``: metrics tables and pictures inline.

Everything is in the one file (pictures as base64 ``data:`` URIs, no script, no network), so it opens
in any browser, offline, from ``file://`` or mailed as an attachment.
"""

from __future__ import annotations

import base64
import html
from collections.abc import Callable
from pathlib import Path
from typing import Any

from torchrig.errors import RunError
from torchrig.safepath import read_json

__all__ = ["render_html", "write_html"]

_CSS = """
body{font-family:system-ui,sans-serif;margin:2em auto;max-width:1100px;color:#222}
table{border-collapse:collapse;margin:0.5em 0 1.5em}
td,th{border:1px solid #ccc;padding:3px 8px;text-align:right;font-size:13px}
th{background:#f0f0f0} td:first-child,th:first-child{text-align:left}
img{max-width:100%;border:1px solid #ddd;margin:0.3em 0}
code{background:#f4f4f4;padding:0 3px}
"""


def _img(path: Path, alt: str) -> str:
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    alt = html.escape(alt)
    return f'<figure><img alt="{alt}" src="data:image/png;base64,{data}"><figcaption>{alt}</figcaption></figure>'


def _table(rows: list[list], head: list[str] | None) -> str:
    out = ["<table>" + ("<tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in head) + "</tr>" if head else "")]
    for r in rows:
        out.append("<tr>" + "".join(f"<td>{html.escape(_fmt(v))}</td>" for v in r) + "</tr>")
    return "\n".join(out) + "</table>"


def _fmt(v) -> str:
    if isinstance(v, float):
        return "0" if abs(v) < 1e-9 else f"{v:.4g}"
    return "-" if v is None else str(v)


def _metrics_rows(sets: dict, baseline: dict) -> list[list]:
    rows = []
    for name, m in sets.items():
        b = baseline.get(name, {})
        rows.append([
            name, m.get("poses"), m.get("rmse"), m.get("max"), m.get("rmse_pct"), m.get("max_pct"),
            b.get("rmse_pct"), b.get("max_pct"),
        ])  # fmt: skip
    return rows


def _parts_of(path: Path, render: Callable[[Any], list[str]]) -> list[str]:
    """``render`` of the JSON object in ``path``; one RunError naming the file when it is not what torchrig wrote."""
    data = read_json(path, RunError)
    try:
        return render(data)
    except (AttributeError, KeyError, TypeError, ValueError, IndexError) as e:
        raise RunError(f"{path}: not a torchrig {path.stem} file ({type(e).__name__}: {e})") from None


def render_html(run_dir: str | Path) -> str:
    """The report page of a run directory (reads ``metrics.json``, ``limits.json``, ``report/*.png``).

    Raises:
        RunError: ``metrics.json`` or ``limits.json`` is not JSON of the structure torchrig writes.
    """
    run_dir = Path(run_dir)
    report = run_dir / "report"
    title = f"torchrig report: {run_dir.name.removesuffix('.partial')}"  # written just before the rename
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"]
    parts.append(f"<style>{_CSS}</style></head><body><h1>{html.escape(title)}</h1>")
    parts += _parts_of(run_dir / "metrics.json", _metrics_parts)
    clips = sorted(report.glob("clip_*.png"))
    if clips:
        parts.append("<h2>Error over time, per clip</h2>")
        parts += [_img(p, p.stem[len("clip_") :]) for p in clips]
    lim_path = run_dir / "limits.json"
    if lim_path.is_file():
        parts += _parts_of(lim_path, _limits_parts)
        if (report / "rom.png").is_file():
            parts.append(_img(report / "rom.png", "each joint's limit, sampled range and clip range"))
    if (run_dir / "worst_pose.png").is_file():
        parts.append("<h2>Worst held-out pose</h2>" + _img(run_dir / "worst_pose.png", "worst held-out pose"))
    if (report / "viewer.html").is_file():
        parts.append("<h2>Viewer</h2><p><code>viewer.html</code> (next to this file) plays each clip, source and "
                     "converted rig side by side. It loads files, so serve the run directory: "
                     "<code>torchrig view RUN_DIR</code> or <code>python -m http.server</code> in it, then open "
                     "<code>http://localhost:8000/report/viewer.html</code>.</p>")  # fmt: skip
    parts.append("</body></html>\n")
    return "\n".join(parts)


def _metrics_parts(m: dict) -> list[str]:
    src = m.get("source", {})
    parts = []
    summary = [
        ["source", src.get("name")],
        ["source file", src.get("file", src.get("kind"))],
        ["source SHA-256", src.get("sha256")],
        ["deformer", src.get("deformer")],
        ["vertices", m.get("num_vertices")],
        ["joints", m.get("num_joints")],
        ["helpers", m.get("helpers")],
        ["influences (K)", m.get("influences")],
        ["sampling", m.get("sampling")],
        ["units", m.get("units")],
        ["bbox diagonal", m.get("bbox_diagonal")],
        ["conversion seconds", sum(m.get("fit_seconds", {}).values()) or None],
    ]
    parts.append("<h2>Summary</h2>" + _table(summary, None))
    head = ["set", "poses", "RMSE", "max", "RMSE %", "max %", "LBS-only RMSE %", "LBS-only max %"]
    parts.append("<h2>Error vs the source (runtime path: rig.glb + controller.onnx)</h2>")
    parts.append("<p>% = percent of the rest mesh's bounding-box diagonal; LBS-only = the same skeleton refit "
                 "without helpers.</p>")  # fmt: skip
    parts.append(_table(_metrics_rows(m.get("sets", {}), m.get("baseline_lbs", {})), head))
    if "before_refine" in m:
        rows = [[k, v.get("rmse_pct"), v.get("max_pct")] for k, v in m["before_refine"].items()]
        parts.append("<h3>Before refine (through the controller)</h3>" + _table(rows, ["set", "RMSE %", "max %"]))
    if m.get("fit_seconds"):
        rows = [[k, v] for k, v in m["fit_seconds"].items()]
        parts.append("<h3>Seconds per stage</h3>" + _table(rows, ["stage", "seconds"]))
    return parts


def _limits_parts(lim: dict) -> list[str]:
    parts = [f"<h2>Range of motion (rom: {html.escape(str(lim.get('rom')))})</h2>"]
    rows = [
        [r["name"], r["parent"], r["swing_deg"], r["twist_min_deg"], r["twist_max_deg"],
         r.get("clip_swing_deg"), r.get("clip_twist_min_deg"), r.get("clip_twist_max_deg")]
        for r in lim["joints"]
    ]  # fmt: skip
    parts.append(_table(rows, ["joint", "parent", "swing", "twist min", "twist max", "clip swing",
                               "clip twist min", "clip twist max"]))  # fmt: skip
    return parts


def write_html(run_dir: str | Path) -> Path:
    """Write ``run_dir/report/index.html``; returns its path."""
    out = Path(run_dir) / "report" / "index.html"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(render_html(run_dir), encoding="utf-8")
    return out
