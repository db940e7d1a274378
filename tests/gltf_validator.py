"""Run the Khronos glTF Validator (npm package ``gltf-validator``, with the machine's Node.js) on bytes.

The validator is installed locally, not globally: ``npm install --prefix .validator
gltf-validator@2.0.0-dev.3.10`` from the repository root (``.ci/run`` does it; ``.validator/`` is
git-ignored). ``TORCHRIG_GLTF_VALIDATOR`` may name another ``.../node_modules/gltf-validator``.
Tests call :func:`require_validator` first: it skips with the reason when the validator is
missing, except under ``CI=true``, where a missing validator fails the test.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
INSTALL = "npm install --prefix .validator gltf-validator@2.0.0-dev.3.10"

# reads the asset from stdin, prints the report as JSON (no timestamp, unlimited issues)
_SCRIPT = r"""
const validator = require(process.argv[1]);
const chunks = [];
process.stdin.on("data", (c) => chunks.push(c));
process.stdin.on("end", () => {
  const data = new Uint8Array(Buffer.concat(chunks));
  validator.validateBytes(data, { uri: process.argv[2], maxIssues: 0, writeTimestamp: false })
    .then((report) => { process.stdout.write(JSON.stringify(report)); })
    .catch((err) => { process.stderr.write(String(err)); process.exit(2); });
});
"""


def validator_path() -> Path:
    """Folder of the installed ``gltf-validator`` package (may not exist)."""
    env = os.environ.get("TORCHRIG_GLTF_VALIDATOR")
    return Path(env) if env else ROOT / ".validator" / "node_modules" / "gltf-validator"


def missing_reason() -> str | None:
    """Why the validator cannot run here, or None when it can."""
    if shutil.which("node") is None:
        return "Node.js (`node`) is not on PATH"
    if not (validator_path() / "package.json").is_file():
        return f"glTF Validator not installed at {validator_path()} (run `{INSTALL}` in the repository root)"
    return None


def require_validator() -> None:
    """Skip the calling test when the validator is missing; fail instead when ``CI`` is ``"true"``."""
    reason = missing_reason()
    if reason is None:
        return
    if os.environ.get("CI") == "true":
        pytest.fail(f"CI=true but the glTF Validator cannot run: {reason}")
    pytest.skip(reason)


def validate_bytes(data: bytes, uri: str = "rig.glb", timeout: float = 120.0) -> dict:
    """The validator's report (a dict: ``issues.numErrors``, ``issues.messages``, ``info``...) for ``data``."""
    reason = missing_reason()
    if reason:
        raise RuntimeError(reason)
    proc = subprocess.run(
        ["node", "-e", _SCRIPT, str(validator_path()), uri],
        input=data,
        capture_output=True,
        timeout=timeout,
        check=False,
    )
    if proc.returncode != 0:
        raise RuntimeError(f"glTF Validator failed (exit {proc.returncode}): {proc.stderr.decode(errors='replace')}")
    return json.loads(proc.stdout)


def validate_file(path: str | os.PathLike) -> dict:
    """:func:`validate_bytes` of a file."""
    p = Path(path)
    return validate_bytes(p.read_bytes(), p.name)


def messages(report: dict, severity: int | None = None) -> list[dict]:
    """The report's issue messages, optionally only one severity (0 error, 1 warning, 2 info, 3 hint)."""
    msgs = report["issues"]["messages"]
    return [m for m in msgs if severity is None or m["severity"] == severity]
