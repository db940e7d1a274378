#!/usr/bin/env python
"""Convert a source rig into LBS + non-rigid helper bones + an ONNX controller: ``torchrig convert``.

    python scripts/train.py --config configs/cylinder.yaml [key=value ...]

The same command as ``torchrig convert --config CONFIG [key=value ...]`` (:mod:`torchrig.cli`). Overrides are
``section.key=value`` (e.g. ``fit.max_helpers=2 run.name=try2``); unknown keys and wrong types are refused.
Output: ``runs/<run.name>/`` (or ``run.dir=PATH``), see the README.
"""

from __future__ import annotations

import sys

from torchrig.cli import main as cli_main


def main(argv: list[str] | None = None) -> int:
    return cli_main(["convert", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
