"""The benchmark report: Markdown tables and verdicts of a benchmark summary, and the splice into a document.

Everything here reads the summary dict of :func:`torchrig.bench.runner.run_benchmark` (plain JSON); nothing is
measured here. Numbers are printed as measured; a cell is ``-`` where a job did not run and ``FAILED`` where it
failed (the errors are listed under the tables). Sections, each present when its jobs ran: the main table
(held-out RMSE of every method per case, then per case), the verdicts, fit time per stage, runtime cost, export
parity, the error-vs-helpers sweep, and the side-by-side comparison (:mod:`torchrig.bench.versus`: the whole
``torchrig convert`` command against the peer). The plots are :mod:`torchrig.bench.plots`.
"""

from __future__ import annotations

import math

from torchrig.bench.cases import CASES
from torchrig.bench.common import cell, md_table, ok, result_key
from torchrig.bench.methods import ROW_LABELS
from torchrig.bench.versus import versus_section

__all__ = [
    "case_rows",
    "render_markdown",
    "verdicts",
    "sweep_table",
    "markers",
    "splice",
    "MAIN_ROWS",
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
        key = result_key(case, method, sampling, 0 if method == "lbs" else H)
        res = results.get(key)
        if res is None:
            continue
        if not ok(res):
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
                res = results.get(result_key(case, job, "two_step", int(h)))
                if ok(res):
                    for r in res["rows"]:
                        if r["row"] == name:
                            table.setdefault(row, {})[int(h)] = r["errors"]["test"]["rmse_pct"]
        if table:
            out[case] = table
    return out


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
        cells += [cell(st.get(k), ".2f") for k in stages] + [cell(nr["seconds"]["fit"], ".2f")]
        if isinstance(db, dict):
            cells += [cell(db["detail"].get("solver_seconds"), ".2f"), cell(db["seconds"]["fit"], ".2f")]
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
    out = ["", "### Fit time per stage (non-rigid helpers; Dem Bones at the same H)", "", md_table(head, body)]
    return out + (["", *goal] if goal else [])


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
                s = cell(_test(x), ".4f")
                cells.append(f"**{s}**" if best is not None and _test(x) == best else s)
        body.append([c, str(_case_helpers(summary, c))] + cells)
    if body:
        parts += ["", "### Held-out RMSE, % of the bounding-box diagonal (best in bold)", "",
                  md_table(head, body)]  # fmt: skip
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
                _label(r), str(x["helpers"]), str(x["influences"]), cell(e["rmse"], ".3g"), cell(e["rmse_pct"], ".4f"),
                cell(e["max"], ".3g"), cell(e["max_pct"], ".3f"),
                "-" if clip is None else f"{clip['rmse_pct']:.4f} / {clip['max_pct']:.3f}",
                cell(x["errors"]["train"]["rmse_pct"], ".4f"), cell(x["detail"].get("fit_train_rmse_pct"), ".4f"),
                cell(sec.get("fit"), ".2f"),
                cell(sec.get("controller"), ".2f"), cell(sec.get("refine"), ".2f"), cell(_total(sec), ".2f"),
                f"{x['rss_peak']:.0f} ({x['rss_start']:.0f})",
            ])  # fmt: skip
        parts.append(md_table(head, body))
    # --- criteria (of the main table's cases; the side-by-side comparison has its own targets)
    vs = [v for v in verdicts(summary) if case_rows(summary, v["case"])]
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
                cell(v.get("time_ratio_vs_dembones"), ".2f"), _yes(v.get("error_le_dembones")),
                cell(v.get("final_time_ratio_vs_dembones"), ".2f"), _yes(v.get("final_error_le_dembones")),
            ])  # fmt: skip
        parts.append(md_table(head, body))
    parts += _stage_section(summary, cases)
    # --- runtime cost and parity
    rt_body, par_body = [], []
    for c in cases:
        H = _case_helpers(summary, c)
        res = summary["results"].get(result_key(c, "nonrigid", "two_step", H if H is not None else -1))
        if not ok(res):
            continue
        if "runtime" in res:
            cost = res["runtime"]["cost"]
            cells = [c, str(res["vertices"]), str(res["joints"]), str(res["rows"][-1]["helpers"])]
            for b in ("1", "256"):
                if b not in cost:
                    cells += ["-"] * 5
                    continue
                ms, ratio = cost[b]["ms_per_frame"], cost[b]["ratio"]
                cells += [cell(ms["source"], ".3f"), cell(ms["converted_torch"], ".3f"),
                          cell(ms.get("converted_runtime"), ".3f"), cell(ratio["converted_torch"], ".2f"),
                          cell(ratio.get("converted_runtime"), ".2f")]  # fmt: skip
            rt_body.append(cells)
        if "parity" in res:
            p = res["parity"]
            torch_test = res["rows"][-1]["errors"]["test"]["rmse_pct"]
            par_body.append([c, cell(p["max_abs_vs_torch"], ".2e"), cell(p["max_pct_vs_torch"], ".2e"),
                             cell(torch_test, ".5f"), cell(p["errors"]["test"]["rmse_pct"], ".5f")])  # fmt: skip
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
        parts.append(md_table(head, rt_body))
    if par_body:
        parts += ["", "### Export parity: the exported files (RuntimeRig) vs the in-memory rig, held-out poses", ""]
        parts.append(md_table(["case", "max abs difference", "max difference %", "held-out RMSE % (torch)",
                                "held-out RMSE % (files)"], par_body))  # fmt: skip
    # --- sweep
    sweep = sweep_table(summary)
    if sweep:
        hs = sorted({h for t in sweep.values() for pts in t.values() for h in pts})
        body = []
        for c, t in sweep.items():
            for r, pts in t.items():
                body.append([c, _label(r)] + [cell(pts.get(h), ".4f") for h in hs])
        parts += ["", "### Held-out RMSE % vs number of helpers", "",
                  md_table(["case", "method"] + [f"H={h}" for h in hs], body)]  # fmt: skip
    parts += versus_section(summary)
    # --- failures
    failed = [(k, r["error"]) for k, r in summary["results"].items() if "error" in r]
    if failed:
        parts += ["", "### Failed jobs", ""]
        for k, err in failed:
            parts += [f"- `{k}`:", "", "```", err.strip()[-2000:], "```"]
    return "\n".join(parts) + "\n"
