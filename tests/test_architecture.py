"""Rules of docs/design.md §9.3 that the source itself can be checked for, by walking it with ``ast``:
no library message names a command-line flag, and no function outside the CLI's commands takes more
than 12 parameters. Each check is shown to catch a planted offender, so neither can pass vacuously."""

from __future__ import annotations

import ast
import inspect
import re
from pathlib import Path
from typing import Any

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
    from dcmik_cli.cli.app import COMMANDS, command_function

    out: dict[Path, set[str]] = {}
    for name in COMMANDS:
        fn = inspect.unwrap(command_function(name))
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


def _command_of(config: type) -> tuple[Any, Any, list[Any]]:
    """``(runner, app, seen)``: a throwaway typer app whose command ``command`` takes ``config``'s options
    (``cli.common.setting_options``) beside a hand-written ``--out``, and appends every config it is
    called with to ``seen``; a second command keeps the app a group, as dcmik's is."""
    import typer
    from typer.testing import CliRunner

    from dcmik_cli.cli.common import setting_options

    seen: list[Any] = []

    @setting_options(config)
    def command(settings: dict, out: str = typer.Option("x", "--out")) -> None:
        seen.append(config(**settings))

    app = typer.Typer()
    app.command()(command)
    app.command("other")(lambda: None)
    return CliRunner(), app, seen


def test_a_new_solver_setting_is_one_field_in_one_file() -> None:
    """A setting declared once, as a field of a config, becomes its command's option: flag, help (with
    the methods that read it) and default come from the field, the value arrives in ``settings`` and
    validates through the field's bound. Here a throwaway SolveConfig subclass adds ``extra_cap``."""
    from dataclasses import dataclass

    from dcmik_cli.errors import FieldError
    from dcmik_cli.settings import positive, setting
    from dcmik_cli.solving.solvers import SolveConfig

    @dataclass(frozen=True)
    class Wider(SolveConfig):
        extra_cap: float = setting(0.25, "a cap no solver has yet", check=positive, methods=("gradient",))

    runner, app, seen = _command_of(Wider)
    page = runner.invoke(app, ["command", "--help"], env={"COLUMNS": "200"}).output
    assert "--extra-cap" in page and "gradient: a cap no solver has yet" in page and "0.25" in page
    assert (
        "--step-cap" in page and "--no-feedback" in page and "--eager-restarts" in page
    )  # every field with a flag, from the same fields
    assert runner.invoke(app, ["command", "--extra-cap", "0.5", "--iterations", "7"]).exit_code == 0
    assert seen[-1].extra_cap == 0.5 and seen[-1].iterations == 7 and seen[-1].eta == SolveConfig().eta
    with pytest.raises(FieldError, match="extra_cap must be positive"):
        Wider(extra_cap=-1.0)


def test_a_new_setting_of_exact_or_lm_is_not_ignored_by_their_compiled_loops() -> None:
    """The compiled exact and lm loops (solvers/fast_exact.py) know a fixed set of fields: a setting added
    since that exact (or every method) reads sends exact's solves to the loop, which reads it; one that
    only gradient reads leaves them as they were."""
    from dataclasses import dataclass, fields

    import torch

    from dcmik_cli.geometry.arms.chain import chain_arm
    from dcmik_cli.settings import positive, setting
    from dcmik_cli.solving.solvers import SolveConfig, fast_exact

    assert {f.name for f in fields(SolveConfig)} >= fast_exact.KERNEL_FIELDS  # none that no longer exists

    @dataclass(frozen=True)
    class DampedWider(SolveConfig):
        damping_growth: float = setting(10.0, "a damping schedule no kernel has", check=positive, methods=("exact",))

    @dataclass(frozen=True)
    class EveryWider(SolveConfig):
        extra_weight: float = setting(1.0, "a weight every method would read", check=positive)

    @dataclass(frozen=True)
    class GradientWider(SolveConfig):
        extra_cap: float = setting(0.25, "a cap only gradient reads", check=positive, methods=("gradient",))

    arm, cpu = chain_arm(3), torch.device("cpu")
    base = fast_exact.eligible(arm, SolveConfig(method="exact"), cpu, None)
    assert fast_exact.unknown_fields(SolveConfig, "exact") == fast_exact.unknown_fields(SolveConfig, "lm") == ()
    assert fast_exact.unknown_fields(DampedWider, "exact") == ("damping_growth",)
    assert not fast_exact.eligible(arm, DampedWider(method="exact"), cpu, None)
    assert not fast_exact.eligible(arm, EveryWider(method="exact"), cpu, None)
    assert fast_exact.eligible(arm, GradientWider(method="exact"), cpu, None) == base


def test_solve_has_an_option_for_every_solver_setting_with_its_default() -> None:
    """dcmik solve's options are SolveConfig's fields: none is typed again in the command."""
    from dataclasses import fields

    import typer

    from dcmik_cli.cli.app import app
    from dcmik_cli.settings import described, flag_name
    from dcmik_cli.solving.solvers import SolveConfig

    click_command = typer.main.get_command(app).commands["solve"]
    options = {opt: p for p in click_command.params for opt in p.opts}
    flagged = described(SolveConfig)
    assert {f.name for f in flagged} >= {"iterations", "eta", "damping", "step_cap", "stall_iterations"}
    for f in flagged:
        assert options[flag_name(f)].default == f.metadata["user_default"], f.name
    assert options["--restarts"].default == 3 and options["--lazy-restarts"].default is True  # issue 21's
    unflagged = {f.name for f in fields(SolveConfig)} - {f.name for f in flagged}
    assert unflagged == {"lock", "pos_tol", "trace", "position_only"}  # set from --lock J,..., --pos-tol[-m], ...


