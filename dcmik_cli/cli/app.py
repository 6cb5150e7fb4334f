"""The ``dcmik`` Typer application and its entry point.

CLI manners: ``dcmik --version``; bare ``dcmik`` prints the help and exits 0; flags that take
no value show no ``<bool>`` type in the help, and an option whose help text already says its default
(``(default ...)``) does not repeat it as ``[default: ...]``. Each command's ``--help`` ends with the pose
layout and examples of :mod:`dcmik_cli.cli.help`.

Start-up: a command's module is imported only when that command runs or shows its own help
(:class:`LazyGroup`), so ``dcmik --version`` and ``dcmik --help`` import neither torch nor pyarrow,
pybullet or matplotlib; the root help lists each command by its function's docstring, read from the
module's source without importing it.
"""

from __future__ import annotations

import ast
import functools
import importlib
import importlib.util
import re
import signal
import sys
from collections.abc import Iterator, MutableMapping
from pathlib import Path
from typing import Annotated, Any

import typer
import typer.core

from dcmik_cli.application.allocator import keep_freed_memory
from dcmik_cli.cli.common import console, err_console, fill_help, repeated_option, report_error
from dcmik_cli.cli.help import epilog
from dcmik_cli.errors import DcmikError
from dcmik_cli.io import end_process, interrupts_raise


