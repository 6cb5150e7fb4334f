"""Hostile input, third probe (issue 22), case 4: plants (``--plant FILE.py:FUNCTION``) that leave the rules.

User code is trusted to run, not to break dcmik's promises. Each plant below ran as its own ``dcmik
solve`` process (a real exit status, a real interpreter shutdown), all started at once. Before the
fix: ``SystemExit`` exited 0 with nothing written and nothing said; ``sys.exit``, an exit at import
and ``KeyboardInterrupt`` bypassed the error handling; a tensor with ``requires_grad``, an ``__array__``
that raises, ``GeneratorExit``, an ``__str__`` that raises and a closed ``sys.stdout`` were tracebacks;
``os.chdir`` moved the relative ``--out``; a non-daemon thread kept dcmik running forever; complex
values lost their imaginary part with a warning. Now each ends in one line and exit 2, or succeeds
with its output where the user asked, and the process ends.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
import pytest
from cli_run import COMMAND, ENV, ROOT, dcmik_in_process

COMMON = """
import os, sys, threading, time
import numpy as np
import torch
from dcmik_cli.geometry.arms import chain_arm
from dcmik_cli.geometry.units import pose9_to_metres

ARM = chain_arm(2)


def good(q):
    xyz, quat = pose9_to_metres(ARM, ARM.forward_kinematics(torch.from_numpy(np.asarray(q))).numpy())
    return np.concatenate([xyz, quat], 1)
"""

# case -> (the plant's body: module code, then `def f(q):`), expected exit status, words of the line)
CASES: dict[str, tuple[str, int, tuple[str, ...]]] = {
    "system_exit": ("def f(q):\n    raise SystemExit", 2, ("SystemExit", "sys.exit()")),
    "sys_exit_message": ("def f(q):\n    sys.exit('tracker gone')", 2, ("sys.exit('tracker gone')",)),
    "sys_exit_2": ("def f(q):\n    sys.exit(2)", 2, ("sys.exit(2)",)),
    "exit_at_import": ("sys.exit(0)\ndef f(q):\n    return good(q)", 2, ("importing", "sys.exit(0)")),
    "keyboard_interrupt": ("def f(q):\n    raise KeyboardInterrupt", 2, ("KeyboardInterrupt", "not by Ctrl-C")),
    "generator_exit": ("def f(q):\n    raise GeneratorExit", 2, ("GeneratorExit",)),
    "str_raises": (
        "class E(Exception):\n    def __str__(self):\n        raise SystemExit(3)\ndef f(q):\n    raise E()",
        2,
        ("E: (its message cannot be printed)",),
    ),
    "array_raises": (
        "class A:\n    def __array__(self, *a, **k):\n        raise SystemExit('boom')\ndef f(q):\n    return A()",
        2,
        ("SystemExit",),
    ),
    "array_raises_error": (
        "class A:\n    def __array__(self, *a, **k):\n        raise ValueError('no numbers')\n"
        "def f(q):\n    return A()",
        2,
        ("returned A, not an array of numbers", "no numbers"),
    ),
    "complex": ("def f(q):\n    return good(q) + 1e-3j", 2, ("complex",)),
    "requires_grad": ("def f(q):\n    return torch.tensor(good(q), requires_grad=True)", 0, ()),
    "closes_stdout": ("def f(q):\n    sys.stdout.close()\n    sys.stderr.close()\n    return good(q)", 0, ()),
    "chdir": ("def f(q):\n    os.chdir(os.environ['ELSEWHERE'])\n    return good(q)", 0, ()),
    "thread": (
        "def f(q):\n    threading.Thread(target=time.sleep, args=(3600,)).start()\n    return good(q)",
        0,
        (),
    ),
    "escape_codes": ("def f(q):\n    raise ValueError('\\x1b[31mred\\nsecond line')", 2, ("?[31mred",)),
}


SUBPROCESS = {"closes_stdout", "thread"}  # a real interpreter exit and real standard streams


SOLVE = ["solve", "--chain", "2", "--method", "exact", "--plant", "plant.py:f", "--random", "3"]
SOLVE += ["--iterations", "5", "--out", "out.parquet"]  # relative: it must not follow a plant's os.chdir


def _folder(tmp_path_factory: pytest.TempPathFactory, case: str) -> Path:
    folder = tmp_path_factory.mktemp(case)
    (folder / "plant.py").write_text(COMMON + CASES[case][0] + "\n")
    (folder / "elsewhere").mkdir()
    return folder


@pytest.fixture(scope="module")
def processes(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The cases that need their own process, started at once, each in its own folder; case -> outcome."""
    started = {}
    for case in sorted(SUBPROCESS):
        folder = _folder(tmp_path_factory, case)
        env = {**ENV, "ELSEWHERE": str(folder / "elsewhere"), "PYTHONPATH": str(ROOT)}
        proc = subprocess.Popen(
            [*COMMAND, *SOLVE], cwd=folder, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        started[case] = (proc, folder)
    out = {}
    for case, (proc, folder) in started.items():
        try:
            stdout, stderr = proc.communicate(timeout=300)
        except subprocess.TimeoutExpired:  # the thread case before the fix: dcmik never exited
            proc.kill()
            stdout, stderr = proc.communicate()
            out[case] = ("timeout", stdout, stderr, folder)
            continue
        out[case] = (proc.returncode, stdout, stderr, folder)
    return out


@pytest.mark.parametrize("case", sorted(CASES))
def test_plants_that_leave_the_rules(
    case: str,
    processes: dict[str, Any],
    tmp_path_factory: pytest.TempPathFactory,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    if case in SUBPROCESS:
        code, stdout, stderr, folder = processes[case]
    else:  # in this process: what escapes the plant would end pytest itself
        folder = _folder(tmp_path_factory, case)
        monkeypatch.chdir(folder)
        monkeypatch.setenv("ELSEWHERE", str(folder / "elsewhere"))
        code, stdout, stderr = dcmik_in_process(capsys, *SOLVE)
        assert Path.cwd() == folder, "the plant's os.chdir outlived its call"
    _, expected, words = CASES[case]
    assert code == expected, (code, stderr[-2000:])
    assert "Traceback" not in stdout + stderr and "Warning" not in stderr, stderr[-2000:]
    files = sorted(p.name for p in folder.iterdir())
    assert os.listdir(folder / "elsewhere") == [], "a write followed the plant's os.chdir"
    if expected == 2:
        lines = stderr.splitlines()
        assert len(lines) == 1 and lines[0].startswith(("error: plant", "error: --plant")), stderr
        for word in words:
            assert word in lines[0], lines[0]
        assert "\x1b" not in lines[0]
        assert files == ["elsewhere", "plant.py"], files  # nothing written, no temporary file left
    else:
        assert stderr == "", stderr
        assert "out.parquet" in files and not [f for f in files if f.endswith(".tmp")], files
        assert pq.read_table(folder / "out.parquet").num_rows == 3
