"""The benchmark report: machine description, Markdown tables, verdicts and the error-vs-helpers plot.

Everything here reads the summary dict of :func:`torchrig.bench.runner.run_benchmark` (plain JSON);
nothing is measured here. Numbers are printed as measured; a cell is ``-`` where a job did not run and
``FAILED`` where it failed (the error is listed under the tables).
"""

from __future__ import annotations

import math
import os
import platform
import subprocess
import sys
from importlib.metadata import version
from pathlib import Path

from torchrig.bench.cases import CASES
from torchrig.bench.methods import ROW_LABELS

__all__ = [
    "machine_info",
    "case_rows",
    "render_markdown",
    "plot_error_vs_helpers",
    "verdicts",
    "sweep_table",
    "splice_report",
    "BEGIN",
    "END",
]

#: markers of the generated section of a hand-written report
BEGIN, END = "<!-- bench:begin -->", "<!-- bench:end -->"


def splice_report(existing: str, generated: str) -> str:
    """``existing`` with the text between :data:`BEGIN` and :data:`END` replaced by ``generated``
    (``generated`` alone, between the markers, when ``existing`` has no such section)."""
    block = f"{BEGIN}\n{generated.rstrip()}\n{END}"
    a, b = existing.find(BEGIN), existing.find(END)
    if a < 0 or b < a:
        return block + "\n"
    return existing[:a] + block + existing[b + len(END) :]


#: main-table rows in display order (``@random``: the same method on random training poses)
MAIN_ROWS = (
    "lbs",
    "rigid",
    "rigid_refined",
    "nonrigid",
    "nonrigid_refined",
    "dembones",
    "dembones_resolved",
    "nonrigid@random",
    "nonrigid_refined@random",
)
SWEEP_ROWS = ("nonrigid", "nonrigid_refined", "rigid", "rigid_refined", "dembones", "dembones_resolved")


def _label(row: str) -> str:
    base, _, sampling = row.partition("@")
    label = ROW_LABELS.get(base, base)
    return f"{label}, random poses" if sampling else label


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _version(module: str) -> str:
    try:
        return version(module)
    except Exception:  # noqa: BLE001 - a missing package is reported as such
        return "not installed"


def machine_info(threads: int) -> dict:
    """CPU, memory, versions, thread setting, load averages and the checkout's commit."""
    mem = "unknown"
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                mem = f"{int(line.split()[1]) / 2**20:.1f} GiB"
    except OSError:
        pass
    try:
        root = Path(__file__).resolve().parents[2]
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, timeout=10).stdout.strip() or "unknown"  # fmt: skip
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.strip()  # fmt: skip
        commit += " (with uncommitted changes)" if dirty else ""
    except (OSError, subprocess.SubprocessError):
        commit = "unknown"
    return {
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "memory": mem,
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "torch": _version("torch"),
        "onnxruntime": _version("onnxruntime"),
        "py-dem-bones": _version("py-dem-bones"),
        "threads": threads,
        "load_before": list(os.getloadavg()),
        "commit": commit,
    }


# ------------------------------------------------------------------------------------------ collection
def _ok(res: dict | None) -> bool:
    return res is not None and "error" not in res


def _main_key(case: str, method: str, sampling: str, helpers: int) -> str:
    return f"{case}.{method}.{sampling}.H{helpers}"


def _case_helpers(summary: dict, case: str) -> int | None:
    for res in summary["results"].values():
        if res["job"]["case"] == case and "case_helpers" in res["job"]:
            return int(res["job"]["case_helpers"])
    return None


def _row_entry(res: dict, row: dict) -> dict:
    rss = res.get("rss_mb", {})
    stages = [s for s in row["seconds"] if s in rss]
    peak = max((rss[s] for s in stages), default=float("nan"))
    return dict(row, rss_start=rss.get("start", float("nan")), rss_peak=peak,
                process_rss=res.get("process", {}).get("max_rss_mb", float("nan")))  # fmt: skip


def case_rows(summary: dict, case: str) -> dict[str, dict | str]:
    """Main-table rows of ``case``: ``{row key: row dict}`` (or ``"FAILED: ..."``), keys of :data:`MAIN_ROWS`."""
    H = _case_helpers(summary, case)
    out: dict[str, dict | str] = {}
    if H is None:
        return out
    results = summary["results"]
    for method, sampling, suffix in [("lbs", "two_step", ""), ("rigid", "two_step", ""), ("nonrigid", "two_step", ""),
                                     ("dembones", "two_step", ""), ("nonrigid", "random", "@random")]:  # fmt: skip
        key = _main_key(case, method, sampling, 0 if method == "lbs" else H)
        res = results.get(key)
        if res is None:
            continue
        if not _ok(res):
            out[method + suffix] = "FAILED"
            continue
        for row in res["rows"]:
            out[row["row"] + suffix] = _row_entry(res, row)
    return {k: out[k] for k in MAIN_ROWS if k in out}


