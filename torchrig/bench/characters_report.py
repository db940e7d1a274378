"""The report of :mod:`torchrig.bench.characters`: timing and fidelity tables, criteria, the error-vs-H plot.

Reads the summary dict of :func:`torchrig.bench.characters.run_all` (plain JSON); nothing is measured here.
A cell is ``-`` where a job did not run and ``FAILED`` where it failed (the errors are listed at the end).
"""

from __future__ import annotations

import math
import os
import statistics
from pathlib import Path

from torchrig.bench.report import save_figure

__all__ = ["BEGIN", "END", "splice", "render", "timing_rows", "fidelity_rows", "plot_error_vs_h", "PEER_ROW"]

#: markers of the generated section in ``docs/benchmarks.md``
BEGIN, END = "<!-- bench_characters:begin -->", "<!-- bench_characters:end -->"
#: the peer's row of the ``dembones`` method
PEER_ROW = "dembones_resolved"
#: torchrig's stages as ``metrics.json`` ``fit_seconds`` names them
STAGES = ("sampling", "fit", "controller", "refine", "export", "evaluate")
#: the peer's stages (``detail.cpu_seconds`` / ``seconds`` of its rows)
PEER_STAGES = ("fit", "convert", "controller", "resolve")


def splice(existing: str, generated: str) -> str:
    """``existing`` with the text between :data:`BEGIN` and :data:`END` replaced (appended when absent)."""
    block = f"{BEGIN}\n{generated.rstrip()}\n{END}"
    a, b = existing.find(BEGIN), existing.find(END)
    if a < 0 or b < a:
        return (existing.rstrip() + "\n\n" if existing.strip() else "") + block + "\n"
    return existing[:a] + block + existing[b + len(END) :]


def _cases_helpers(results: dict) -> tuple[list[str], list[int]]:
    cases, hs = [], set()
    for r in results.values():
        j = r.get("job", {})
        if j.get("case") and j["case"] not in cases:
            cases.append(j["case"])
        if "helpers" in j:
            hs.add(int(j["helpers"]))
    return cases, sorted(hs)


def _get(results: dict, case: str, method: str, h: int) -> dict | None:
    return results.get(f"{case}.{method}.H{h}")


def _pairs(summary: dict):
    """``(case, H, torchrig result or None, peer result or None)`` for every case and helper count, in order."""
    res = summary["results"]
    cases, hs = _cases_helpers(res)
    for c in cases:
        for h in hs:
            yield c, h, _get(res, c, "torchrig", h), _get(res, c, "peer", h)


def _peer_row(res: dict | None, row: str = PEER_ROW) -> dict | None:
    if not res or "error" in res:
        return None
    return next((r for r in res.get("rows", []) if r["row"] == row), None)


def _f(x, fmt: str = ".1f", unit: str = "") -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, fmt) + unit


def timing_rows(summary: dict) -> list[dict]:
    """Per timed (case, H): torchrig's whole command and stages, the peer's stages, and the ratios.

    Returns:
        ``[{"case", "H", "torchrig_wall", "torchrig_cpu", "stages": {..}, "peer_wall", "peer_cpu",
        "peer_stage_cpu": {..}, "peer_process_cpu", "ratio_cpu", "ratio_wall", "load"}]`` (None where missing).
    """
    out = []
    for c, h, t, p in _pairs(summary):
        if not ((t and t["job"].get("timed")) or (p and p["job"].get("timed"))):
            continue
        row = {"case": c, "H": h, "torchrig_wall": None, "torchrig_cpu": None, "stages": {}, "peer_wall": None,
               "peer_cpu": None, "peer_stage_cpu": {}, "peer_process_cpu": None, "ratio_cpu": None,
               "ratio_wall": None, "failed": []}  # fmt: skip
        if t and "error" not in t:
            row.update(torchrig_wall=t["process"]["wall_seconds"], torchrig_cpu=t["process"]["cpu_seconds"],
                       stages=t["stage_seconds"], helpers=t["helpers"])  # fmt: skip
        elif t:
            row["failed"].append("torchrig")
        pr = _peer_row(p)
        if pr is not None:
            cpu = pr["detail"].get("cpu_seconds", {})
            row.update(peer_wall=sum(pr["seconds"].get(s, 0.0) for s in PEER_STAGES),
                       peer_cpu=sum(cpu.get(s, 0.0) for s in PEER_STAGES), peer_stage_cpu=cpu,
                       peer_stage_wall=pr["seconds"], peer_process_cpu=p["process"]["cpu_seconds"],
                       peer_process_wall=p["process"]["wall_seconds"])  # fmt: skip
        elif p:
            row["failed"].append("peer")
        if row["torchrig_cpu"] is not None and row["peer_cpu"]:
            row["ratio_cpu"] = row["torchrig_cpu"] / row["peer_cpu"]
            row["ratio_wall"] = row["torchrig_wall"] / row["peer_wall"]
        out.append(row)
    return out


