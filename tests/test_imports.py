"""Imports sit at module top; the few kept in a function say why (``# lazy: ...``) and keep their promise.

The rule (docs/design.md section 2, the bullet on imports): a package module imports what it uses at module
top. An import stays inside the function that needs it only where a lighter import is promised: ``torchrig
--help`` (the CLI and the config reader import no torch), and the third-party packages that cost about a
second to import and serve one step (onnx: writing/reading ONNX models; matplotlib: plots and images;
tensorboard: the conversion's event log; py_dem_bones: an optional extra). Such an import carries a
``# lazy: <why>`` comment in its function (one per function is enough).
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

#: third-party packages no torchrig module may import at module top, except those of HEAVY_BY_DESIGN
HEAVY = ["onnx", "onnxscript", "matplotlib", "tensorboard", "scipy", "sklearn", "py_dem_bones", "trimesh", "bpy",
         "dask", "distributed"]  # fmt: skip
#: modules whose whole job is one heavy package: importing them may load it
HEAVY_BY_DESIGN = {
    "torchrig.export.onnx": "the ONNX exporter (onnx); export/bundle.py imports it lazily",
    "torchrig.baselines": "the benchmark's baselines (scipy); torchrig.bench imports them lazily",
    "torchrig.baselines.dembones": "the benchmark's baselines (scipy)",
}


def unexplained_imports(path: Path) -> list[str]:
    """``"line: import ..."`` of each import inside a function of ``path`` whose function has no ``# lazy:``
    comment between its ``def`` line and the import."""
    text = path.read_text()
    lines = text.splitlines()
    out = []

    def walk(node: ast.AST, func: ast.AST | None) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.Import, ast.ImportFrom)) and func is not None:
                said = any("# lazy:" in s for s in lines[func.lineno - 1 : child.end_lineno])
                if not said:
                    out.append(f"{child.lineno}: {lines[child.lineno - 1].strip()}")
            inner = child if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)) else func
            walk(child, inner)

    walk(ast.parse(text), None)
    return out


def _sources() -> list[Path]:
    return sorted([*(ROOT / "torchrig").rglob("*.py"), *(ROOT / "scripts").glob("*.py")])


def test_every_function_level_import_says_why():
    failing = {}
    for path in _sources():
        bad = unexplained_imports(path)
        if bad:
            failing[path.relative_to(ROOT).as_posix()] = bad
    assert not failing, "imports inside functions without a `# lazy: <why>` comment (move them to module top): " + (
        "; ".join(f"{f}:{b}" for f, v in failing.items() for b in v)
    )


def test_the_scan_finds_an_unexplained_import(tmp_path):
    f = tmp_path / "m.py"
    f.write_text(
        "import os\n\n\ndef a():\n    import json\n    return json\n\n\n"
        "def b():\n    # lazy: heavy\n    import json\n    return json\n\n\n"
        "def c():\n    def d():\n        import json  # lazy: heavy\n        return json\n\n    return d\n"
    )
    assert unexplained_imports(f) == ["5: import json"]


def _module_names() -> list[str]:
    out = []
    for f in sorted((ROOT / "torchrig").rglob("*.py")):
        parts = f.relative_to(ROOT).with_suffix("").parts
        out.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return out


def _loaded_after(code: str) -> str:
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr
    return r.stdout.strip()


def test_no_module_imports_a_heavy_package_at_module_top():
    """Every module but HEAVY_BY_DESIGN, imported one after the other: the first one that loads a heavy package
    is named."""
    names = [n for n in _module_names() if n not in HEAVY_BY_DESIGN]  # from the files: walking packages imports them
    code = f"""
import importlib, sys
heavy, names = {HEAVY!r}, {names!r}
seen = set()
for name in names:
    importlib.import_module(name)
    for h in heavy:
        if h in sys.modules and h not in seen:
            seen.add(h)
            print(f"{{name}} -> {{h}}")
"""
    out = _loaded_after(code)
    assert out == "", f"imported at module top (import it where it is used, with `# lazy:`):\n{out}"


def test_the_cli_and_the_config_reader_import_no_torch():
    """``torchrig --help`` stays fast: the CLI module (and configtools, which it imports) load neither torch nor
    numpy; the subcommands import their stages when they run."""
    out = _loaded_after(
        "import sys, torchrig.cli, torchrig.configtools; "
        "print(','.join(m for m in ('torch', 'numpy') if m in sys.modules))"
    )
    assert out == ""


def test_the_heavy_by_design_modules_exist():
    for name in HEAVY_BY_DESIGN:
        parts = name.split(".")
        assert (ROOT.joinpath(*parts).with_suffix(".py")).is_file() or (ROOT.joinpath(*parts) / "__init__.py").is_file()
