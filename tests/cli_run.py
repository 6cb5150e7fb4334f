"""The command line for the tests: one call run in this process (:func:`dcmik_in_process`), or as its own
``python -m dcmik_cli`` process (:func:`dcmik_process`, :func:`dcmik_spawn`) where a test needs a real
exit, a signal or several processes."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from dcmik_cli.cli.app import main

ROOT = Path(__file__).resolve().parents[1]
# one torch thread per process (the tests run side by side on two cores); wide lines: no wrapped messages
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "COLUMNS": "200"}
COMMAND = (sys.executable, "-m", "dcmik_cli")


def dcmik_in_process(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    """``dcmik ARGS`` in this process; returns (exit status, stdout, stderr)."""
    code = 0
    try:
        main(list(args))
    except SystemExit as exc:
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return code, out, err


def dcmik_process(
    *args: str, env: dict[str, str] | None = None, timeout: float = 120
) -> subprocess.CompletedProcess[str]:
    """``dcmik ARGS`` as its own process, to its end; stdout and stderr captured as text. ``env`` is
    added to :data:`ENV`."""
    return subprocess.run(
        [*COMMAND, *args], capture_output=True, text=True, env={**ENV, **(env or {})}, cwd=ROOT, timeout=timeout
    )


def dcmik_spawn(*args: str, **popen: Any) -> subprocess.Popen[str]:
    """``dcmik ARGS`` started as its own process (stdout and stderr piped unless ``popen`` says otherwise)."""
    options: dict[str, Any] = {
        "stdout": subprocess.PIPE,
        "stderr": subprocess.PIPE,
        "text": True,
        "env": ENV,
        "cwd": ROOT,
    }
    return subprocess.Popen([*COMMAND, *args], **{**options, **popen})
