"""The code's shape (docs/design.md §9): no module of ``dcmik_cli`` over 600 lines, folders that are
layers whose imports only go down, at most eight modules at the package's top, and no import circle.

The import graph is read from the source with ``ast`` (independent of what happens to be imported when
the test runs): every ``import`` and ``from ... import`` of a ``dcmik_cli`` module, at module level,
inside a function (a lazy import still closes a circle at run time) or under ``if TYPE_CHECKING:`` (an
annotation that needs a module above is a dependency all the same). An edge goes to the most specific
module named: ``from dcmik_cli.geometry.arms import Arm`` is an edge to the package
``dcmik_cli.geometry.arms``, ``from dcmik_cli.learning import distributed`` one to the module
``dcmik_cli.learning.distributed``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "dcmik_cli"
MAX_LINES = 600
MAX_BODY = 100  # a function's body, its docstring aside
# the layers, lowest first; the modules at the package's top are the core below them all
LAYERS = ("kernels", "geometry", "data", "calibration", "learning", "solving", "application", "cli")
MAX_TOP_MODULES = 8


def _modules() -> dict[str, Path]:
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _root_names() -> set[str]:
    """What ``dcmik_cli`` itself offers besides its modules: its ``__all__``."""
    tree = ast.parse((PACKAGE / "__init__.py").read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "__all__" for t in node.targets):
            return set(ast.literal_eval(node.value))
    return set()


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING"
    )


def _imports(name: str, path: Path, modules: dict[str, Path], type_checking: bool = True) -> set[str]:
    """The ``dcmik_cli`` modules that ``name`` imports (those under ``if TYPE_CHECKING:`` too, unless
    ``type_checking`` is false); ``<missing X>`` for a name that is no module of the package."""
    return _imports_source(name, path.read_text(), path.name == "__init__.py", modules, type_checking)


def _imports_source(
    name: str, source: str, is_package: bool, modules: dict[str, Path], type_checking: bool = True
) -> set[str]:
    package = name if is_package else name.rpartition(".")[0]
    found: set[str] = set()

    def target(mod: str, names: list[str]) -> None:
        for n in names:  # `from pkg import submodule` imports the submodule
            if f"{mod}.{n}" in modules:
                found.add(f"{mod}.{n}")
            elif mod == "dcmik_cli" and n not in _root_names():  # neither a module nor the package's own
                found.add(f"<missing dcmik_cli.{n}>")
            elif mod in modules:
                found.add(mod)
            else:  # a module that is not in the package (a stale path) would be found elsewhere or fail
                found.add(f"<missing {mod}>")

    def visit(node: ast.AST) -> None:
        if not type_checking and isinstance(node, ast.If) and _is_type_checking(node):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "dcmik_cli":
                    found.add(a.name if a.name in modules else f"<missing {a.name}>")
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

    visit(ast.parse(source))
    found.discard(name)
    # the package itself is no edge: Python loads it before any of its modules, whatever they import
    # from it (``__version__``), and its one import (the lazy ``IK``) runs only when asked for
    found.discard("dcmik_cli")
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


def _body_lines(node: ast.FunctionDef | ast.AsyncFunctionDef) -> int:
    body = node.body
    documented = isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) and len(body) > 1
    first = body[1] if documented else body[0]
    return (node.end_lineno or first.lineno) - first.lineno + 1


def test_no_function_body_is_longer_than_100_lines() -> None:
    long = {}
    for name, path in _modules().items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and _body_lines(node) > MAX_BODY:
                long[f"{name}.{node.name}"] = _body_lines(node)
    assert long == {}


def test_no_module_is_longer_than_600_lines() -> None:
    lengths = {name: len(path.read_text().splitlines()) for name, path in _modules().items()}
    assert len(lengths) > 50  # the walk found the package
    pipelines = {p.name: len(p.read_text().splitlines()) for p in (PACKAGE.parent / "pipelines").glob("*.py")}
    assert len(pipelines) > 10  # ... and the pipelines' scripts, held to the same cap
    lengths.update(pipelines)
    assert {n: k for n, k in lengths.items() if k > MAX_LINES} == {}


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _imports(name, path, modules) for name, path in modules.items()}


def layer_of(module: str) -> int:
    """A module's height: 0 for the core at the package's top, 1.. for the layers, and above them all the
    package's faces: ``__main__`` (the command) and the package itself (its lazy ``IK``)."""
    parts = module.split(".")
    if parts[1:2] == ["__main__"] or len(parts) == 1:
        return len(LAYERS) + 1
    return LAYERS.index(parts[1]) + 1 if len(parts) > 1 and parts[1] in LAYERS else 0


