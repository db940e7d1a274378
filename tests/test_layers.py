"""The package's import graph: no cycle, and the core never imports the benchmark or its peers.

Every ``import torchrig.x`` / ``from torchrig.x import y`` of every module counts, the lazy ones inside functions
included (a lazy import hides a cycle from Python, not from a reader). A package's ``__init__`` re-exporting its
own modules is not an edge of the graph between modules.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "torchrig"
#: the measurement code: it builds on the core, never the other way
MEASUREMENT = ("torchrig.bench", "torchrig.baselines")


def _name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    return {_name(p): p for p in PKG.rglob("*.py")}


def _resolve(target: str, modules: dict[str, Path]) -> str | None:
    """The module ``target`` names (``torchrig.a.b`` or, for ``from torchrig.a import b``, ``torchrig.a.b``)."""
    while target and target not in modules:
        target = target.rpartition(".")[0]
    return target or None


def import_graph() -> dict[str, set[str]]:
    """``{module: {torchrig modules it imports}}`` (packages' ``__init__`` edges into themselves left out)."""
    modules = _modules()
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        edges: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [f"{node.module}.{a.name}" for a in node.names]
            for t in targets:
                if t.split(".")[0] != "torchrig":
                    continue
                m = _resolve(t, modules)
                if m and m != name and not (path.name == "__init__.py" and m.startswith(name + ".")):
                    edges.add(m)
        graph[name] = edges
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str]:
    """One import cycle ``[a, b, ..., a]``, or ``[]``."""
    state: dict[str, int] = {}  # 1: on the stack, 2: done
    stack: list[str] = []

    def visit(n: str) -> list[str]:
        state[n] = 1
        stack.append(n)
        for m in sorted(graph.get(n, ())):
            if state.get(m) == 1:
                return stack[stack.index(m) :] + [m]
            if m not in state:
                found = visit(m)
                if found:
                    return found
        stack.pop()
        state[n] = 2
        return []

    for n in sorted(graph):
        if n not in state:
            found = visit(n)
            if found:
                return found
    return []


def test_the_import_graph_has_no_cycle():
    cycle = find_cycle(import_graph())
    assert not cycle, "import cycle: " + " -> ".join(cycle)


def test_the_core_never_imports_the_benchmark_or_its_peers():
    bad = {
        name: sorted(m for m in edges if m.startswith(MEASUREMENT))
        for name, edges in import_graph().items()
        if not name.startswith(MEASUREMENT) and any(m.startswith(MEASUREMENT) for m in edges)
    }
    assert not bad, f"core modules importing torchrig.bench / torchrig.baselines: {bad}"


def test_find_cycle_finds_one():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set(), "c": {"a", "b"}}) == []
