"""torchrig.errors: every error the package defines derives from TorchrigError, and the module is light."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

from torchrig.errors import RunError, TorchrigError

ROOT = Path(__file__).resolve().parent.parent


def _error_classes() -> dict[str, tuple[str, list[str]]]:
    """``name -> (file, base names)`` of every class defined in the package whose name ends in Error."""
    out = {}
    for path in sorted((ROOT / "torchrig").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ClassDef) and node.name.endswith("Error"):
                bases = [b.id if isinstance(b, ast.Name) else getattr(b, "attr", "?") for b in node.bases]
                out[node.name] = (path.relative_to(ROOT).as_posix(), bases)
    return out


def test_every_package_error_derives_from_torchrig_error():
    classes = _error_classes()
    assert {"TorchrigError", "RunError", "ConfigError", "GltfError", "FitDivergedError"} <= set(classes)

    def reaches(name: str, seen: frozenset = frozenset()) -> bool:
        if name == "TorchrigError":
            return True
        if name not in classes or name in seen:
            return False
        return any(reaches(b, seen | {name}) for b in classes[name][1])

    bad = [f"{file}: {name}({', '.join(bases)})" for name, (file, bases) in classes.items() if not reaches(name)]
    assert not bad, "errors that a CLI catching TorchrigError would show as a traceback: " + "; ".join(bad)


def test_the_base_classes():
    assert issubclass(RunError, TorchrigError) and issubclass(RunError, RuntimeError)
    assert not issubclass(TorchrigError, (ValueError, RuntimeError))  # a plain base: kinds come from the subclasses
    with pytest.raises(TorchrigError, match="why"):
        raise RunError("why")


def test_importing_the_errors_loads_nothing_heavy():
    code = "import sys, torchrig.errors; print(sorted(m for m in ('torch', 'numpy', 'yaml') if m in sys.modules))"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


def test_the_package_raises_no_bare_value_error():
    """Every deliberate error derives from TorchrigError: a bad argument is an InputError (also a ValueError)."""
    import ast
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "torchrig"
    bare = []
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Raise) and isinstance(node.exc, ast.Call):
                name = getattr(node.exc.func, "id", None)
                if name in ("ValueError", "Exception"):
                    bare.append(f"{path.relative_to(root.parent)}:{node.lineno}: raise {name}")
    assert not bare, "\n".join(bare)
