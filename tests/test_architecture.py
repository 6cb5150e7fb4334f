"""Rules of docs/design.md §9.3 that the source itself can be checked for, by walking it with ``ast``:
no library message names a command-line flag, and no function outside the CLI's commands takes more
than 12 parameters. Each check is shown to catch a planted offender, so neither can pass vacuously."""

from __future__ import annotations

import ast
import inspect
import re
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "dcmik_cli"
CLI = PACKAGE / "cli"
# a flag as users type it: two dashes, a letter, at least one more character (matplotlib's "--o" is a
# line style, not a flag)
FLAG = re.compile(r"(?<![\w-])--[a-z][a-z0-9-]+")
MAX_PARAMETERS = 12


def _sources(root: Path, skip: Path | None = None) -> list[Path]:
    return sorted(p for p in root.rglob("*.py") if skip is None or skip not in p.parents)


def _docstring_nodes(tree: ast.AST) -> set[int]:
    """ids of the string constants that are docstrings (documentation, not messages)."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                out.add(id(body[0].value))
    return out


def flags_in_strings(source: str) -> list[tuple[int, str]]:
    """``(line, flag)`` for every flag in a string literal of ``source`` that is not a docstring
    (f-strings included: their literal parts)."""
    tree = ast.parse(source)
    docs = _docstring_nodes(tree)
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs:
            found += [(node.lineno, m) for m in FLAG.findall(node.value)]
        if isinstance(node, ast.JoinedStr):  # f"... --{name} ...": a flag made from a field's name
            for part, after in zip(node.values, node.values[1:], strict=False):
                made = isinstance(part, ast.Constant) and str(part.value).endswith("--")
                if made and isinstance(after, ast.FormattedValue):
                    found.append((node.lineno, "--{" + ast.unparse(after.value) + "}"))
    return found


def long_signatures(source: str, allowed: set[str]) -> list[tuple[str, int]]:
    """``(qualified name, parameters)`` of every function of ``source`` with more than the limit,
    except those named in ``allowed``; ``self`` and ``cls`` are not counted."""
    out = []

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                a = child.args
                names = [x.arg for x in (*a.posonlyargs, *a.args, *a.kwonlyargs)]
                names += [x.arg for x in (a.vararg, a.kwarg) if x is not None]
                count = len([n for n in names if n not in ("self", "cls")])
                name = prefix + child.name
                if count > MAX_PARAMETERS and name not in allowed:
                    out.append((name, count))
                visit(child, name + ".")
            elif isinstance(child, ast.ClassDef):
                visit(child, prefix + child.name + ".")

    visit(ast.parse(source), "")
    return out


def test_no_library_message_names_a_flag() -> None:
    """Library code (everything but dcmik_cli/cli/) names settings by field (errors.ref), so that an API
    user is never told to pass ``--ee-link``; the CLI renders fields as flags."""
    offenders = []
    for path in _sources(PACKAGE, skip=CLI):
        for line, flag in flags_in_strings(path.read_text()):
            offenders.append(f"{path.relative_to(PACKAGE.parent)}:{line}: {flag}")
    assert not offenders, "library strings that name flags:\n" + "\n".join(offenders)


def test_the_checks_catch_what_they_look_for() -> None:
    planted = (
        'def f(a, b, c, d, e, f, g, h, i, j, k, l, m):\n    """Pass --not-a-message here."""\n'
        '    raise ValueError(f"use --ee-link {a}, not --{b}")\n'
    )
    assert sorted(flags_in_strings(planted)) == [(3, "--ee-link"), (3, "--{b}")]
    assert long_signatures(planted, set()) == [("f", 13)]
    assert flags_in_strings('x = "--o"  # a matplotlib line style\n') == []


def _command_names() -> dict[Path, set[str]]:
    """The functions registered as CLI commands, by source file."""
    from dcmik_cli.cli.app import app

    out: dict[Path, set[str]] = {}
    for command in app.registered_commands:
        fn = inspect.unwrap(command.callback)
        out.setdefault(Path(inspect.getsourcefile(fn)).resolve(), set()).add(fn.__qualname__)
    return out


def test_no_function_outside_the_commands_takes_more_than_12_parameters() -> None:
    commands = _command_names()
    assert sum(len(v) for v in commands.values()) >= 5  # solve, train, eval, gen-data, info at least
    offenders = []
    for path in _sources(PACKAGE):
        for name, count in long_signatures(path.read_text(), commands.get(path.resolve(), set())):
            offenders.append(f"{path.relative_to(PACKAGE.parent)}: {name} takes {count} parameters")
    assert not offenders, "\n".join(offenders)


@pytest.mark.parametrize("field", ["ee_link", "feedback=False"])
def test_a_field_reference_reads_as_the_field_in_the_library_and_as_the_flag_on_the_command_line(
    field: str,
) -> None:
    from dcmik_cli.cli.common import flag_of
    from dcmik_cli.errors import DcmikError, ref

    error = DcmikError(f"choose one with {ref(field)}")
    assert str(error) == f"choose one with {field}"
    assert (
        error.render(flag_of) == "choose one with " + {"ee_link": "--ee-link", "feedback=False": "--no-feedback"}[field]
    )
