"""Hostile input, fourth probe: plants that end, crash or hang their process, answer off-unit quaternions,
or name files that are missing; and a plant that imports a module beside it.

A ``FILE.py:FUNCTION`` plant ran inside dcmik: ``os._exit(0)`` ended dcmik with exit status 0, no output
and no message; a segfault ended it with 139; a plant that never answered hung it. It now runs in a
process of its own (:mod:`dcmik_cli.solving.plants.child`): each of these is one line and exit status 2, nothing
written, and the plant's process gone afterwards. A quaternion of norm 5 was taken (normalised) where a
measurement file refuses anything 0.001 off unit. These run in this process: what escapes the plant would
end pytest itself.
"""

from __future__ import annotations

import gc
import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from cli_run import COMMAND, ENV, ROOT, dcmik_in_process

from dcmik_cli.errors import DcmikError
from dcmik_cli.geometry.arms import chain_arm
from dcmik_cli.solving.plants import PLANT_KINDS, plant_from_spec, to_pose9

HELPER = """
import numpy as np
import torch
from dcmik_cli.geometry.arms import chain_arm
from dcmik_cli.geometry.units import pose9_to_metres

ARM = chain_arm(2)


def good(q):
    xyz, quat = pose9_to_metres(ARM, ARM.forward_kinematics(torch.from_numpy(np.asarray(q))).numpy())
    return np.concatenate([xyz, quat], 1)
"""

# the plant imports `helper`, the module beside it: its folder is on its import path, as a script's
HEAD = (
    "import ctypes, os, sys, time\nfrom helper import good\nopen(os.environ['PID_FILE'], 'w').write(str(os.getpid()))\n"
)

# case -> (the plant's body, the words of its one line; None: it succeeds)
CASES: dict[str, tuple[str, tuple[str, ...] | None]] = {
    "beside": ("def f(q):\n    return good(q)", None),
    "os_exit_0": ("def f(q):\n    os._exit(0)", ("its process exited with status 0 while measuring",)),
    "os_exit_at_import": ("os._exit(0)\ndef f(q):\n    return good(q)", ("exited with status 0 while importing",)),
    "segfault": ("def f(q):\n    ctypes.string_at(0)", ("its process was killed by SIGSEGV",)),
    "kill_self": ("def f(q):\n    os.kill(os.getpid(), 9)", ("was killed by SIGKILL",)),
    "hang": ("def f(q):\n    time.sleep(3600)", ("did not answer within 20 s", "--plant-timeout")),
    "hang_at_import": ("time.sleep(3600)\ndef f(q):\n    return good(q)", ("did not answer within 20 s", "importing")),
    "norm_5": (
        "def f(q):\n    a = good(q)\n    a[:, 3:] *= 5\n    return a",
        ("returned a quaternion of norm 5 in row 0", "unit quaternion (to 0.001)"),
    ),
    "wxyz_order": (  # w, x, y, z: still unit, so it cannot be told from a turn; a half-norm one can
        "def f(q):\n    a = good(q)\n    a[:, 3:] *= 1.002\n    return a",
        ("norm 1.002",),
    ),
    "sys_exit": ("def f(q):\n    sys.exit(3)", ("sys.exit(3)",)),  # the in-process rules still hold there
}