def fidelity_rows(summary: dict) -> list[dict]:
    """Per (case, H, pose set): torchrig's RMSE % (runtime path), the peer's (through its controller), ratio."""
    out = []
    for c, h, t, p in _pairs(summary):
        te = t["errors"] if t and "error" not in t else {}
        pr, pd = _peer_row(p), _peer_row(p, "dembones")
        pe = pr["errors"] if pr else {}
        for s in dict.fromkeys([*te, *pe]):
            if s == "train" and not (te.get(s) and pe.get(s)):
                continue
            a = te.get(s, {}).get("rmse_pct")
            b = pe.get(s, {}).get("rmse_pct")
            d = pd["errors"].get(s, {}).get("rmse_pct") if pd else None
            n = te.get(s, {}).get("poses") or pe.get(s, {}).get("poses")
            out.append({"case": c, "H": h, "set": s, "poses": n, "torchrig": a, "peer": b, "peer_no_resolve": d,
                        "ratio": a / b if a is not None and b else None})  # fmt: skip
    return out


def _set_label(s: str, poses: int | None = None) -> str:
    n = f"{poses} " if poses else ""
    return {"test": f"random ({n}held-out)", "train": f"training ({n}poses)"}.get(s, s.replace("clip:", "clip "))


def _load_text(summary: dict) -> str:
    loads = [x[1] for x in summary.get("load_samples", [])]
    if not loads:
        return "no load samples"
    return (f"1-minute load average sampled every 30 s: min {min(loads):.2f}, median {statistics.median(loads):.2f}, "
            f"max {max(loads):.2f} ({len(loads)} samples)")  # fmt: skip