def test_the_design_doc_names_every_solver_setting() -> None:
    from dcmik_cli.settings import described, flag_name
    from dcmik_cli.solving.solvers import SolveConfig

    section = (PACKAGE.parent / "docs" / "design.md").read_text().split("## 3. Command line")[1].split("\n## ")[0]
    missing = [flag_name(f) for f in described(SolveConfig) if f"`{flag_name(f)}" not in section]
    assert not missing, f"docs/design.md §3 does not list {missing}"


# --- every config with command-line options is their one source (issue 24: solve, train, eval, ...) ---
def _configs() -> list[tuple[str, type]]:
    from dcmik_cli.application.evaluation import EvalConfig
    from dcmik_cli.calibration.calibrate import CalibrationConfig
    from dcmik_cli.calibration.planning import PlanConfig
    from dcmik_cli.data.generate import GenDataConfig
    from dcmik_cli.learning.training import TrainConfig
    from dcmik_cli.solving.solvers import SolveConfig

    return [
        ("solve", SolveConfig),
        ("train", TrainConfig),
        ("eval", EvalConfig),
        ("gen-data", GenDataConfig),
        ("calibrate", CalibrationConfig),
        ("plan-poses", PlanConfig),
    ]


COMMANDS = ["solve", "train", "eval", "gen-data", "calibrate", "plan-poses"]


@pytest.mark.parametrize("command", COMMANDS)
def test_every_option_of_a_config_field_has_the_fields_flag_default_and_help(command: str) -> None:
    import typer

    from dcmik_cli.cli.app import app
    from dcmik_cli.cli.common import fill_help, flag_of
    from dcmik_cli.errors import render
    from dcmik_cli.settings import described, flag_name, help_text

    config = dict(_configs())[command]
    click_command = fill_help(typer.main.get_command(app)).commands[command]
    options = {p.name: p for p in click_command.params}
    flagged = described(config)
    assert len(flagged) >= 2
    for f in flagged:
        option = options[f.name]
        assert flag_name(f) in option.opts, f.name
        assert option.default == f.metadata["user_default"], f.name
        assert option.help == render(help_text(f), flag_of), f.name


@pytest.mark.parametrize("command", COMMANDS)
def test_one_bound_per_field_and_no_default_typed_again_in_the_command(command: str) -> None:
    """Each config validates itself from its fields' checks only (its ``__post_init__`` raises no
    FieldError of its own), every field is a setting, and the command module types no option, nor
    default, for a field with a flag."""
    from dataclasses import fields

    from dcmik_cli.settings import described, flag_name

    config = dict(_configs())[command]
    assert all("help" in f.metadata for f in fields(config)), config.__name__
    assert "FieldError" not in inspect.getsource(config.__post_init__), config.__name__
    declared = {  # every flag a typer.Option(...) of the command module declares
        arg.value.split("/")[0]
        for node in ast.walk(ast.parse((CLI / f"{command.replace('-', '_')}.py").read_text()))
        if isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", None)) == "Option"
        for arg in node.args
        if isinstance(arg, ast.Constant) and isinstance(arg.value, str) and arg.value.startswith("--")
    }
    assert len(declared) >= 3  # the walk finds the hand-written ones (--out, --device, ...)
    typed = sorted(declared & {flag_name(f) for f in described(config)})
    assert not typed, f"cli/{command}.py types {typed} again"


@pytest.mark.parametrize("command", ["train", "eval", "gen-data", "calibrate"])
def test_a_new_setting_of_any_command_is_one_field(command: str) -> None:
    """A throwaway subclass of each command's config adds a field: it becomes an option with the
    field's flag, help and default, its value arrives in ``settings``, and its bound refuses."""
    from dataclasses import dataclass

    from dcmik_cli.errors import FieldError
    from dcmik_cli.settings import at_least, setting

    base = dict(_configs())[command]

    @dataclass(frozen=True)
    class Wider(base):  # type: ignore[misc, valid-type]
        warm_laps: int = setting(4, "laps no command has yet", check=at_least(2))

    runner, app, seen = _command_of(Wider)
    page = runner.invoke(app, ["command", "--help"], env={"COLUMNS": "200"}).output
    assert "--warm-laps" in page and "laps no command has yet" in page and "4" in page
    assert runner.invoke(app, ["command", "--warm-laps", "5"]).exit_code == 0
    assert seen[-1].warm_laps == 5 and seen[-1].seed == base().seed
    with pytest.raises(FieldError, match="warm_laps must be at least 2, got 1"):
        Wider(warm_laps=1)


@pytest.mark.parametrize("command", COMMANDS)
def test_the_design_doc_names_every_setting_of_every_command(command: str) -> None:
    from dcmik_cli.settings import described, flag_name

    config = dict(_configs())[command]
    section = (PACKAGE.parent / "docs" / "design.md").read_text().split("## 3. Command line")[1].split("\n## ")[0]
    missing = [flag_name(f) for f in described(config) if f"`{flag_name(f)}" not in section]
    assert not missing, f"docs/design.md §3 does not list {missing} of {config.__name__}"
