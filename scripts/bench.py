#!/usr/bin/env python
"""Benchmark torchrig against LBS-only, rigid helpers and Dem Bones on every demo rig and shared asset.

    python scripts/bench.py [--quick] [--cases NAME ...] [--methods NAME ...] [--no-sweep] [--no-ablation]
                            [--threads 1] [--work runs/bench] [--out docs/benchmarks.md]
                            [--plot docs/bench_error_vs_helpers.png] [--reuse] [--inprocess] [key=value ...]

Per case and method: held-out RMSE and max error (absolute and % of the bbox diagonal), helpers and
influences, fit time per stage, peak memory (each job in its own process); the runtime cost per frame
of the converted rig against the source rig (ratios measured in one process); the sampling ablation
(two-step vs random poses at equal budget); held-out error vs number of helpers (table and PNG).
Trailing ``key=value`` arguments override every case's config (e.g. ``refine.iterations=50``).
Dem Bones needs the optional ``py-dem-bones`` package (the ``bench`` extra).

``--quick`` runs a smaller version (four cases, one sweep case with H in {0, 1, 2}, 100 held-out
poses, shorter timings). The Markdown report goes to ``--out`` (default: ``<work>/benchmarks.md``) and
is printed; the raw results are in ``<work>/summary.json``. When ``--out`` exists and holds the markers
``<!-- bench:begin -->`` / ``<!-- bench:end -->``, only the text between them is replaced (so
``docs/benchmarks.md`` keeps its hand-written analysis). ``--render SUMMARY_JSON`` re-renders a stored
run without running anything.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
from pathlib import Path

from torchrig.bench.cases import CASES
from torchrig.bench.report import plot_error_vs_helpers, render_markdown, splice_report
from torchrig.bench.runner import BenchOptions, run_benchmark
from torchrig.errors import TorchrigError

QUICK_CASES = ["cylinder", "psd_arm", "riggedsimple_dqs", "riggedsimple_deltamush"]


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="a smaller, faster benchmark")
    p.add_argument("--cases", nargs="+", help=f"cases of the main table (default all: {', '.join(CASES)})")
    p.add_argument("--methods", nargs="+", help="methods (default all: lbs rigid nonrigid dembones)")
    p.add_argument("--sweep-cases", nargs="*", help="cases of the error-vs-helpers sweep (default cylinder psd_arm)")
    p.add_argument("--sweep-helpers", nargs="+", type=int, help="helper counts of the sweep (default 0 1 2 4)")
    p.add_argument("--no-sweep", action="store_true", help="skip the error-vs-helpers sweep")
    p.add_argument("--no-ablation", action="store_true", help="skip the random-sampling ablation")
    p.add_argument("--threads", type=int, default=1, help="torch/OpenMP threads per job, every method (default 1)")
    p.add_argument("--test-poses", type=int, help="held-out random poses per case (default: the config's)")
    p.add_argument("--work", default="runs/bench", help="work directory (default runs/bench)")
    p.add_argument("--out", help="write the Markdown report here (default <work>/benchmarks.md)")
    p.add_argument("--plot", help="write the error-vs-helpers PNG here (default <work>/bench_error_vs_helpers.png)")
    p.add_argument("--reuse", action="store_true", help="keep stored results of identical jobs")
    p.add_argument("--inprocess", action="store_true", help="run jobs in this process (no per-job peak memory)")
    p.add_argument("--timeout", type=float, default=3600.0, help="seconds before a job is killed (default 3600)")
    p.add_argument("--render", metavar="SUMMARY_JSON", help="only re-render a stored summary.json (no jobs run)")
    p.add_argument("overrides", nargs="*", help="config overrides key=value applied to every case")
    args = p.parse_args(argv)
    if args.render:
        summary = json.loads(Path(args.render).read_text())
        default_dir = Path(args.render).parent
        return _write_report(summary, summary.get("command", "?"), args, default_dir)

    opts = BenchOptions(threads=args.threads, work=args.work, isolate=not args.inprocess, reuse=args.reuse,
                        overrides=list(args.overrides), job_timeout=args.timeout)  # fmt: skip
    if args.quick:
        opts.cases, opts.sweep_cases, opts.sweep_helpers = list(QUICK_CASES), ["cylinder"], [0, 1, 2]
        opts.test_poses, opts.timing_rounds, opts.timing_seconds = 100, 5, 0.3
    if args.cases:
        opts.cases = args.cases
    if args.methods:
        opts.methods = args.methods
    if args.sweep_cases is not None:
        opts.sweep_cases = args.sweep_cases
    if args.sweep_helpers:
        opts.sweep_helpers = args.sweep_helpers
    if args.no_sweep:
        opts.sweep_cases = []
    if args.no_ablation:
        opts.sampling_ablation = False
    if args.test_poses is not None:
        opts.test_poses = args.test_poses
    for bad in [x for x in [*opts.cases, *opts.sweep_cases] if x not in CASES]:
        p.error(f"unknown case {bad!r}; valid cases: {', '.join(CASES)}")
    if any("=" not in o for o in opts.overrides):
        p.error(f"overrides must be key=value, got {opts.overrides}")

    try:
        summary = run_benchmark(opts, log=lambda s: print(s, flush=True))
    except TorchrigError as e:  # a bad override or config: a clear message, no traceback
        print(f"error: {e}", file=sys.stderr)
        return 2
    summary["command"] = ("python scripts/bench.py " + " ".join(shlex.quote(a) for a in argv)).strip()
    work = Path(opts.work)
    work.mkdir(parents=True, exist_ok=True)
    (work / "summary.json").write_text(json.dumps(summary, indent=1))
    print(f"raw results: {work / 'summary.json'}")
    return _write_report(summary, summary["command"], args, work)


def _write_report(summary: dict, command: str, args, default_dir: Path) -> int:
    """Plot + Markdown; an existing ``--out`` file keeps everything outside its generated section."""
    plot = Path(args.plot) if args.plot else default_dir / "bench_error_vs_helpers.png"
    made = plot_error_vs_helpers(summary, plot)
    out = Path(args.out) if args.out else default_dir / "benchmarks.md"
    md = render_markdown(summary, command)
    if made is not None:
        md += f"\n![held-out error vs helpers]({os.path.relpath(made, out.parent)})\n"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(splice_report(out.read_text() if out.is_file() else "", md))
    print(md)
    print(f"report: {out}; plot: {made}")
    return 1 if any("error" in r for r in summary["results"].values()) else 0


if __name__ == "__main__":
    sys.exit(main())
