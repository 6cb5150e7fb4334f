"""The ``dcmik`` Typer application and its entry point."""

from __future__ import annotations

import sys

import typer

from dcmik_cli.cli import eval as eval_cli
from dcmik_cli.cli import gen_data, solve, train
from dcmik_cli.cli.common import report_error
from dcmik_cli.errors import DcmikError

app = typer.Typer(
    name="dcmik",
    help="Inverse kinematics of many-joint robot arms with learned recurrent (DCM) forward models.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)


@app.callback()
def _root() -> None:
    """Inverse kinematics of many-joint robot arms with learned recurrent (DCM) forward models."""


app.command("gen-data")(gen_data.gen_data)
app.command("train")(train.train)
app.command("solve")(solve.solve)
app.command("eval")(eval_cli.eval_command)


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
    command = typer.main.get_command(app)
    _registry_help(command)
    try:
        rv = command.main(args=argv if argv is not None else sys.argv[1:], prog_name="dcmik", standalone_mode=False)
    except DcmikError as exc:
        report_error(exc)
    except KeyboardInterrupt:
        report_error("interrupted")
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
    if isinstance(rv, int) and rv:
        raise SystemExit(rv)


if __name__ == "__main__":
    main()
