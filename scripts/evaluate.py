#!/usr/bin/env python
"""Re-evaluate a finished run from its files and rebuild its report: ``torchrig evaluate``.

    python scripts/evaluate.py runs/cylinder [--json]

The same command as ``torchrig evaluate RUN_DIR [--json]`` (:mod:`torchrig.cli`): the RMSE / max / mean vertex
error (absolute and % of the bbox diagonal) per pose set through ``rig.glb`` + ``controller.onnx``.
"""

from __future__ import annotations

import sys

from torchrig.cli import main as cli_main


def main(argv: list[str] | None = None) -> int:
    return cli_main(["evaluate", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