def render(summary: dict, plot_path: Path | None = None, out: Path | None = None) -> str:
    """The Markdown section: command, machine, timing table, fidelity table, criteria, plot, failures."""
    m = summary.get("machine", {})
    counts = sorted({r["job"]["threads"] for r in summary.get("results", {}).values() if "threads" in r.get("job", {})})
    threads = " / ".join(str(n) for n in counts) or "?"
    lines = [
        "Generated by the command below (`torchrig/bench/characters.py`, `characters_report.py`).",
        "",
        "```bash",
        summary.get("command", "?"),
        "```",
        "",
        f"Commit {summary.get('commit', '?')}; {m.get('cpu', '?')}, {m.get('cores', '?')} cores, torch "
        f"{m.get('torch', '?')}; {threads} thread(s) per job, {summary.get('parallel', 1)} jobs at a time; "
        f"{_load_text(summary)}"
        + (f"; whole run {summary['wall_seconds']:.0f} s wall." if summary.get("wall_seconds") else "."),
        "",
        "### Time: the whole `scripts/train.py` command vs the peer's fit (Dem Bones + LASSO + NNLS re-solve)",
        "",
        "CPU = user + system seconds of the process (`os.wait4`), the work done whatever the machine's load; the",
        "peer's is the sum of its stages (Dem Bones, conversion, controller, re-solve; `time.process_time`), without",
        "loading and evaluation. torchrig's stage seconds are wall seconds from its `metrics.json` (`fit_seconds`).",
        "Ratio = torchrig / peer (issue 10: <= 1.0x).",
        "",
        "| case | H | torchrig wall s | torchrig CPU s | "
        + " | ".join(f"{s} s" for s in STAGES)
        + " | peer wall s | peer CPU s ("
        + " + ".join(PEER_STAGES)
        + ") | ratio CPU | ratio wall |",
        "|---|---:|---:|---:|" + "---:|" * len(STAGES) + "---:|---|---:|---:|",
    ]
    for r in timing_rows(summary):
        pc = r["peer_stage_cpu"]
        parts = " + ".join(_f(pc.get(s), ".1f") for s in PEER_STAGES) if pc else ""
        lines.append(
            f"| {r['case']} | {r['H']} | {_f(r['torchrig_wall'])} | {_f(r['torchrig_cpu'])} | "
            + " | ".join(_f(r["stages"].get(s)) for s in STAGES)
            + f" | {_f(r['peer_wall'])} | {_f(r['peer_cpu'])}{f' ({parts})' if parts else ''} | "
            f"{_f(r['ratio_cpu'], '.2f', 'x')} | {_f(r['ratio_wall'], '.2f', 'x')} |"
        )
    lines += [
        "",
        "### Fidelity: held-out RMSE, % of the bounding-box diagonal, through each method's controller",
        "",
        "torchrig: the run's `metrics.json` (runtime path, `rig.glb` + `controller.onnx`); peer: "
        "`dembones_resolved` through its LASSO controller (torch); in brackets the peer without the re-solve.",
        "Both trained on the same poses (those `train.py` selected); ratio = torchrig / peer (issue 11 at H = 8:",
        "<= 0.5x on random poses, <= 1.0x on every set).",
        "",
        "| case | H | pose set | torchrig % | peer % (no re-solve) | ratio |",
        "|---|---:|---|---:|---:|---:|",
    ]
    for r in fidelity_rows(summary):
        peer = f"{_f(r['peer'], '.4f')} ({_f(r['peer_no_resolve'], '.4f')})"
        name = _set_label(r["set"], r["poses"])
        ratio = _f(r["ratio"], ".2f", "x")
        lines.append(f"| {r['case']} | {r['H']} | {name} | {_f(r['torchrig'], '.4f')} | {peer} | {ratio} |")
    lines += ["", *criteria_lines(summary)]
    lines += ["", *detail_lines(summary)]
    if plot_path is not None:
        rel = os.path.relpath(plot_path, out.parent) if out is not None else str(plot_path)
        lines += ["", f"![held-out RMSE vs H, torchrig and the peer, per case]({rel})"]
    failed = {k: v["error"] for k, v in summary["results"].items() if "error" in v}
    if failed:
        lines += ["", "Failed jobs:", ""] + [f"- `{k}`: {v.splitlines()[0]}" for k, v in failed.items()]
    return "\n".join(lines) + "\n"


def criteria_lines(summary: dict) -> list[str]:
    """Per case: time ratio <= 1.0x at each timed H; at H = 8 random ratio <= 0.5x; no pose set worse."""
    fid = fidelity_rows(summary)
    out = ["| case | H | time ratio (CPU) <= 1.0x | random ratio <= 0.5x | every set <= 1.0x (worst) |",
           "|---|---:|---|---|---|"]  # fmt: skip
    for r in timing_rows(summary):
        sets = [f for f in fid if f["case"] == r["case"] and f["H"] == r["H"] and f["set"] != "train"]
        rnd = next((f["ratio"] for f in sets if f["set"] == "test"), None)
        ratios = [f["ratio"] for f in sets if f["ratio"] is not None]
        worst = max(ratios) if ratios else None
        t = "-" if r["ratio_cpu"] is None else ("yes" if r["ratio_cpu"] <= 1.0 else "no") + f" ({r['ratio_cpu']:.2f}x)"
        rr = "-" if rnd is None else ("yes" if rnd <= 0.5 else "no") + f" ({rnd:.2f}x)"
        w = "-" if worst is None else ("yes" if worst <= 1.0 else "no") + f" ({worst:.2f}x)"
        out.append(f"| {r['case']} | {r['H']} | {t} | {rr} | {w} |")
    return out


