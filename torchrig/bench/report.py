"""The benchmark report: Markdown tables and verdicts of a benchmark summary, and the splice into a document.

Everything here reads the summary dict of :func:`torchrig.bench.runner.run_benchmark` (plain JSON); nothing is
measured here. Numbers are printed as measured; a cell is ``-`` where a job did not run and ``FAILED`` where it
failed (the errors are listed under the tables). Sections, each present when its jobs ran: the main table
(held-out RMSE of every method per case, then per case), the verdicts, fit time per stage, runtime cost, export
parity, the error-vs-helpers sweep, and the side-by-side comparison (the whole ``torchrig convert`` command
against the peer: time, fidelity, targets, details). The plots are :mod:`torchrig.bench.plots`.
"""

from __future__ import annotations

import math
import statistics

from torchrig.bench.cases import CASES
from torchrig.bench.methods import ROW_LABELS

__all__ = [
    "case_rows",
    "render_markdown",
    "verdicts",
    "sweep_table",
    "versus_pairs",
    "set_label",
    "timing_rows",
    "fidelity_rows",
    "criteria_lines",
    "markers",
    "splice",
    "MAIN_ROWS",
    "PEER_ROW",
]


def markers(name: str = "bench") -> tuple[str, str]:
    """The comments around a generated section called ``name`` in a Markdown document."""
    return f"<!-- {name}:begin -->", f"<!-- {name}:end -->"


def splice(existing: str, generated: str, name: str = "bench") -> str:
    """``existing`` with the text between the :func:`markers` of ``name`` replaced by ``generated`` (the section
    appended, between its markers, when ``existing`` has none); everything else is kept."""
    begin, end = markers(name)
    block = f"{begin}\n{generated.rstrip()}\n{end}"
    a, b = existing.find(begin), existing.find(end)
    if a < 0 or b < a:
        return (existing.rstrip() + "\n\n" if existing.strip() else "") + block + "\n"
    return existing[:a] + block + existing[b + len(end) :]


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


# ------------------------------------------------------------------------------------------ collection
def _ok(res: dict | None) -> bool:
    return res is not None and "error" not in res


def _main_key(case: str, method: str, sampling: str, helpers: int) -> str:
    return f"{case}.{method}.{sampling}.H{helpers}"


def _case_helpers(summary: dict, case: str) -> int | None:
    for res in summary["results"].values():
        if res["job"]["case"] == case and res["job"].get("case_helpers") is not None:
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


def _f(x, fmt: str = ".3f", unit: str = "") -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return format(x, fmt) + unit


# ------------------------------------------------------------------------------------------ verdicts
def _test(row) -> float:
    return row["errors"]["test"]["rmse_pct"] if isinstance(row, dict) else float("nan")


def verdicts(summary: dict) -> list[dict]:
    """Per case, the comparisons of the main table: ``{"case", "lbs_source", checks...}`` (None where not measured)."""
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


# ------------------------------------------------------------------------------------------ side by side
#: the peer's row of the ``dembones`` method
PEER_ROW = "dembones_resolved"
#: torchrig's stages as ``metrics.json`` ``fit_seconds`` names them
STAGES = ("sampling", "fit", "controller", "refine", "export", "evaluate")
#: the peer's stages (``detail.cpu_seconds`` / ``seconds`` of its rows)
PEER_STAGES = ("fit", "convert", "controller", "resolve")


def versus_pairs(summary: dict):
    """``(case, H, convert result or None, peer result or None)`` of the side-by-side comparison, in order."""
    opts, res = summary.get("options", {}), summary["results"]
    hs = sorted({int(h) for h in [*opts.get("versus_helpers", []), *opts.get("curve_helpers", [])]})
    for c in opts.get("versus_cases", []):
        for h in hs:
            t, p = res.get(_main_key(c, "convert", "two_step", h)), res.get(_main_key(c, "dembones", "two_step", h))
            if t is not None or p is not None:
                yield c, h, t, p


def _peer_row(res: dict | None, row: str = PEER_ROW) -> dict | None:
    if not _ok(res):
        return None
    return next((r for r in res.get("rows", []) if r["row"] == row), None)