def _clip_metrics(errors: dict) -> dict | None:
    """Pooled RMSE / max over every ``clip:*`` set (RMSE weighted by poses)."""
    clips = [m for k, m in errors.items() if k.startswith("clip:")]
    if not clips:
        return None
    n = sum(m["poses"] for m in clips)
    return {
        "rmse_pct": math.sqrt(sum(m["rmse_pct"] ** 2 * m["poses"] for m in clips) / n),
        "max_pct": max(m["max_pct"] for m in clips),
    }


def _total(seconds: dict) -> float:
    return float(sum(seconds.values()))


def _f(x, fmt: str = ".3f") -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return format(x, fmt)


# ------------------------------------------------------------------------------------------ verdicts
def _test(row) -> float:
    return row["errors"]["test"]["rmse_pct"] if isinstance(row, dict) else float("nan")


def verdicts(summary: dict) -> list[dict]:
    """Per case, the issue's criteria: ``{"case", "lbs_source", checks...}`` (None where not measured)."""
    out = []
    for case in _cases(summary):
        rows = case_rows(summary, case)
        final = rows.get("nonrigid_refined")
        v = {"case": case, "lbs_source": CASES[case].lbs_source if case in CASES else False}

        def lt(a, b):
            return None if not isinstance(a, dict) or not isinstance(b, dict) else _test(a) < _test(b)

        v["beats_lbs"] = lt(final, rows.get("lbs"))
        v["beats_rigid"] = lt(final, rows.get("rigid"))
        v["beats_rigid_refined"] = lt(final, rows.get("rigid_refined"))
        v["unrefined_beats_rigid"] = lt(rows.get("nonrigid"), rows.get("rigid"))
        v["two_step_beats_random"] = lt(final, rows.get("nonrigid_refined@random"))
        v["two_step_beats_random_unrefined"] = lt(rows.get("nonrigid"), rows.get("nonrigid@random"))
        nr, db = rows.get("nonrigid"), rows.get("dembones")
        if isinstance(nr, dict) and isinstance(db, dict):
            v["time_ratio_vs_dembones"] = _total(nr["seconds"]) / max(_total(db["seconds"]), 1e-12)
            v["fit_ratio_vs_dembones"] = nr["seconds"]["fit"] / max(db["seconds"]["fit"], 1e-12)
            v["error_le_dembones"] = _test(nr) <= _test(db)
            if isinstance(final, dict):
                v["final_time_ratio_vs_dembones"] = _total(final["seconds"]) / max(_total(db["seconds"]), 1e-12)
                v["final_error_le_dembones"] = _test(final) <= _test(db)
        out.append(v)
    return out


def _cases(summary: dict) -> list[str]:
    seen = []
    for res in summary["results"].values():
        c = res["job"]["case"]
        if c not in seen:
            seen.append(c)
    order = list(CASES)
    return sorted(seen, key=lambda c: order.index(c) if c in order else len(order))


# ------------------------------------------------------------------------------------------ sweep
def sweep_table(summary: dict) -> dict[str, dict[str, dict[int, float]]]:
    """``{case: {row: {H: held-out RMSE %}}}`` for the sweep cases and helper counts of the options."""
    opts, results = summary["options"], summary["results"]
    method_of = {"nonrigid": "nonrigid", "nonrigid_refined": "nonrigid", "rigid": "rigid", "rigid_refined": "rigid",
                 "dembones": "dembones", "dembones_resolved": "dembones"}  # fmt: skip
    out: dict[str, dict[str, dict[int, float]]] = {}
    for case in opts.get("sweep_cases", []):
        table: dict[str, dict[int, float]] = {}
        for h in opts.get("sweep_helpers", []):
            for row in SWEEP_ROWS:
                method = method_of[row]
                if method not in opts.get("methods", []):
                    continue
                job, name = ("lbs", "lbs") if h == 0 and method != "dembones" else (method, row)
                res = results.get(_main_key(case, job, "two_step", int(h)))
                if _ok(res):
                    for r in res["rows"]:
                        if r["row"] == name:
                            table.setdefault(row, {})[int(h)] = r["errors"]["test"]["rmse_pct"]
        if table:
            out[case] = table
    return out


