#!/usr/bin/env python
"""Convert a source rig into LBS + non-rigid helper bones + an ONNX controller.

    python scripts/train.py --config configs/cylinder.yaml [key=value ...]

Overrides are ``section.key=value`` (e.g. ``fit.max_helpers=2 run.name=try2``); unknown keys and
wrong types are refused. Output: ``runs/<run.name>/`` (or ``run.dir=PATH``), see the README.
"""

from __future__ import annotations

import argparse
import logging
import sys

from torchrig.config import load_config
from torchrig.errors import TorchrigError
from torchrig.pipeline import convert


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", required=True, help="YAML config file (see configs/)")
    parser.add_argument("overrides", nargs="*", help="section.key=value overrides")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(message)s", datefmt="%H:%M:%S")
    logging.getLogger("torchrig").setLevel(logging.INFO)
    try:
        cfg = load_config(args.config, args.overrides)
        run_dir = convert(cfg)
    except TorchrigError as e:  # the package's own, expected failures; anything else is a bug: its traceback shows
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    print(f"done: {run_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
