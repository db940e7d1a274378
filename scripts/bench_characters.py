#!/usr/bin/env python
"""Side by side on the character cases: the whole ``scripts/train.py`` command vs Dem Bones + LASSO + NNLS re-solve.

    OMP_NUM_THREADS=1 python scripts/bench_characters.py [--cases NAME ...] [--helpers 4 8] [--curve-helpers 16]
        [--work /tmp/bench_chars] [--parallel 1] [--out docs/benchmarks.md] [--plot docs/bench_characters.png]
        [--no-reuse] [--render] [key=value ...]

Per case (default: the four character cases) and helper count: torchrig's whole conversion command (wall and
CPU seconds, each stage's seconds, held-out errors through the runtime path from its ``metrics.json``) and,
right after it in the same process tree, the strongest peer (``dembones_resolved`` of
``torchrig.bench.methods``: Dem Bones with the skeleton locked + LASSO controller + NNLS weight re-solve)
fitted on the training poses that run selected, evaluated on the same held-out sets; the ratios; then the
``--curve-helpers`` for the error-vs-H plot. Every job is a fresh process with one thread (``--threads``).

Results are cached per job in ``<work>/results`` (a rerun resumes; ``--no-reuse`` runs everything again);
``--render`` only rewrites the report from them. The Markdown tables go between the markers
``<!-- bench_characters:begin -->`` / ``<!-- bench_characters:end -->`` of ``--out`` (appended when absent) and
to ``<work>/report.md``. Trailing ``key=value`` overrides go to both methods' configs (smoke tests).
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from torchrig.bench.characters import CHARACTER_CASES, job_key, load_results, plan, run_all
from torchrig.bench.characters_report import plot_error_vs_h, render, splice


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cases", nargs="+", default=list(CHARACTER_CASES), help="benchmark cases (default: characters)")
    p.add_argument("--helpers", nargs="+", type=int, default=[4, 8], help="timed helper counts (default 4 8)")
    p.add_argument("--curve-helpers", nargs="*", type=int, default=[16], help="extra H of the error curve (16)")
    p.add_argument("--methods", nargs="+", default=["torchrig", "peer"], help="torchrig, peer or both (default)")
    p.add_argument("--work", default="/tmp/bench_chars", help="work directory (default /tmp/bench_chars)")
    p.add_argument("--threads", type=int, default=1, help="threads per job (default 1)")
    p.add_argument("--parallel", type=int, default=1, help="cases run at the same time (default 1)")
    p.add_argument("--timeout", type=float, default=7200.0, help="seconds before a job is killed (default 7200)")
    p.add_argument("--out", help="Markdown file whose generated section is replaced (default: only <work>/report.md)")
    p.add_argument("--plot", help="error-vs-H PNG (default <work>/bench_characters.png)")
    p.add_argument("--no-reuse", action="store_true", help="rerun jobs that have a stored result")
    p.add_argument("--render", action="store_true", help="only render the stored results (no job runs)")
    p.add_argument("overrides", nargs="*", help="config overrides key=value for both methods")
    args = p.parse_args(argv)
    if any("=" not in o for o in args.overrides):
        p.error(f"overrides must be key=value, got {args.overrides}")
    try:
        units = plan(args.cases, args.helpers, args.curve_helpers, args.work, args.threads, args.overrides,
                     tuple(args.methods))  # fmt: skip
    except KeyError as e:
        p.error(str(e.args[0]))
    work = Path(args.work)
    command = "python scripts/bench_characters.py " + " ".join(shlex.quote(a) for a in argv)
    keys = [job_key(j) for u in units for j in u]
    if args.render:
        summary = json.loads((work / "summary.json").read_text()) if (work / "summary.json").is_file() else {}
        summary["results"] = load_results(args.work)
    else:
        summary = run_all(units, args.work, reuse=not args.no_reuse, parallel=args.parallel, timeout=args.timeout,
                          log=lambda s: print(s, flush=True))  # fmt: skip
        summary["command"] = command.strip()
        (work / "summary.json").write_text(json.dumps(summary, indent=1))
    summary["results"] = {k: summary["results"][k] for k in keys if k in summary["results"]}
    if (work / "load.txt").is_file():  # every sample of the measurement, across restarts (resumed runs)
        text = (work / "load.txt").read_text().splitlines()
        summary["load_samples"] = [[float(x) for x in line.split()] for line in text if len(line.split()) == 2]
    summary.setdefault("command", command.strip())
    plot = Path(args.plot) if args.plot else work / "bench_characters.png"
    made = plot_error_vs_h(summary, plot)
    md = render(summary, plot_path=made, out=Path(args.out) if args.out else None)
    (work / "report.md").write_text(md)
    if args.out:
        out = Path(args.out)
        out.write_text(splice(out.read_text() if out.is_file() else "", md))
    print(md)
    failed = [k for k in keys if "error" in summary["results"].get(k, {"error": "missing"})]
    if failed:
        print(f"missing or failed jobs: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
