"""Every module of the package has a test: some file under ``tests/`` imports it directly, imports from its package
a name it defines, or is named after it (``test_<module name without a leading underscore>.py`` in the folder
that mirrors the module's package).

The scan reads the sources with :mod:`ast` only: no torchrig module is imported to find what is tested.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _defined_names(tree: ast.Module) -> set[str]:
    """Top-level names a module defines: functions, classes, assigned (and annotated) names."""
    names: set[str] = set()
    for node in tree.body:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            names.add(node.name)
        elif isinstance(node, ast.Assign):
            for target in node.targets:
                for n in ast.walk(target):
                    if isinstance(n, ast.Name):
                        names.add(n.id)
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names.add(node.target.id)
    return names


def _imports(tree: ast.AST) -> tuple[set[str], set[tuple[str, str]]]:
    """Modules a file imports (``import a.b``, ``from a.b import x``; also ``from a import b`` as ``a.b``) and the
    ``(module, name)`` pairs of its ``from`` imports. Imports inside functions count too."""
    modules: set[str] = set()
    names: set[tuple[str, str]] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            modules.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            modules.add(node.module)
            for alias in node.names:
                names.add((node.module, alias.name))
                modules.add(f"{node.module}.{alias.name}")  # `from torchrig.io import npz` imports the module
    return modules, names


def untested_modules(package: Path, tests: Path) -> list[str]:
    """Dotted names of the modules under ``package`` (``__init__.py`` excluded) that no test file under ``tests``
    imports directly, imports a defined name of from their package, or is named after (``test_<name>.py`` in the
    folder that mirrors the module's package: ``tests/io/test_npz.py`` for ``torchrig/io/npz.py``; a
    ``tests/refine/test_common.py`` does not test ``torchrig/bench/common.py``)."""
    modules, names, files = set(), set(), set()
    for f in sorted(tests.rglob("*.py")):
        m, n = _imports(ast.parse(f.read_text(), filename=str(f)))
        modules |= m
        names |= n
        files.add(f.relative_to(tests).as_posix())
    missing = []
    for f in sorted(package.rglob("*.py")):
        if f.name == "__init__.py":
            continue
        parts = f.relative_to(package.parent).with_suffix("").parts
        dotted, parent = ".".join(parts), ".".join(parts[:-1])
        mirror = "/".join([*parts[1:-1], f"test_{f.stem.lstrip('_')}.py"])  # torchrig/io/_x.py: tests/io/test_x.py
        if dotted in modules or mirror in files:
            continue
        defined = _defined_names(ast.parse(f.read_text(), filename=str(f)))
        if any((parent, name) in names for name in defined):
            continue
        missing.append(dotted)
    return missing


def test_every_module_has_a_test_file():
    missing = untested_modules(ROOT / "torchrig", ROOT / "tests")
    assert not missing, (
        f"{len(missing)} modules without tests (no test file imports them, imports a name they define from their "
        f"package, or is named test_<module>.py): {', '.join(missing)}"
    )


def test_the_scan_on_a_small_tree(tmp_path):
    pkg, tests = tmp_path / "pkg", tmp_path / "tests"
    for rel, text in {
        "__init__.py": "from pkg.sub.defs import Thing\n",
        "direct.py": "X = 1\n",
        "fromimp.py": "def f(): pass\n",
        "sub/__init__.py": "",
        "sub/defs.py": "class Thing: pass\nOTHER: int = 2\n",
        "sub/_named.py": "",
        "sub/lonely.py": "def alone(): pass\n",
        "sub/reexported_elsewhere.py": "def g(): pass\n",
        "modattr.py": "",
    }.items():
        (pkg / rel).parent.mkdir(parents=True, exist_ok=True)
        (pkg / rel).write_text(text)
    for rel, text in {
        "test_a.py": "import pkg.direct\n",
        "sub/test_b.py": "def test():\n    from pkg.sub import Thing\n",  # rule (b), inside a function
        "test_c.py": "from pkg.fromimp import f\nfrom pkg import g\n",  # g is not pkg's: not the module's package
        "sub/test_named.py": "",  # rule (c), the leading underscore dropped
        "test_d.py": "from pkg import modattr\n",
        "test_lonely.py": "",  # named after pkg/sub/lonely.py but not in tests/sub/: does not count
    }.items():
        (tests / rel).parent.mkdir(parents=True, exist_ok=True)
        (tests / rel).write_text(text)
    assert untested_modules(pkg, tests) == ["pkg.sub.lonely", "pkg.sub.reexported_elsewhere"]
    (tests / "test_e.py").write_text("from pkg.sub import alone\n")
    assert untested_modules(pkg, tests) == ["pkg.sub.reexported_elsewhere"]
