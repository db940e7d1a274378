"""The runtime dependencies in pyproject.toml are exactly what the conversion and the runtime import.

``torchrig/bench/`` and ``torchrig/baselines/`` (the benchmark and its peers) may import the ``bench`` extra;
everything else may import only the runtime dependencies and the standard library.
"""

from __future__ import annotations

import ast
import re
import sys
from pathlib import Path

import pytest

tomllib = pytest.importorskip("tomllib")  # Python 3.11+

ROOT = Path(__file__).resolve().parents[1]
#: import name of each distribution whose import name differs from its project name
IMPORT_NAMES = {"pyyaml": "yaml", "scikit-learn": "sklearn", "py-dem-bones": "py_dem_bones"}
MEASUREMENT = ("bench", "baselines")
#: modules of one package that need another installed (``torch.utils.tensorboard`` needs ``tensorboard``)
IMPLIED = {"torch.utils.tensorboard": "tensorboard"}


def _requirement_names(reqs: list[str]) -> set[str]:
    out = set()
    for r in reqs:
        name = re.split(r"[<>=!~\[; ]", r, maxsplit=1)[0].strip().lower()
        out.add(IMPORT_NAMES.get(name, name.replace("-", "_")))
    return out


def _pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def _third_party_imports(paths: list[Path], root: Path = ROOT) -> dict[str, set[str]]:
    """``{top-level package: {files importing it}}`` of every import that is neither stdlib nor torchrig."""
    found: dict[str, set[str]] = {}
    for path in paths:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for n in names:
                if n in IMPLIED:
                    found.setdefault(IMPLIED[n], set()).add(path.relative_to(root).as_posix())
                top = n.split(".")[0]
                if top != "torchrig" and top not in sys.stdlib_module_names:
                    found.setdefault(top, set()).add(path.relative_to(root).as_posix())
    return found


def _core_files() -> list[Path]:
    return [
        p for p in (ROOT / "torchrig").rglob("*.py") if p.relative_to(ROOT / "torchrig").parts[0] not in MEASUREMENT
    ]


#: extras that add a feature to the core (imported lazily by the modules of that feature, ``torchrig/io/blender.py``,
#: ``torchrig/batch.py``), unlike ``test`` and ``bench``
FEATURE_EXTRAS = ("blender", "batch")


def test_the_core_imports_only_runtime_dependencies():
    project = _pyproject()["project"]
    extras = [r for e in FEATURE_EXTRAS for r in project["optional-dependencies"][e]]
    deps = _requirement_names(project["dependencies"] + extras) | {"distributed"}  # dask[distributed]
    found = _third_party_imports(_core_files())
    extra = {k: sorted(v) for k, v in found.items() if k not in deps}
    assert not extra, f"imported by the core but not a runtime dependency in pyproject.toml: {extra}"


def test_every_runtime_dependency_is_imported_by_the_core():
    deps = _requirement_names(_pyproject()["project"]["dependencies"])
    unused = deps - set(_third_party_imports(_core_files()))
    assert not unused, f"runtime dependencies no core module imports (move them to an extra): {sorted(unused)}"


def test_the_benchmark_imports_only_runtime_and_bench_dependencies():
    project = _pyproject()["project"]
    allowed = _requirement_names(project["dependencies"] + project["optional-dependencies"]["bench"])
    files = [p for p in (ROOT / "torchrig").rglob("*.py") if p.relative_to(ROOT / "torchrig").parts[0] in MEASUREMENT]
    found = _third_party_imports(files)
    extra = {k: sorted(v) for k, v in found.items() if k not in allowed}
    assert not extra, f"imported by bench/ or baselines/ but in neither the runtime nor the bench extra: {extra}"


def test_the_scan_finds_third_party_imports_only(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("import os\nimport numpy as np\nfrom yaml import safe_load\nfrom . import x\nimport torchrig.rig\n")
    assert set(_third_party_imports([f], tmp_path)) == {"numpy", "yaml"}
