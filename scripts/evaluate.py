#!/usr/bin/env python
"""Evaluate a finished run from its files: held-out poses and animation clips through rig.glb + controller.onnx.

    python scripts/evaluate.py runs/cylinder

Prints the table of RMSE / max / mean vertex error (absolute and % of the bbox diagonal) per pose set.
"""

from __future__ import annotations

import argparse
import json
import sys

from torchrig.errors import TorchrigError
from torchrig.evaluate import format_table
from torchrig.pipeline import evaluate_run


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir", help="a run directory written by scripts/train.py")
    parser.add_argument("--json", action="store_true", help="print the metrics as JSON instead of a table")
    args = parser.parse_args(argv)
    try:
        metrics = evaluate_run(args.run_dir)
    except TorchrigError as e:  # the package's own, expected failures; anything else is a bug: its traceback shows
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    print(json.dumps(metrics, indent=2) if args.json else format_table(metrics, title=f"{args.run_dir} (runtime path)"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