def save_figure(fig, path: str | Path, **savefig_kwargs) -> Path:
    """Write a matplotlib figure to ``path`` (its folder created) and close it; returns the path."""
    import matplotlib.pyplot as plt  # lazy: matplotlib (~1 s) only when a plot is written

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, **savefig_kwargs)
    plt.close(fig)
    return path


def plot_error_vs_helpers(summary: dict, path: str | Path) -> Path | None:
    """PNG: held-out RMSE (% of bbox diagonal) vs number of helpers, one panel per sweep case."""
    table = sweep_table(summary)
    table = {c: t for c, t in table.items() if t}
    if not table:
        return None
    import matplotlib  # lazy: matplotlib (~1 s) only where the plot is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    styles = {"nonrigid": ("C0", "o", "--"), "nonrigid_refined": ("C0", "o", "-"), "rigid": ("C1", "s", "--"),
              "rigid_refined": ("C1", "s", "-"), "dembones": ("C2", "^", "--"),
              "dembones_resolved": ("C2", "^", "-")}  # fmt: skip
    fig, axes = plt.subplots(1, len(table), figsize=(5.2 * len(table), 4.2), dpi=110, squeeze=False)
    for ax, (case, rows) in zip(axes[0], table.items(), strict=True):
        for row, pts in rows.items():
            hs = sorted(pts)
            color, marker, ls = styles.get(row, ("k", "x", "-"))
            ax.plot(hs, [pts[h] for h in hs], color=color, marker=marker, linestyle=ls, label=_label(row))
        ax.set_title(case)
        ax.set_xlabel("helper bones H")
        ax.set_ylabel("held-out RMSE (% of bbox diagonal)")
        ax.set_yscale("log")
        ax.set_xticks(sorted({h for pts in rows.values() for h in pts}))
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("Held-out error vs number of helpers (through each method's controller)")
    fig.tight_layout()
    return save_figure(fig, path)


# ------------------------------------------------------------------------------------------ markdown
def _stage_section(summary: dict, cases: list[str]) -> list[str]:
    """Where the fit time goes: SSDS sub-stages (non-rigid) and Dem Bones' solver share; the big_arm goal."""
    body, goal = [], []
    stages = ("prepare", "weights", "helpers", "insertion", "evaluate")
    for c in cases:
        rows = case_rows(summary, c)
        nr, db = rows.get("nonrigid"), rows.get("dembones")
        if not isinstance(nr, dict):
            continue
        st = nr["detail"].get("fit_stages", {})
        cells = [c, str(nr["helpers"]), str(nr["detail"].get("rounds", "-"))]
        cells += [_f(st.get(k), ".2f") for k in stages] + [_f(nr["seconds"]["fit"], ".2f")]
        if isinstance(db, dict):
            cells += [_f(db["detail"].get("solver_seconds"), ".2f"), _f(db["seconds"]["fit"], ".2f")]
        else:
            cells += ["-", "-"]
        body.append(cells)
        if c == "big_arm":
            fit_mb = nr["rss_peak"] - nr["rss_start"]
            goal.append(
                f"big_arm (the speed case, goal: fit with up to 4 helpers in under 60 s and under 2 GB): SSDS fit "
                f"{nr['seconds']['fit']:.1f} s + controller {nr['seconds'].get('controller', 0.0):.1f} s with "
                f"H = {nr['helpers']}; peak RSS of the job after fit + controller {nr['rss_peak']:.0f} MB, of which "
                f"{fit_mb:.0f} MB above the {nr['rss_start']:.0f} MB resident before fitting (torch, the source "
                f"rig and the pose sets)."
            )
            fin = rows.get("nonrigid_refined")
            if isinstance(fin, dict):
                goal[-1] += (
                    f" With refine: {fin['seconds'].get('refine', 0.0):.1f} s more, peak RSS {fin['rss_peak']:.0f} MB."
                )
    if not body:
        return []
    head = ["case", "H", "rounds"] + [f"SSDS {k} s" for k in stages] + ["SSDS fit s", "Dem Bones solver s",
                                                                         "Dem Bones fit s"]  # fmt: skip
    out = ["", "### Fit time per stage (non-rigid helpers; Dem Bones at the same H)", "", _md_table(head, body)]
    return out + (["", *goal] if goal else [])