def detail_lines(summary: dict) -> list[str]:
    """Helpers inserted, fit rounds, per-pose training RMSE of both fits, the pose-set check, peak memory."""
    out = ["| case | H | torchrig helpers | rounds | torchrig per-pose fit, train % | peer per-pose fit, train % | "
           "peer re-solve: train % before -> after | same training poses | torchrig / peer peak RSS MB | "
           "peer job CPU s (with loading, evaluation) |",
           "|---|---:|---:|---:|---:|---:|---|---|---|---:|"]  # fmt: skip
    for c, h, t, p in _pairs(summary):
        if not t and not p:
            continue
        tk = t if t and "error" not in t else {}
        pr = _peer_row(p) or {"detail": {}}
        d = pr["detail"]
        same = tk.get("sets", {})
        same_s = "-" if not same else "yes" if same.get("same_train_poses") else f"NO ({same['max_abs_diff']:.3g})"
        rss_t = tk.get("process", {}).get("max_rss_mb")
        rss_p = p.get("process", {}).get("max_rss_mb") if p and "error" not in p else None
        out.append(
            f"| {c} | {h} | {tk.get('helpers', '-')} | {tk.get('rounds', '-')} | "
            f"{_f(tk.get('fit_train_rmse_pct'), '.4f')} | {_f(d.get('fit_train_rmse_pct'), '.4f')} | "
            f"{_f(d.get('resolve_train_rmse_pct_before'), '.4f')} -> "
            f"{_f(d.get('resolve_train_rmse_pct_after'), '.4f')} | {same_s} | "
            f"{_f(rss_t, '.0f')} / {_f(rss_p, '.0f')} | "
            f"{_f(p.get('process', {}).get('cpu_seconds') if p and 'error' not in p else None)} |"
        )
    return out


def plot_error_vs_h(summary: dict, path: Path) -> Path | None:
    """Held-out RMSE % vs H per case (random poses solid, clips dotted), torchrig and the peer; None if no data."""
    import matplotlib  # lazy: matplotlib is only needed to draw the plot

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: as above

    fid = fidelity_rows(summary)
    cases = list(dict.fromkeys(f["case"] for f in fid))
    if not cases:
        return None
    n = len(cases)
    cols = min(2, n)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(6 * cols, 4 * rows), squeeze=False)
    for ax, c in zip(axes.flat, cases, strict=False):
        for key, color, label in (("torchrig", "tab:blue", "torchrig"), ("peer", "tab:red", "Dem Bones+LASSO+NNLS")):
            sets = list(dict.fromkeys(f["set"] for f in fid if f["case"] == c and f["set"] != "train"))
            for s in sets:
                pts = sorted((f["H"], f[key]) for f in fid if f["case"] == c and f["set"] == s and f[key] is not None)
                if not pts:
                    continue
                style = "-o" if s == "test" else ":."
                ax.plot([x for x, _ in pts], [y for _, y in pts], style, color=color,
                        label=f"{label}, {_set_label(s)}")  # fmt: skip
        ax.set_title(c)
        ax.set_xlabel("helpers H")
        ax.set_ylabel("held-out RMSE, % of bbox diagonal")
        ax.set_xscale("log", base=2)
        hs = sorted({f["H"] for f in fid})
        ax.set_xticks(hs, [str(h) for h in hs])
        ax.set_xlim(min(hs) / 1.3, max(hs) * 1.3)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    fig.tight_layout()
    return save_figure(fig, path, dpi=90)
