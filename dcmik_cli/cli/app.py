"""The ``dcmik`` Typer application and its entry point."""

from __future__ import annotations

import signal
import sys

import typer

from dcmik_cli.cli import eval as eval_cli
from dcmik_cli.cli import gen_data, solve, train
from dcmik_cli.cli.common import err_console, report_error
from dcmik_cli.errors import DcmikError
from dcmik_cli.io import interrupts_raise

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


def main(argv: list[str] | None = None) -> None:
    """Run the CLI; bad input of any kind ends in one stderr line and exit status 2."""
    command = typer.main.get_command(app)
    # SIGTERM (a `timeout`, a CI cancel) and Ctrl-C raise KeyboardInterrupt, so temporary files are
    # removed; Typer turns it into exit code 130 silently, hence the list of signals received.
    with interrupts_raise((signal.SIGINT, signal.SIGTERM)) as received:
        try:
            rv = command.main(args=argv if argv is not None else sys.argv[1:], prog_name="dcmik", standalone_mode=False)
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