def _md_table(head: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _yes(x) -> str:
    return "-" if x is None else ("yes" if x else "**no**")


def render_markdown(summary: dict, command: str) -> str:
    """The whole report (Markdown) of a benchmark summary, headed by the command that produced it."""
    m = summary["machine"]
    lb, la = m.get("load_before", []), m.get("load_after", [])
    parts = [
        f"Command: `{command}`",
        "",
        f"Machine: {m['cpu']}, {m['cores']} cores, {m['memory']} RAM; {m['platform']}; Python {m['python']}, "
        f"torch {m['torch']}, onnxruntime {m['onnxruntime']}, py-dem-bones {m['py-dem-bones']}; "
        f"{m['threads']} thread(s) per job (torch and OpenMP); commit {m['commit']}.",
        f"Load average (1, 5, 15 min) before: {', '.join(f'{x:.2f}' for x in lb)}; after: "
        f"{', '.join(f'{x:.2f}' for x in la)}. Total wall time {summary['wall_seconds'] / 60:.1f} min.",
    ]
    cases = _cases(summary)
    # --- summary of held-out RMSE
    present = [r for r in MAIN_ROWS if any(r in case_rows(summary, c) for c in cases)]
    head = ["case", "H"] + [_label(r) for r in present]
    body = []
    for c in cases:
        rows = case_rows(summary, c)
        if not rows:
            continue
        vals = {r: _test(rows[r]) for r in present if isinstance(rows.get(r), dict)}
        best = min(vals.values()) if vals else None
        cells = []
        for r in present:
            x = rows.get(r)
            if x is None:
                cells.append("-")
            elif not isinstance(x, dict):
                cells.append(str(x))
            else:
                s = _f(_test(x), ".4f")
                cells.append(f"**{s}**" if best is not None and _test(x) == best else s)
        body.append([c, str(_case_helpers(summary, c))] + cells)
    if body:
        parts += ["", "### Held-out RMSE, % of the bounding-box diagonal (best in bold)", "",
                  _md_table(head, body)]  # fmt: skip
    # --- per-case tables
    for c in cases:
        rows = case_rows(summary, c)
        if not rows:
            continue
        prep = summary["results"].get(f"{c}.prepare", {}).get("prepare", {})
        desc = CASES[c].description if c in CASES else ""
        parts += ["", f"### {c}: {desc}", ""]
        if prep:
            parts.append(
                f"{prep['vertices']} vertices, {prep['joints']} joints, bbox diagonal {prep['bbox_diagonal']:.4g}; "
                f"{prep['train_poses']} training poses (two-step sampling {prep['two_step_seconds']:.2f} s, random "
                f"{prep['random_seconds']:.2f} s), {prep['test_poses']} held-out poses, {prep['clips']} clip(s)."
            )
            parts.append("")
        head = ["method", "H", "K", "held-out RMSE", "RMSE %", "max", "max %", "clips RMSE % / max %",
                "train RMSE %", "per-pose fit RMSE %", "fit s", "controller s", "refine s", "total s",
                "peak RSS MB (start)"]  # fmt: skip
        body = []
        for r, x in rows.items():
            if not isinstance(x, dict):
                body.append([_label(r), x] + ["-"] * (len(head) - 2))
                continue
            e, sec = x["errors"]["test"], x["seconds"]
            clip = _clip_metrics(x["errors"])
            body.append([
                _label(r), str(x["helpers"]), str(x["influences"]), _f(e["rmse"], ".3g"), _f(e["rmse_pct"], ".4f"),
                _f(e["max"], ".3g"), _f(e["max_pct"], ".3f"),
                "-" if clip is None else f"{clip['rmse_pct']:.4f} / {clip['max_pct']:.3f}",
                _f(x["errors"]["train"]["rmse_pct"], ".4f"), _f(x["detail"].get("fit_train_rmse_pct"), ".4f"),
                _f(sec.get("fit"), ".2f"),
                _f(sec.get("controller"), ".2f"), _f(sec.get("refine"), ".2f"), _f(_total(sec), ".2f"),
                f"{x['rss_peak']:.0f} ({x['rss_start']:.0f})",
            ])  # fmt: skip
        parts.append(_md_table(head, body))
    # --- criteria
    vs = verdicts(summary)
    if vs:
        note = (
            "`final` = non-rigid helpers + refine; errors are held-out RMSE; time ratios are torchrig / Dem "
            "Bones at equal H on the same training poses (fit + controller; `final` adds refine)."
        )
        parts += ["", "### The issue's criteria, per case", "", note, ""]
        head = ["case", "final < LBS", "final < rigid", "final < rigid + refine", "unrefined < rigid",
                "two-step < random (final)",
                "two-step < random (unrefined)", "fit+ctrl time / Dem Bones", "unrefined err <= Dem Bones",
                "final time / Dem Bones", "final err <= Dem Bones"]  # fmt: skip
        body = []
        for v in vs:
            name = v["case"] + (" (LBS source)" if v["lbs_source"] else "")
            body.append([
                name, _yes(v["beats_lbs"]), _yes(v["beats_rigid"]), _yes(v["beats_rigid_refined"]),
                _yes(v["unrefined_beats_rigid"]),
                _yes(v["two_step_beats_random"]), _yes(v["two_step_beats_random_unrefined"]),
                _f(v.get("time_ratio_vs_dembones"), ".2f"), _yes(v.get("error_le_dembones")),
                _f(v.get("final_time_ratio_vs_dembones"), ".2f"), _yes(v.get("final_error_le_dembones")),
            ])  # fmt: skip
        parts.append(_md_table(head, body))
    parts += _stage_section(summary, cases)
    # --- runtime cost and parity
    rt_body, par_body = [], []
    for c in cases:
        H = _case_helpers(summary, c)
        res = summary["results"].get(_main_key(c, "nonrigid", "two_step", H if H is not None else -1))
        if not _ok(res):
            continue
        if "runtime" in res:
            cost = res["runtime"]["cost"]
            cells = [c, str(res["vertices"]), str(res["joints"]), str(res["rows"][-1]["helpers"])]
            for b in ("1", "256"):
                if b not in cost:
                    cells += ["-"] * 5
                    continue
                ms, ratio = cost[b]["ms_per_frame"], cost[b]["ratio"]
                cells += [_f(ms["source"], ".3f"), _f(ms["converted_torch"], ".3f"),
                          _f(ms.get("converted_runtime"), ".3f"), _f(ratio["converted_torch"], ".2f"),
                          _f(ratio.get("converted_runtime"), ".2f")]  # fmt: skip
            rt_body.append(cells)
        if "parity" in res:
            p = res["parity"]
            torch_test = res["rows"][-1]["errors"]["test"]["rmse_pct"]
            par_body.append([c, _f(p["max_abs_vs_torch"], ".2e"), _f(p["max_pct_vs_torch"], ".2e"),
                             _f(torch_test, ".5f"), _f(p["errors"]["test"]["rmse_pct"], ".5f")])  # fmt: skip
    if rt_body:
        note = (
            "ms per frame = median call time / batch; ratio = source / converted (> 1: the converted rig is "
            "cheaper), all timed round-robin in one process. `torch` = controller forward + LBS in torch (no "
            "grad); `runtime` = the exported files through onnxruntime + numpy (`RuntimeRig.deform`)."
        )
        parts += ["", "### Runtime cost per frame (non-rigid + refine rig vs its source)", "", note, ""]
        head = ["case", "V", "J", "H"]
        for b in ("1", "256"):
            head += [f"source ms (b{b})", f"torch ms (b{b})", f"runtime ms (b{b})", f"ratio torch (b{b})",
                     f"ratio runtime (b{b})"]  # fmt: skip
        parts.append(_md_table(head, rt_body))
    if par_body:
        parts += ["", "### Export parity: the exported files (RuntimeRig) vs the in-memory rig, held-out poses", ""]
        parts.append(_md_table(["case", "max abs difference", "max difference %", "held-out RMSE % (torch)",
                                "held-out RMSE % (files)"], par_body))  # fmt: skip
    # --- sweep
    sweep = sweep_table(summary)
    if sweep:
        hs = sorted({h for t in sweep.values() for pts in t.values() for h in pts})
        body = []
        for c, t in sweep.items():
            for r, pts in t.items():
                body.append([c, _label(r)] + [_f(pts.get(h), ".4f") for h in hs])
        parts += ["", "### Held-out RMSE % vs number of helpers", "",
                  _md_table(["case", "method"] + [f"H={h}" for h in hs], body)]  # fmt: skip
    # --- failures
    failed = [(k, r["error"]) for k, r in summary["results"].items() if "error" in r]
    if failed:
        parts += ["", "### Failed jobs", ""]
        for k, err in failed:
            parts += [f"- `{k}`:", "", "```", err.strip()[-2000:], "```"]
    return "\n".join(parts) + "\n"