def timing_rows(summary: dict) -> list[dict]:
    """Per timed (case, H): torchrig's whole command and its stages, the peer's stages, and the ratios.

    Returns:
        ``[{"case", "H", "torchrig_wall", "torchrig_cpu", "stages": {..}, "peer_wall", "peer_cpu",
        "peer_stage_cpu": {..}, "ratio_cpu", "ratio_wall", "failed": [..]}]`` (None where missing).
    """
    out = []
    for c, h, t, p in versus_pairs(summary):
        if not ((t and t["job"].get("timed")) or (p and p["job"].get("timed"))):
            continue
        row = {"case": c, "H": h, "torchrig_wall": None, "torchrig_cpu": None, "stages": {}, "peer_wall": None,
               "peer_cpu": None, "peer_stage_cpu": {}, "ratio_cpu": None, "ratio_wall": None, "failed": []}  # fmt: skip
        if _ok(t):
            row.update(torchrig_wall=t["convert"]["wall_seconds"], torchrig_cpu=t["convert"]["cpu_seconds"],
                       stages=t["stage_seconds"])  # fmt: skip
        elif t:
            row["failed"].append("torchrig")
        pr = _peer_row(p)
        if pr is not None:
            cpu = pr["detail"].get("cpu_seconds", {})
            row.update(peer_wall=sum(pr["seconds"].get(s, 0.0) for s in PEER_STAGES),
                       peer_cpu=sum(cpu.get(s, 0.0) for s in PEER_STAGES), peer_stage_cpu=cpu)  # fmt: skip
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
    for c, h, t, p in versus_pairs(summary):
        te = t["errors"] if _ok(t) else {}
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


def set_label(s: str, poses: int | None = None) -> str:
    """A pose set's name in the tables: ``test`` -> ``random (N held-out)``, ``clip:walk`` -> ``clip walk``."""
    n = f"{poses} " if poses else ""
    return {"test": f"random ({n}held-out)", "train": f"training ({n}poses)"}.get(s, s.replace("clip:", "clip "))


def _load_text(summary: dict) -> str:
    loads = [x[1] for x in summary.get("load_samples", [])]
    if not loads:
        return "no load samples"
    return (f"1-minute load average sampled every 30 s: min {min(loads):.2f}, median {statistics.median(loads):.2f}, "
            f"max {max(loads):.2f} ({len(loads)} samples)")  # fmt: skip


def criteria_lines(summary: dict) -> list[str]:
    """Per timed (case, H), the comparison's targets: time ratio <= 1.0x, held-out random ratio <= 0.5x, no pose
    set worse than the peer (ratio <= 1.0x)."""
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


def _detail_lines(summary: dict) -> list[str]:
    """Helpers inserted, fit rounds, per-pose training RMSE of both fits, the pose-set check, peak memory."""
    out = ["| case | H | torchrig helpers | rounds | torchrig per-pose fit, train % | peer per-pose fit, train % | "
           "peer re-solve: train % before -> after | same training poses | torchrig / peer peak RSS MB |",
           "|---|---:|---:|---:|---:|---:|---|---|---|"]  # fmt: skip
    for c, h, t, p in versus_pairs(summary):
        tk = t if _ok(t) else {}
        d = (_peer_row(p) or {"detail": {}})["detail"]
        same = tk.get("sets", {})
        same_s = "-" if not same else "yes" if same.get("same_train_poses") else f"NO ({same['max_abs_diff']:.3g})"
        rss_t = tk.get("process", tk.get("convert", {})).get("max_rss_mb")
        rss_p = p.get("process", {}).get("max_rss_mb") if _ok(p) else None
        out.append(
            f"| {c} | {h} | {tk.get('helpers', '-')} | {tk.get('rounds', '-')} | "
            f"{_f(tk.get('fit_train_rmse_pct'), '.4f')} | {_f(d.get('fit_train_rmse_pct'), '.4f')} | "
            f"{_f(d.get('resolve_train_rmse_pct_before'), '.4f')} -> "
            f"{_f(d.get('resolve_train_rmse_pct_after'), '.4f')} | {same_s} | {_f(rss_t, '.0f')} / {_f(rss_p, '.0f')} |"
        )
    return out


