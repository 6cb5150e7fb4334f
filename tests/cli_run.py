"""The command line run in this process, for the tests: exit status, stdout and stderr of one call."""

from __future__ import annotations

import pytest

from dcmik_cli.cli.app import main


def dcmik_in_process(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    """``dcmik ARGS`` in this process; returns (exit status, stdout, stderr)."""
    code = 0
    try:
        main(list(args))
    except SystemExit as exc:
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return code, out, err
