"""The side-by-side comparison's tables: the whole ``torchrig convert`` command against the peer (Dem Bones + LASSO +
NNLS re-solve) on the same poses, per case and helper count: time, fidelity, targets, details.

Reads the summary dict of :func:`torchrig.bench.runner.run_benchmark` (the ``convert`` and ``dembones`` results of
the cases in ``options["versus_cases"]``); :func:`versus_section` is its section of the report
(:func:`torchrig.bench.report.render_markdown`).
"""

from __future__ import annotations

import statistics

from torchrig.bench.common import cell, ok, result_key

__all__ = [
    "PEER_ROW",
    "versus_pairs",
    "timing_rows",
    "fidelity_rows",
    "set_label",
    "criteria_lines",
    "placement_lines",
    "versus_section",
]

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
            t, p = res.get(result_key(c, "convert", "two_step", h)), res.get(result_key(c, "dembones", "two_step", h))
            if t is not None or p is not None:
                yield c, h, t, p


def _peer_row(res: dict | None, row: str = PEER_ROW) -> dict | None:
    if not ok(res):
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
        if ok(t):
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
        te = t["errors"] if ok(t) else {}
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


#: the comparison's targets: wall time ratio (and on meshes of at least LARGE_MESH vertices), random-pose ratio
TIME_TARGET, LARGE_TIME_TARGET, LARGE_MESH, RANDOM_TARGET = 1.0, 0.5, 5000, 0.7


def _verdict(value: float | None, limit: float) -> str:
    return "-" if value is None else ("yes" if value <= limit else "no") + f" ({value:.2f}x)"


def _random_rmse(fid: list[dict], case: str, h: int) -> tuple[float | None, float | None]:
    row = next((f for f in fid if f["case"] == case and f["H"] == h and f["set"] == "test"), None)
    return (row["torchrig"], row["peer"]) if row else (None, None)


def _gain(before: float | None, after: float | None) -> float | None:
    return None if before is None or after is None or before <= 0 else 1.0 - after / before


def criteria_lines(summary: dict) -> list[str]:
    """Per timed (case, H), the comparison's targets: whole-command wall seconds <= 1.0x the peer's fit (<= 0.5x on
    meshes of 5k vertices or more); at the largest timed H, held-out random-pose RMSE <= 0.7x the peer's, no pose
    set worse than the peer's, and torchrig's relative gain from the smallest to the largest timed H at least the
    peer's."""
    fid = fidelity_rows(summary)
    res, hs = summary["results"], sorted(int(h) for h in summary.get("options", {}).get("versus_helpers", []))
    lo, hi = (hs[0], hs[-1]) if hs else (None, None)
    wall = f"wall ratio <= {TIME_TARGET}x (<= {LARGE_TIME_TARGET}x at >= {LARGE_MESH:,} vertices)"
    gain = f"random gain H = {lo} -> {hi}: torchrig / peer, torchrig >= peer"
    out = [f"| case | vertices | H | {wall} | random ratio <= {RANDOM_TARGET}x | every set <= 1.0x (worst) | {gain} |",
           "|---|---:|---:|---|---|---|---|"]  # fmt: skip
    for r in timing_rows(summary):
        c, h = r["case"], r["H"]
        t = res.get(result_key(c, "convert", "two_step", h))
        nv = t.get("num_vertices") if ok(t) else None
        limit = LARGE_TIME_TARGET if nv is not None and nv >= LARGE_MESH else TIME_TARGET
        sets = [f["ratio"] for f in fid if f["case"] == c and f["H"] == h and f["set"] != "train"]
        sets = [x for x in sets if x is not None]
        rnd, worst, gain = "-", "-", "-"
        if h == hi:  # the fidelity targets are those of the largest timed helper count
            a, b = _random_rmse(fid, c, h)
            rnd = _verdict(a / b if a is not None and b else None, RANDOM_TARGET)
            worst = _verdict(max(sets) if sets else None, 1.0)
            (a4, b4), (a8, b8) = _random_rmse(fid, c, lo), (a, b)
            gt, gp = _gain(a4, a8), _gain(b4, b8)
            if gt is not None and gp is not None:
                gain = f"{100 * gt:.1f} % / {100 * gp:.1f} %: " + ("yes" if gt >= gp else "no")
        out.append(f"| {c} | {cell(nv, ',')} | {h} | {_verdict(r['ratio_wall'], limit)} | {rnd} | {worst} | {gain} |")
    return out