def package_version() -> str:
    """The installed distribution's version, or the source tree's ``__version__``."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("dcmik")
    except PackageNotFoundError:
        from dcmik_cli import __version__

        return __version__


def _show_version(value: bool) -> None:
    if value:
        console.print(f"dcmik {package_version()}", markup=False, highlight=False)
        raise typer.Exit()


# the commands in the order of the help: name -> (module in dcmik_cli.cli, function)
COMMANDS = {
    "gen-data": ("gen_data", "gen_data"),
    "train": ("train", "train"),
    "solve": ("solve", "solve"),
    "eval": ("eval", "eval_command"),
    "info": ("info", "info"),
    "calibrate": ("calibrate", "calibrate"),
    "plan-poses": ("plan_poses", "plan_poses"),
    "export": ("export", "export"),
}


def command_function(name: str) -> Any:
    """The function behind command ``name`` of :data:`COMMANDS`, its module imported now."""
    module, function = COMMANDS[name]
    return getattr(importlib.import_module(f"dcmik_cli.cli.{module}"), function)


def load_command(name: str) -> Any:
    """The click command ``name`` of :data:`COMMANDS`, its module imported now, with the helps that list
    a registry written from it as it is now (:func:`~dcmik_cli.cli.common.fill_help`: ``--method``,
    ``--cell``, ``--plant``...; a kind registered by a plug-in or a test shows up too) and the help
    manners (:func:`tidy_help`)."""
    sub = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
    sub.command(name, epilog=epilog(name))(command_function(name))
    return tidy_help(fill_help(typer.main.get_command(sub)))


@functools.cache
def command_help(name: str) -> str:
    """The help of command ``name`` (its function's docstring), read from its module's source, not imported."""
    module, function = COMMANDS[name]
    spec = importlib.util.find_spec(f"dcmik_cli.cli.{module}")
    assert spec is not None and spec.origin is not None
    for node in ast.parse(Path(spec.origin).read_text(encoding="utf-8")).body:
        if isinstance(node, ast.FunctionDef) and node.name == function:
            return ast.get_docstring(node) or ""
    return ""


class _Commands(MutableMapping[str, Any]):
    """The root group's commands, each loaded (:func:`load_command`) when it is first looked up."""

    def __init__(self) -> None:
        self.loaded: dict[str, Any] = {}

    def __getitem__(self, name: str) -> Any:
        if name not in self.loaded:
            if name not in COMMANDS:
                raise KeyError(name)
            self.loaded[name] = load_command(name)
        return self.loaded[name]

    def __setitem__(self, name: str, command: Any) -> None:
        self.loaded[name] = command

    def __delitem__(self, name: str) -> None:
        del self.loaded[name]

    def __iter__(self) -> Iterator[str]:
        return iter([*COMMANDS, *(n for n in self.loaded if n not in COMMANDS)])

    def __len__(self) -> int:
        return len(list(iter(self)))


class LazyGroup(typer.core.TyperGroup):
    """The root group: a command is imported when it runs or shows its own help; the root's help lists
    the commands not yet loaded by their help text alone (:func:`command_help`)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.commands = _Commands()

    def list_commands(self, ctx: Any) -> list[str]:
        return list(self.commands)

    def get_command(self, ctx: Any, cmd_name: str) -> Any:
        commands = self.commands
        if isinstance(commands, _Commands) and cmd_name in COMMANDS and cmd_name not in commands.loaded:
            return typer.core.TyperCommand(name=cmd_name, help=command_help(cmd_name))  # listed, not run
        return commands.get(cmd_name)

    def resolve_command(self, ctx: Any, args: list[str]) -> Any:
        if args and args[0] in COMMANDS:
            self.commands[args[0]]  # the command that runs: loaded now
        return super().resolve_command(ctx, args)


app = typer.Typer(
    name="dcmik",
    cls=LazyGroup,
    help="Inverse kinematics of many-joint robot arms with learned recurrent (DCM) forward models.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)


@app.callback()
def _root(
    version: Annotated[
        bool,
        typer.Option("--version", help="print the version and exit", callback=_show_version, is_eager=True),
    ] = False,
) -> None:
    """Inverse kinematics of many-joint robot arms with learned recurrent (DCM) forward models."""


_DEFAULT_IN_HELP = re.compile(r"\(default[ :]")


def tidy_help(command: Any) -> Any:
    """Help manners on the built click command tree: no type for value-less flags (``--help`` too),
    no ``[default: ...]`` where the help text already states the default. Returns ``command``; the root
    group's commands are tidied as they load (:func:`load_command`)."""
    params = list(getattr(command, "params", []))
    make_help = getattr(command, "get_help_option", None)
    if make_help is not None:
        original = make_help

        def get_help_option(ctx: Any, _original: Any = original) -> Any:
            option = _original(ctx)
            if option is not None:
                option.metavar = ""
            return option

        command.get_help_option = get_help_option
    for param in params:
        if getattr(param, "is_flag", False) or getattr(param, "count", False):
            param.metavar = ""  # shown as the type column: empty, not <bool>
        if isinstance(param.help, str) and _DEFAULT_IN_HELP.search(param.help):
            param.show_default = False
    commands = getattr(command, "commands", {})
    for sub in commands.loaded.values() if isinstance(commands, _Commands) else commands.values():
        tidy_help(sub)
    return command


def main(argv: list[str] | None = None) -> None:
    """Run the CLI; bad input of any kind ends in one stderr line and exit status 2."""
    try:
        _main(argv)
    except SystemExit as exc:
        code = exc.code
        status = code if isinstance(code, int) else (0 if code is None else 1)
        _leave_process(status)
        if argv is None:  # the process's own entry point (tests call main([...]) in their process)
            end_process(status)
        raise
    _leave_process(0)  # one of several processes: no interpreter shutdown (it can abort)
    if argv is None:
        end_process(0)  # user code ran (a plant): its threads and atexit hooks do not outlive dcmik


def _leave_process(status: int) -> None:
    """:func:`dcmik_cli.learning.distributed.leave_process`, where a command imported it (torch comes with it)."""
    distributed = sys.modules.get("dcmik_cli.learning.distributed")
    if distributed is not None:
        distributed.leave_process(status)


def _main(argv: list[str] | None) -> None:
    keep_freed_memory()  # the step buffers of every training step and solver iteration: no page faults
    command = tidy_help(typer.main.get_command(app))
    args = list(argv if argv is not None else sys.argv[1:])
    if not args:  # bare `dcmik`: the help, on stdout, and success
        args = ["--help"]
    twice = None if "--help" in args else repeated_option(command, args)
    # SIGTERM (a `timeout`, a CI cancel) and Ctrl-C raise KeyboardInterrupt, so temporary files are
    # removed; Typer turns it into exit code 130 silently, hence the list of signals received.
    with interrupts_raise((signal.SIGINT, signal.SIGTERM)) as received:
        try:
            if twice is not None:
                raise DcmikError(twice)
            rv = command.main(args=args, prog_name="dcmik", standalone_mode=False)
        except DcmikError as exc:
            report_error(exc)
        except KeyboardInterrupt:
            received.append(signal.SIGINT)
        except Exception as exc:
            # Typer's (vendored) click exceptions: usage errors carry format_message(); Exit and Abort
            # carry only an exit code. Matched by shape so this works across Typer versions.
            if hasattr(exc, "format_message"):
                report_error(exc.format_message().replace("\n", " "))
            if type(exc).__name__ == "Exit":
                raise SystemExit(getattr(exc, "exit_code", 0)) from None
            if type(exc).__name__ == "Abort":
                report_error("aborted")
            raise
    if received:
        err_console.print("error: interrupted", markup=False)
        raise SystemExit(128 + received[0])
    if isinstance(rv, int) and rv:
        raise SystemExit(rv)


if __name__ == "__main__":
    main()
