"""The ``dcmik`` Typer application and its entry point.

CLI manners (issue 10): ``dcmik --version``; bare ``dcmik`` prints the help and exits 0; flags that take
no value show no ``<bool>`` type in the help, and an option whose help text already says its default
(``(default ...)``) does not repeat it as ``[default: ...]``. Each command's ``--help`` ends with the pose
layout and examples of :mod:`dcmik_cli.cli.help`.
"""

from __future__ import annotations

import re
import signal
import sys
from typing import Annotated, Any

import typer

from dcmik_cli import distributed
from dcmik_cli.allocator import keep_freed_memory
from dcmik_cli.cli import calibrate, gen_data, info, solve, train
from dcmik_cli.cli import eval as eval_cli
from dcmik_cli.cli.common import console, err_console, report_error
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


app = typer.Typer(
    name="dcmik",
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


app.command("gen-data", epilog=epilog("gen-data"))(gen_data.gen_data)
app.command("train", epilog=epilog("train"))(train.train)
app.command("solve", epilog=epilog("solve"))(solve.solve)
app.command("eval", epilog=epilog("eval"))(eval_cli.eval_command)
app.command("info", epilog=epilog("info"))(info.info)
app.command("calibrate", epilog=epilog("calibrate"))(calibrate.calibrate)

_DEFAULT_IN_HELP = re.compile(r"\(default[ :]")


def tidy_help(command: Any) -> Any:
    """Help manners on the built click command tree: no type for value-less flags (``--help`` too),
    no ``[default: ...]`` where the help text already states the default. Returns ``command``."""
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
    for sub in getattr(command, "commands", {}).values():
        tidy_help(sub)
    return command


def _registry_help(command: typer.main.click.Group) -> None:  # type: ignore[name-defined]
    """Fill the solver options' help from the registry, as it is when the command runs (a method
    registered by a plug-in or a test shows up too)."""
    from dcmik_cli.solvers import SOLVERS, eval_methods

    methods = "; ".join(f"{name}: {cls.summary}" for name, cls in SOLVERS.items())
    for name, param, text in (
        ("solve", "method", f"the solver — {methods}"),
        ("eval", "methods", f"comma-separated rows, default all: {', '.join(eval_methods())}"),
    ):
        for p in command.commands[name].params:
            if p.name == param:
                p.help = text


def main(argv: list[str] | None = None) -> None:
    """Run the CLI; bad input of any kind ends in one stderr line and exit status 2."""
    try:
        _main(argv)
    except SystemExit as exc:
        code = exc.code
        status = code if isinstance(code, int) else (0 if code is None else 1)
        distributed.leave_process(status)
        if argv is None:  # the process's own entry point (tests call main([...]) in their process)
            end_process(status)
        raise
    distributed.leave_process(0)  # one of several processes: no interpreter shutdown (it can abort)
    if argv is None:
        end_process(0)  # user code ran (a plant): its threads and atexit hooks do not outlive dcmik


def _main(argv: list[str] | None) -> None:
    keep_freed_memory()  # the step buffers of every training step and solver iteration: no page faults
    command = tidy_help(typer.main.get_command(app))
    _registry_help(command)
    args = list(argv if argv is not None else sys.argv[1:])
    if not args:  # bare `dcmik`: the help, on stdout, and success
        args = ["--help"]
    # SIGTERM (a `timeout`, a CI cancel) and Ctrl-C raise KeyboardInterrupt, so temporary files are
    # removed; Typer turns it into exit code 130 silently, hence the list of signals received.
    with interrupts_raise((signal.SIGINT, signal.SIGTERM)) as received:
        try:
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