def placement_lines(summary: dict) -> list[str]:
    """Per (case, H): torchrig's helpers (parent joint, region size, held-back gain through the stand-in
    controller, from ``metrics.json`` ``fit``), the helpers it replaced (``fit.rejected_helpers``: parent, held-back
    gain), its fit -> controller loss, and the peer's helper parents."""
    out = ["| case | H | torchrig helpers: parent (region vertices, held-back gain %) | replaced: parent (gain %) "
           "| fit -> controller RMSE ratio | peer helper parents |", "|---|---:|---|---|---:|---|"]  # fmt: skip
    for c, h, t, p in versus_pairs(summary):
        fit = t.get("fit", {}) if ok(t) else {}
        helpers = fit.get("helpers") or []
        if not helpers:
            continue
        tr = ", ".join(f"{x['parent']} ({x.get('region_size', '-')}, {cell(_pct(x.get('heldback_gain')), '+.1f')})"
                       for x in helpers)  # fmt: skip
        rejected = fit.get("rejected_helpers") or []
        rj = ", ".join(f"{x['parent']} ({cell(_pct(x.get('heldback_gain')), '+.1f')})" for x in rejected) or "-"
        peer = (_peer_row(p) or {"detail": {}})["detail"].get("helper_parents")
        out.append(f"| {c} | {h} | {tr} | {rj} | {cell(fit.get('controller_loss_ratio'), '.2f')} | "
                   f"{', '.join(peer) if peer else '-'} |")  # fmt: skip
    return out


def _pct(x: float | None) -> float | None:
    return None if x is None else 100.0 * x


def _detail_lines(summary: dict) -> list[str]:
    """Helpers inserted, fit rounds, per-pose training RMSE of both fits, the pose-set check, peak memory."""
    out = ["| case | H | torchrig helpers | rounds | torchrig per-pose fit, train % | peer per-pose fit, train % | "
           "peer re-solve: train % before -> after | same training poses | torchrig / peer peak RSS MB |",
           "|---|---:|---:|---:|---:|---:|---|---|---|"]  # fmt: skip
    for c, h, t, p in versus_pairs(summary):
        tk = t if ok(t) else {}
        d = (_peer_row(p) or {"detail": {}})["detail"]
        same = tk.get("sets", {})
        same_s = "-" if not same else "yes" if same.get("same_train_poses") else f"NO ({same['max_abs_diff']:.3g})"
        rss_t = tk.get("process", tk.get("convert", {})).get("max_rss_mb")
        rss_p = p.get("process", {}).get("max_rss_mb") if ok(p) else None
        out.append(
            f"| {c} | {h} | {tk.get('helpers', '-')} | {tk.get('rounds', '-')} | "
            f"{cell(tk.get('fit_train_rmse_pct'), '.4f')} | {cell(d.get('fit_train_rmse_pct'), '.4f')} | "
            f"{cell(d.get('resolve_train_rmse_pct_before'), '.4f')} -> "
            f"{cell(d.get('resolve_train_rmse_pct_after'), '.4f')} | {same_s} | "
            f"{cell(rss_t, '.0f')} / {cell(rss_p, '.0f')} |"
        )
    return out


def versus_section(summary: dict) -> list[str]:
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
        parts = " + ".join(cell(pc.get(s), ".1f") for s in PEER_STAGES) if pc else ""
        lines.append(
            f"| {r['case']} | {r['H']} | {cell(r['torchrig_wall'], '.1f')} | {cell(r['torchrig_cpu'], '.1f')} | "
            + " | ".join(cell(r["stages"].get(s), ".1f") for s in STAGES)
            + f" | {cell(r['peer_wall'], '.1f')} | {cell(r['peer_cpu'], '.1f')}{f' ({parts})' if parts else ''} | "
            f"{cell(r['ratio_cpu'], '.2f', 'x')} | {cell(r['ratio_wall'], '.2f', 'x')} |"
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
        peer = f"{cell(r['peer'], '.4f')} ({cell(r['peer_no_resolve'], '.4f')})"
        name = set_label(r["set"], r["poses"])
        lines.append(f"| {r['case']} | {r['H']} | {name} | {cell(r['torchrig'], '.4f')} | {peer} | "
                     f"{cell(r['ratio'], '.2f', 'x')} |")  # fmt: skip
    lines += ["", "### Targets of the comparison", "", *criteria_lines(summary)]
    lines += ["", "### Where the helpers go", "", *placement_lines(summary)]
    lines += ["", "### Details of the comparison", "", *_detail_lines(summary)]
    return lines
