#!/usr/bin/env python
"""Benchmark torchrig against LBS-only, rigid helpers and Dem Bones, and side by side with the strongest peer.

    python scripts/bench.py [--quick | --characters | --blender] [--cases NAME ...] [--methods NAME ...] [--no-sweep]
                            [--no-ablation] [--versus NAME ...] [--versus-helpers 4 8] [--curve-helpers 16]
                            [--threads 1] [--parallel 1] [--work runs/bench] [--out docs/benchmarks.md]
                            [--section bench] [--plot PNG] [--reuse] [--inprocess] [--render] [key=value ...]

The main table, per case and method: held-out RMSE and max error (absolute and % of the bbox diagonal),
helpers and influences, fit time per stage, peak memory (each job in its own process); the runtime cost per
frame of the converted rig against the source rig; the sampling ablation (two-step vs random poses at equal
budget); held-out error vs number of helpers (table and PNG). The side-by-side comparison (``--versus``): per
case and helper count the whole ``torchrig convert`` command (time, stage seconds, errors through the runtime
path from its ``metrics.json``) and the peer (Dem Bones with the skeleton locked + LASSO + NNLS re-solve) on the
poses that run selected. Trailing ``key=value`` arguments override every case's config. Dem Bones needs the
optional ``py-dem-bones`` package (the ``bench`` extra).

``--quick``: four small cases, one sweep case with H in {0, 1, 2}, 100 held-out poses, shorter timings.
``--characters``: the side-by-side comparison alone on the character cases (biped and quadruped, DQS and Delta
Mush; CesiumMan, DQS and Delta Mush; the 1,728-vertex quadruped, Delta Mush; H = 4, 8 timed; 16 for the
curve). ``--blender``: the same comparison on the Blender-source cases (``blender_cesiumman_pv_cs``,
``blender_biped_pv_cs``, ``blender_quadruped_pv_cs``: Preserve Volume + Corrective Smooth, evaluated by Blender;
the extra ``torchrig[blender]``), each ``.blend`` built where its config points when missing; any of them can also
be named in ``--versus`` or ``--cases`` (no default list holds them). The Markdown report goes to ``--out``
(default ``<work>/benchmarks.md``) between the markers ``<!-- SECTION:begin -->`` / ``<!-- SECTION:end -->``
(``--section``, default ``bench``; ``bench_characters`` with ``--characters``, ``bench_blender`` with
``--blender``), the rest of the file kept, and is printed; the raw results are in
``<work>/summary.json`` and ``<work>/results``. ``--render`` only rewrites the report from the stored results.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
from pathlib import Path

from torchrig.bench.cases import BLENDER_CHARACTER_CASES, CASES, CHARACTER_CASES
from torchrig.bench.plots import plot_error_vs_helpers, plot_versus
from torchrig.bench.report import render_markdown, splice
from torchrig.bench.runner import BenchOptions, job_key, load_results, plan_jobs, run_benchmark
from torchrig.errors import TorchrigError

QUICK_CASES = ["cylinder", "psd_arm", "riggedsimple_dqs", "riggedsimple_deltamush"]


def _options(args: argparse.Namespace) -> BenchOptions:
    opts = BenchOptions(threads=args.threads, parallel=args.parallel, work=args.work, isolate=not args.inprocess,
                        reuse=args.reuse, overrides=list(args.overrides), job_timeout=args.timeout)  # fmt: skip
    if args.quick:
        opts.cases, opts.sweep_cases, opts.sweep_helpers = list(QUICK_CASES), ["cylinder"], [0, 1, 2]
        opts.test_poses, opts.timing_rounds, opts.timing_seconds = 100, 5, 0.3
    if args.characters:
        opts.cases, opts.sweep_cases, opts.versus_cases = [], [], list(CHARACTER_CASES)
    if args.blender:
        opts.cases, opts.sweep_cases, opts.versus_cases = [], [], list(BLENDER_CHARACTER_CASES)
    for name in ("cases", "methods", "sweep_cases", "sweep_helpers", "versus_helpers", "curve_helpers"):
        if getattr(args, name) is not None:
            setattr(opts, name, list(getattr(args, name)))
    if args.versus is not None:
        opts.versus_cases = list(args.versus)
    if args.no_sweep:
        opts.sweep_cases = []
    if args.no_ablation:
        opts.sampling_ablation = False
    if args.test_poses is not None:
        opts.test_poses = args.test_poses
    return opts


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="a smaller, faster benchmark")
    p.add_argument("--characters", action="store_true", help="the side-by-side comparison on the character cases")
    p.add_argument("--blender", action="store_true", help="the side-by-side comparison on the Blender-source cases "
                   f"({', '.join(BLENDER_CHARACTER_CASES)}; needs bpy)")  # fmt: skip
    p.add_argument("--cases", nargs="*", help=f"cases of the main table (default all: {', '.join(CASES)})")
    p.add_argument("--methods", nargs="+", help="methods (default all: lbs rigid nonrigid dembones)")
    p.add_argument("--sweep-cases", nargs="*", help="cases of the error-vs-helpers sweep (default cylinder psd_arm)")
    p.add_argument("--sweep-helpers", nargs="+", type=int, help="helper counts of the sweep (default 0 1 2 4)")
    p.add_argument("--no-sweep", action="store_true", help="skip the error-vs-helpers sweep")
    p.add_argument("--no-ablation", action="store_true", help="skip the random-sampling ablation")
    p.add_argument("--versus", nargs="*", help="cases of the side-by-side comparison (default none; also the "
                   f"Blender cases {', '.join(BLENDER_CHARACTER_CASES)})")  # fmt: skip
    p.add_argument("--versus-helpers", nargs="+", type=int, help="its timed helper counts (default 4 8)")
    p.add_argument("--curve-helpers", nargs="*", type=int, help="its further helper counts, untimed (default 16)")
    p.add_argument("--threads", type=int, default=1, help="torch/OpenMP threads per job, every method (default 1)")
    p.add_argument("--parallel", type=int, default=1, help="cases run at the same time (default 1)")
    p.add_argument("--test-poses", type=int, help="held-out random poses per case (default: the config's)")
    p.add_argument("--work", default="runs/bench", help="work directory (default runs/bench)")
    p.add_argument("--out", help="write the Markdown report here (default <work>/benchmarks.md)")
    p.add_argument("--section", help="the generated section's name in --out (default bench; --characters: "
                   "bench_characters; --blender: bench_blender)")  # fmt: skip
    p.add_argument("--plot", help="the error-vs-helpers PNG (default <work>/bench_error_vs_helpers.png)")
    p.add_argument("--versus-plot", help="the comparison's PNG (default <work>/bench_characters.png)")
    p.add_argument("--reuse", action="store_true", help="keep stored results of identical jobs (resume)")
    p.add_argument("--inprocess", action="store_true", help="run jobs in this process (no per-job peak memory)")
    p.add_argument("--timeout", type=float, default=7200.0, help="seconds before a job is killed (default 7200)")
    p.add_argument("--render", action="store_true", help="only rewrite the report from the stored results")
    p.add_argument("overrides", nargs="*", help="config overrides key=value applied to every case")
    args = p.parse_args(argv)
    if any("=" not in o for o in args.overrides):
        p.error(f"overrides must be key=value, got {args.overrides}")
    opts = _options(args)
    try:
        jobs = plan_jobs(opts)
    except KeyError as e:
        p.error(str(e.args[0]))
    work = Path(opts.work)
    command = ("python scripts/bench.py " + " ".join(shlex.quote(a) for a in argv)).strip()
    if args.render:
        stored = work / "summary.json"
        summary = json.loads(stored.read_text()) if stored.is_file() else {"machine": {}, "options": {}}
        summary["results"] = load_results(work)
        command = summary.get("command", command)
    else:
        try:
            summary = run_benchmark(opts, log=lambda s: print(s, flush=True))
        except TorchrigError as e:  # a bad override or config: a clear message, no traceback
            print(f"error: {e}", file=sys.stderr)
            return 2
        summary["command"] = command
        work.mkdir(parents=True, exist_ok=True)
        (work / "summary.json").write_text(json.dumps(summary, indent=1))
        print(f"raw results: {work / 'summary.json'}")
    keys = [job_key(j) for j in jobs]
    summary["results"] = {k: summary["results"][k] for k in keys if k in summary["results"]}
    section = args.section or ("bench_characters" if args.characters else "bench_blender" if args.blender else "bench")
    return _write_report(summary, command, args, work, section, keys)


def _write_report(summary: dict, command: str, args, work: Path, section: str, keys: list[str]) -> int:
    """Plots + Markdown; an existing ``--out`` file keeps everything outside its generated section."""
    out = Path(args.out) if args.out else work / "benchmarks.md"
    md = render_markdown(summary, command)
    for made, alt in [
        (plot_error_vs_helpers(summary, Path(args.plot) if args.plot else work / "bench_error_vs_helpers.png"),
         "held-out error vs helpers"),
        (plot_versus(summary, Path(args.versus_plot) if args.versus_plot else work / "bench_characters.png"),
         "held-out RMSE vs H, torchrig and the peer, per case"),
    ]:  # fmt: skip
        if made is not None:
            md += f"\n![{alt}]({os.path.relpath(made, out.parent)})\n"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(splice(out.read_text() if out.is_file() else "", md, section))
    print(md)
    failed = [k for k in keys if "error" in summary["results"].get(k, {"error": "missing"})]
    if failed:
        print(f"missing or failed jobs: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
