#!/usr/bin/env python
"""Summarise finished runs as a Markdown table (held-out error through the runtime path vs the LBS-only baseline).

python scripts/summarize_runs.py runs/cylinder runs/big_arm ...
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dirs", nargs="+", type=Path)
    args = parser.parse_args(argv)
    print("| run | source | V | H | K | test RMSE % | test max % | LBS-only RMSE % | LBS-only max % | RMSE ratio | "
          "clips RMSE % (LBS-only) | conversion s |")  # fmt: skip
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|")
    for d in args.run_dirs:
        f = d / "metrics.json"
        if not f.is_file():
            print(f"error: {f} not found (not a finished run)", file=sys.stderr)
            return 2
        m = json.loads(f.read_text())
        t, b = m["sets"]["test"], m.get("baseline_lbs", {}).get("test")
        clips = [k for k in m["sets"] if k.startswith("clip:")]
        clip_txt = ", ".join(
            f"{m['sets'][k]['rmse_pct']:.3f}" + (f" ({m['baseline_lbs'][k]['rmse_pct']:.3f})" if b else "")
            for k in clips
        )
        V = m.get("num_vertices", "")
        ratio = f"{b['rmse'] / t['rmse']:.1f}x" if b and t["rmse"] > 0 else ""
        src = m["source"].get("deformer", "")
        print(
            f"| {d.name} | {src} | {V} | {m['helpers']} | {m['influences']} | "
            f"{t['rmse_pct']:.4f} | {t['max_pct']:.3f} | "
            f"{b['rmse_pct'] if b else float('nan'):.4f} | {b['max_pct'] if b else float('nan'):.3f} | {ratio} | "
            f"{clip_txt or '-'} | {sum(m['fit_seconds'].values()):.1f} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