def upward_imports(graph: dict[str, set[str]]) -> list[tuple[str, str]]:
    return sorted((a, b) for a, deps in graph.items() for b in deps if layer_of(b) > layer_of(a))


def test_every_import_names_a_module_of_the_package() -> None:
    missing = sorted({(name, m) for name, deps in _graph().items() for m in deps if m.startswith("<missing")})
    assert missing == []
    modules = _modules()
    # a planted stale path is caught (the package resolves ``tool``, which moved, nowhere of its own)
    source = "from dcmik_cli import lazytorch\nfrom dcmik_cli import tool as tools  # moved\nimport dcmik_cli.arms\n"
    deps = _imports_source("dcmik_cli.geometry.x", source, False, modules)
    assert deps == {"dcmik_cli.lazytorch", "<missing dcmik_cli.tool>", "<missing dcmik_cli.arms>"}


def test_no_import_circle() -> None:
    graph = _graph()
    assert "dcmik_cli.geometry.arms.base" in graph["dcmik_cli.geometry.arms.chain"]  # the walk sees imports
    assert "dcmik_cli.geometry.arms.pybullet" in graph["dcmik_cli.geometry.arms.urdf"]  # ... and lazy ones
    modules = _modules()
    runtime = _imports("dcmik_cli.solving.starts", modules["dcmik_cli.solving.starts"], modules, type_checking=False)
    assert "dcmik_cli.geometry.arms" in graph["dcmik_cli.solving.starts"]  # ... and annotations' imports
    assert "dcmik_cli.geometry.arms" not in runtime  # (there under TYPE_CHECKING only)
    assert _cycles(graph) == []


def test_folders_are_layers_whose_imports_go_down() -> None:
    graph = _graph()
    folders = {p.name for p in PACKAGE.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    assert folders == set(LAYERS)  # every folder at the top is a layer, every layer a folder
    for layer in LAYERS:  # each states its contract
        assert ast.get_docstring(ast.parse((PACKAGE / layer / "__init__.py").read_text())), layer
    assert all(layer_of(m) > 0 for m in graph if m.count(".") > 1)
    assert upward_imports(graph) == []
    top = sorted(p.stem for p in PACKAGE.glob("*.py"))
    assert len(top) <= MAX_TOP_MODULES, top


def test_the_layer_check_finds_an_upward_import() -> None:
    graph = {"dcmik_cli.geometry.kinematics": {"dcmik_cli.learning.model", "dcmik_cli.errors"}}
    assert upward_imports(graph) == [("dcmik_cli.geometry.kinematics", "dcmik_cli.learning.model")]
    assert layer_of("dcmik_cli.errors") == 0 < layer_of("dcmik_cli.kernels.fastkin") < layer_of("dcmik_cli.cli.app")


def test_the_cycle_finder_finds_a_circle() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycles(graph) == [["a", "b", "c"]]


def test_a_kernel_that_did_not_build_fails_where_kernels_are_required(monkeypatch: pytest.MonkeyPatch) -> None:
    import kernels

    monkeypatch.setattr(kernels, "REQUIRED", True)  # CI: a broken build must not pass as skips
    with pytest.raises(pytest.fail.Exception, match="kernels are required"):
        kernels.need(False, "no compiled kinematics")
    monkeypatch.setattr(kernels, "REQUIRED", False)
    with pytest.raises(pytest.skip.Exception, match="no compiled kinematics"):
        kernels.need(False, "no compiled kinematics")
    kernels.need(True, "built")