def _versus_section(summary: dict) -> list[str]:
    """The side-by-side comparison: time, fidelity, targets, details (empty without its jobs)."""
    timing, fid = timing_rows(summary), fidelity_rows(summary)
    if not timing and not fid:
        return []
    lines = [
        "",
        "### Time: the whole `torchrig convert` command vs the peer (Dem Bones + LASSO + NNLS re-solve)",
        "",
        f"{summary.get('options', {}).get('parallel', 1)} case(s) at a time; {_load_text(summary)}.",
        "",
        "CPU = user + system seconds of the `torchrig convert` call (`time.process_time`, every thread), the work",
        "done whatever the machine's load; the peer's is the sum of its stages (Dem Bones, conversion, controller,",
        "re-solve), without loading and evaluation. torchrig's stage seconds are wall seconds from its `metrics.json`",
        "(`fit_seconds`). Ratio = torchrig / peer.",
        "",
        "| case | H | torchrig wall s | torchrig CPU s | "
        + " | ".join(f"{s} s" for s in STAGES)
        + " | peer wall s | peer CPU s ("
        + " + ".join(PEER_STAGES)
        + ") | ratio CPU | ratio wall |",
        "|---|---:|---:|---:|" + "---:|" * len(STAGES) + "---:|---|---:|---:|",
    ]
    for r in timing:
        pc = r["peer_stage_cpu"]
        parts = " + ".join(_f(pc.get(s), ".1f") for s in PEER_STAGES) if pc else ""
        lines.append(
            f"| {r['case']} | {r['H']} | {_f(r['torchrig_wall'], '.1f')} | {_f(r['torchrig_cpu'], '.1f')} | "
            + " | ".join(_f(r["stages"].get(s), ".1f") for s in STAGES)
            + f" | {_f(r['peer_wall'], '.1f')} | {_f(r['peer_cpu'], '.1f')}{f' ({parts})' if parts else ''} | "
            f"{_f(r['ratio_cpu'], '.2f', 'x')} | {_f(r['ratio_wall'], '.2f', 'x')} |"
        )
    lines += [
        "",
        "### Fidelity: held-out RMSE, % of the bounding-box diagonal, through each method's controller",
        "",
        "torchrig: the run's `metrics.json` (runtime path, `rig.glb` + `controller.onnx`); peer: `dembones_resolved`",
        "through its LASSO controller (torch); in brackets the peer without the re-solve. Both trained on the same",
        "poses (those the conversion selected); ratio = torchrig / peer.",
        "",
        "| case | H | pose set | torchrig % | peer % (no re-solve) | ratio |",
        "|---|---:|---|---:|---:|---:|",
    ]
    for r in fid:
        peer = f"{_f(r['peer'], '.4f')} ({_f(r['peer_no_resolve'], '.4f')})"
        name = set_label(r["set"], r["poses"])
        lines.append(f"| {r['case']} | {r['H']} | {name} | {_f(r['torchrig'], '.4f')} | {peer} | "
                     f"{_f(r['ratio'], '.2f', 'x')} |")  # fmt: skip
    lines += ["", "### Targets of the comparison", "", *criteria_lines(summary)]
    lines += ["", "### Details of the comparison", "", *_detail_lines(summary)]
    return lines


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
    m = {k: "?" for k in ("cpu", "cores", "memory", "platform", "python", "torch", "onnxruntime", "py-dem-bones",
                          "threads", "commit")} | summary.get("machine", {})  # fmt: skip
    lb, la = m.get("load_before", []), m.get("load_after", [])
    parts = [
        f"Command: `{command}`",
        "",
        f"Machine: {m['cpu']}, {m['cores']} cores, {m['memory']} RAM; {m['platform']}; Python {m['python']}, "
        f"torch {m['torch']}, onnxruntime {m['onnxruntime']}, py-dem-bones {m['py-dem-bones']}; "
        f"{m['threads']} thread(s) per job (torch and OpenMP); commit {m['commit']}.",
        f"Load average (1, 5, 15 min) before: {', '.join(f'{x:.2f}' for x in lb)}; after: "
        f"{', '.join(f'{x:.2f}' for x in la)}. Total wall time {summary.get('wall_seconds', 0.0) / 60:.1f} min.",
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
        parts += ["", "### Verdicts, per case", "", note, ""]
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
    parts += _versus_section(summary)
    # --- failures
    failed = [(k, r["error"]) for k, r in summary["results"].items() if "error" in r]
    if failed:
        parts += ["", "### Failed jobs", ""]
        for k, err in failed:
            parts += [f"- `{k}`:", "", "```", err.strip()[-2000:], "```"]
    return "\n".join(parts) + "\n"
