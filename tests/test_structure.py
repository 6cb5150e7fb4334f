"""The code's shape (docs/design.md §9): no module of ``dcmik_cli`` over 600 lines, and no import circle.

The import graph is read from the source with ``ast`` (independent of what happens to be imported when
the test runs): every ``import`` and ``from ... import`` of a ``dcmik_cli`` module, at module level or
inside a function (a lazy import still closes a circle at run time), except under ``if TYPE_CHECKING:``
(annotations only, never executed). An edge goes to the most specific module named: ``from
dcmik_cli.geometry.arms import Arm`` is an edge to the package ``dcmik_cli.geometry.arms``, ``from dcmik_cli import
distributed`` one to the module ``dcmik_cli.learning.distributed``.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "dcmik_cli"
MAX_LINES = 600


def _modules() -> dict[str, Path]:
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING"
    )


def _imports(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The ``dcmik_cli`` modules that ``name`` imports at run time."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()

    def target(mod: str, names: list[str]) -> None:
        for n in names:  # `from pkg import submodule` imports the submodule
            if f"{mod}.{n}" in modules:
                found.add(f"{mod}.{n}")
            elif mod in modules:
                found.add(mod)

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name in modules)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if mod.split(".")[0] == "dcmik_cli":
                target(mod, [a.name for a in node.names])
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(ast.parse(path.read_text(), filename=str(path)))
    found.discard(name)
    return found


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def strong(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            strong(v)
    return out


def test_no_module_is_longer_than_600_lines() -> None:
    lengths = {name: len(path.read_text().splitlines()) for name, path in _modules().items()}
    assert len(lengths) > 50  # the walk found the package
    assert {n: k for n, k in lengths.items() if k > MAX_LINES} == {}


def test_no_import_circle() -> None:
    modules = _modules()
    graph = {name: _imports(name, path, modules) for name, path in modules.items()}
    assert "dcmik_cli.geometry.arms.base" in graph["dcmik_cli.geometry.arms.chain"]  # the walk sees imports
    assert "dcmik_cli.geometry.arms.pybullet" in graph["dcmik_cli.geometry.arms.urdf"]  # ... and lazy ones
    assert (
        "dcmik_cli.learning.model" not in graph["dcmik_cli.learning.recurrent.base"]
    )  # ... but not TYPE_CHECKING ones
    assert _cycles(graph) == []


def test_the_cycle_finder_finds_a_circle() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycles(graph) == [["a", "b", "c"]]
