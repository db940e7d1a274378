#!/usr/bin/env python
"""Scaling curves of the SSDS fit in V, Q, J and H (see torchrig/bench/scaling.py for what a point measures).

    python scripts/bench_scaling.py [--device cpu|cuda] [--threads 1] [--quick] [--axes V Q J H]
                                    [--repeats 1] [--json runs/bench_scaling.json] [--plot docs/bench_scaling.png]
                                    [--out docs/benchmarks.md]

``--out`` replaces the text between ``<!-- scaling:begin -->`` and ``<!-- scaling:end -->`` in that
file (appends the section when the markers are absent). ``--quick``: small axes (a smoke test).
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from torchrig.bench import scaling
from torchrig.bench.report import splice

QUICK_AXES = {"V": [500, 1000, 2000], "Q": [50, 100, 200], "J": [4, 8], "H": [1, 2]}
QUICK_MID = {"V": 1000, "Q": 100, "J": 8, "H": 2}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu", help="cpu (default) or cuda")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    p.add_argument("--quick", action="store_true", help="small axes (a smoke test)")
    p.add_argument("--repeats", type=int, default=1, help="fits per point, the fastest is kept (default 1)")
    p.add_argument("--axes", nargs="+", choices=list(scaling.AXES), help="axes to run (default all)")
    p.add_argument("--json", default="runs/bench_scaling.json", help="raw results (default runs/bench_scaling.json)")
    p.add_argument("--plot", default="runs/bench_scaling.png", help="PNG plot (default runs/bench_scaling.png)")
    p.add_argument("--out", help="Markdown file whose scaling section is replaced (e.g. docs/benchmarks.md)")
    args = p.parse_args(argv)
    axes = dict(QUICK_AXES if args.quick else scaling.AXES)
    if args.axes:
        axes = {k: v for k, v in axes.items() if k in args.axes}
    mid = QUICK_MID if args.quick else scaling.MID
    result = scaling.run_scaling(axes, mid, device=args.device, threads=args.threads, repeats=args.repeats)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(result, indent=1))
    scaling.plot_scaling(result, args.plot)
    command = "python scripts/bench_scaling.py " + " ".join(shlex.quote(a) for a in argv)
    section = scaling.render_markdown(result, command.strip())
    if args.out:
        out = Path(args.out)
        out.write_text(splice(out.read_text() if out.is_file() else "", section, scaling.SECTION))
    print(section)
    print("slopes (fit):", {k: round(v, 2) for k, v in result["slopes"].items()})
    return 0


if __name__ == "__main__":
    sys.exit(main())