SOLVE = ["solve", "--chain", "2", "--method", "exact", "--random", "3", "--iterations", "5"]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (not yet reaped) is gone for our purpose
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_plant_that_ends_crashes_or_hangs_its_process_is_one_line(
    case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    body, words = CASES[case]
    (tmp_path / "helper.py").write_text(HELPER)
    (tmp_path / "plant.py").write_text(HEAD + body + "\n")
    pid_file = tmp_path / "pid"
    monkeypatch.setenv("PID_FILE", str(pid_file))
    out = tmp_path / "out" / "s.parquet"
    out.parent.mkdir()
    timeout = "20" if case.startswith("hang") else "600"  # a loaded machine's import of torch fits in 600 s
    args = [*SOLVE, "--plant-timeout", timeout, "--plant", f"{tmp_path / 'plant.py'}:f", "--out", str(out)]
    code, stdout, stderr = dcmik_in_process(capsys, *args)
    assert "Traceback" not in stdout + stderr, stderr[-2000:]
    if words is None:
        assert code == 0 and out.exists(), stderr[-2000:]
    else:
        lines = stderr.strip().splitlines()
        assert code == 2 and len(lines) == 1, (code, stderr[-2000:])
        assert lines[0].startswith(("error: plant", "error: --plant")), lines[0]
        for word in words:
            assert word in lines[0], lines[0]
        assert os.listdir(out.parent) == [], "nothing written, no temporary file left"
    pid = int(pid_file.read_text())
    for _ in range(100):  # killed by dcmik, or when the plant is dropped (the command's rig collected)
        gc.collect()
        if not _alive(pid):
            break
        time.sleep(0.1)
    assert not _alive(pid), "the plant's process outlived the command"


def test_sigterm_while_a_plant_hangs_ends_dcmik_and_the_plant(tmp_path: Path) -> None:
    (tmp_path / "helper.py").write_text(HELPER)
    (tmp_path / "plant.py").write_text(HEAD + "def f(q):\n    time.sleep(3600)\n")
    pid_file = tmp_path / "pid"
    env = {**ENV, "PID_FILE": str(pid_file), "PYTHONPATH": str(ROOT)}
    args = [*COMMAND, *SOLVE, "--plant", f"{tmp_path / 'plant.py'}:f", "--out", str(tmp_path / "s.parquet")]
    proc = subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for _ in range(1200):
        if pid_file.exists() and pid_file.read_text():
            break
        time.sleep(0.1)
    time.sleep(1.0)  # the plant imported, now asked
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 143, stderr[-2000:]
    assert "Traceback" not in stderr
    pid = int(pid_file.read_text())
    for _ in range(100):
        if not _alive(pid):
            break
        time.sleep(0.1)
    assert not _alive(pid)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["helper.py", "pid", "plant.py"]


@pytest.mark.parametrize("value", ["0", "-1", "nan", "inf", "1e9"])
def test_a_plant_timeout_outside_its_bounds_is_refused(
    value: str, tiny_chain_model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    out.mkdir()
    for command in (
        [*SOLVE, "--out", str(out / "s.json")],
        ["eval", "--model", str(tiny_chain_model), "--out", str(out / "e")],
    ):
        code, _, stderr = dcmik_in_process(capsys, *command, "--plant-timeout", value)
        assert code == 2 and "--plant-timeout must lie in (0, 86400]" in stderr, stderr
        assert list(out.iterdir()) == []


def test_every_answer_of_every_plant_kind_is_checked_to_be_a_unit_quaternion() -> None:
    """The class: every kind's answer goes through :func:`to_pose9`; off unit by more than 0.001 is refused,
    within it is taken (normalised), for ``(B, 7)`` answers; matrices are checked to be rotations."""
    arm = chain_arm(2)
    good = np.array([[0.5, 0.1, 0.2, 0.0, 0.0, 0.0, 1.0]] * 3)
    for scale in (5.0, 0.5, 1.0011, 0.9989):
        bad = good.copy()
        bad[1, 3:] *= scale
        with pytest.raises(DcmikError, match=f"quaternion of norm {scale:.4g} in row 1"):
            to_pose9(arm, bad, 3, "p")
    near = good.copy()
    near[:, 3:] *= 1.0009
    assert np.allclose(to_pose9(arm, near, 3, "p"), to_pose9(arm, good, 3, "p"))
    # a new kind: add its case below (a soft arm's spec names no other file: no missing-file case)
    assert set(PLANT_KINDS) == {"urdf", "joint-errors", "function", "soft"}


@pytest.mark.parametrize("kind", ["urdf", "joint-errors", "function"])
def test_every_plant_kind_names_the_plant_and_its_file_when_a_file_is_missing(kind: str, tmp_path: Path) -> None:
    """A JSON plant naming a missing URDF said only 'URDF file not found: real.urdf' (no --plant, no JSON)."""
    arm = chain_arm(2)
    if kind == "urdf":
        spec, words = str(tmp_path / "missing.urdf"), ["missing.urdf"]
    elif kind == "joint-errors":
        spec = str(tmp_path / "plant.json")
        (tmp_path / "plant.json").write_text(json.dumps({"urdf": "gone.urdf"}))
        words = ["plant.json", "gone.urdf"]
    else:
        spec, words = f"{tmp_path / 'missing.py'}:f", ["missing.py"]
    with pytest.raises(DcmikError) as info:
        plant_from_spec(spec, arm)
    assert info.value.fields == ("plant",), info.value.template
    for word in words:
        assert word in str(info.value), str(info.value)
