"""The test suite cannot hide failures: CI runs the README's command under CI=true, a broken import of the
package is an error (never a skip), and an optional dependency skips only the tests that need it."""

from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TESTS = ROOT / "tests"


def _readme_test_command() -> str:
    text = (ROOT / "README.md").read_text()
    m = re.search(r"Run the tests \(exactly what `\.ci/run` runs\):\s*```bash\n(.+?)\n```", text)
    assert m, "README: the test command block after 'Run the tests (exactly what `.ci/run` runs):'"
    return m.group(1).strip()


#: the end of the README's test command: the `numeric` tests again, with MKL's CPU-independent rounding
NUMERIC_RERUN = "MKL_CBWR=COMPATIBLE CI=true .venv/bin/python -m pytest -q -m numeric"


def test_ci_runs_the_readme_test_command_with_ci_true():
    lines = [s.strip() for s in (ROOT / ".ci" / "run").read_text().splitlines()]
    commands = [s for s in lines if s and not s.startswith("#") and not s.startswith(("set ", "cd "))]
    assert commands == [_readme_test_command()]  # exactly the README's command, one chain: every failure counts
    # the whole suite under CI=true (a missing glTF Validator or bpy fails instead of skipping),
    # then the numeric tests again with MKL's CPU-independent rounding
    assert re.search(r"&& CI=true \S*python -m pytest && " + re.escape(NUMERIC_RERUN) + "$", commands[0]), commands[0]


def test_the_numeric_marker_is_on_the_fit_refine_sampling_and_controller_tests():
    """Every test of the numerically sensitive stages' folders is selected by ``-m numeric`` (tests/conftest.py)."""
    folders = [str(TESTS / f) for f in ("fit", "refine", "sampling", "controller")]

    def collected(*extra: str) -> int:
        cmd = [sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider", *extra, *folders]
        out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=600).stdout
        m = re.search(r"(\d+)(?:/\d+)? tests? (?:collected|selected)", out)
        assert m, out[-2000:]
        return int(m.group(1))

    every = collected()
    assert every > 100 and collected("-m", "numeric") == every


def _importorskip_calls(tree: ast.AST) -> list[tuple[int, str]]:
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "importorskip" and node.args:
            arg = node.args[0]
            out.append((node.lineno, arg.value if isinstance(arg, ast.Constant) else "?"))
    return out


def test_the_package_itself_is_never_import_skipped():
    bad = []
    for path in sorted(TESTS.glob("*.py")):
        for line, module in _importorskip_calls(ast.parse(path.read_text())):
            if module == "?" or module.split(".")[0] == "torchrig":
                bad.append(f"{path.name}:{line}: importorskip({module!r})")
    assert not bad, "a broken import of torchrig must fail, not skip: " + "; ".join(bad)


def test_bench_tests_without_dem_bones_still_run(tmp_path):
    """With py_dem_bones unimportable, tests/bench/test_bench.py runs every test that does not need it."""
    code = (
        "import sys, pytest; sys.modules['py_dem_bones'] = None; "  # None in sys.modules: import raises ImportError
        f"sys.exit(pytest.main([{str(TESTS / 'bench' / 'test_bench.py')!r}, '-q', '-rs', '-p', 'no:cacheprovider', "
        "'-k', 'plan or round_robin or verdicts or finite']))"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=300,
                       env=dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1"))  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    assert re.search(r"\b3 passed, 1 skipped\b", r.stdout), r.stdout
    assert "py_dem_bones" in r.stdout  # the one skipped test says why
