"""A hostile user of the torch-free exact solve (solvers/plain.py): values the torch path and the plain
one both mishandled, each refused in one line before any work, the same on both paths."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest
from kernels import need

from dcmik_cli.geometry.units import parse_pose
from tests.cli_run import dcmik_in_process

SOLVE = ("solve", "--urdf", "franka_panda/panda.urdf", "--ee-link", "panda_hand", "--method", "exact")


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        # torch.set_num_threads(100000) crashed the torch path (SIGSEGV, no message); the plain one ran
        (("--threads", "100000"), "--threads must be at most 1024, got 100000"),
        # an OverflowError's traceback from the kernels' int64 settings, on both paths
        (("--seed", "99999999999999999999"), "--seed must be at most 1,000,000,000,000,000,000"),
        (("--iterations", str(2**63)), "--iterations must be at most 1,000,000,000,000,000,000"),
        (("--stall-iterations", str(2**64)), "--stall-iterations must be at most"),
    ],
)
@pytest.mark.parametrize("plain", ["1", "0"])
def test_integers_beyond_the_kernels_are_refused_before_the_solve(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, extra, message, plain
) -> None:
    monkeypatch.setenv("DCMIK_FASTKIN_PLAIN", plain)
    out = tmp_path / "s.json"
    code, stdout, err = dcmik_in_process(capsys, *SOLVE, "--pose", "0.5,0.1,0.4", *extra, "--out", str(out))
    assert code == 2 and "Traceback" not in err
    assert err.strip().splitlines() == [err.strip()] and message in err, err
    assert stdout == "" and list(tmp_path.iterdir()) == []


def test_a_huge_quaternion_is_normalised_without_a_numpy_warning() -> None:
    """``--pose 0.5,0.1,0.4,1e308,1e308,0,0`` printed numpy's 'overflow encountered in square' (two lines of
    source) on stderr before solving."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert parse_pose("0.5,0.1,0.4,1e308,1e308,0,0")[3] == 1e308
        with pytest.raises(Exception, match="zero quaternion"):
            parse_pose("0.5,0.1,0.4,1e-300,0,0,0")


DAMAGES = [
    "garbage",
    "another library",
    "truncated",
    "a loadable prefix",
    "truncated, an old marker",
    "garbage in its code, an old marker",  # opens and resolves its functions, dies in the solve (SIGILL)
    "no marker",
]


@pytest.mark.parametrize("damage", DAMAGES)
def test_a_damaged_cached_plain_library_is_built_again_and_used(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, damage: str
) -> None:
    """A cached library is checked against the sha256 its build wrote into ``dcmik.built`` before it is
    opened: a truncated one killed the solve in dlopen (SIGBUS: no message, no file, and ``make setup``'s
    ``python -m dcmik_cli.kernels.fastkin`` died too); another ``.so`` copied over it kept every later solve on
    the torch path (``undefined symbol``). Each is built again, and the new build used at once (dlopen
    hands back a library already opened under the same name). The "compiler" here copies the real build,
    so that no compile runs."""
    import hashlib
    import os
    import shutil
    import stat

    from dcmik_cli.kernels import fastkin

    real = fastkin.plain_library()
    need(real is not None, f"the plain compiled library did not build: {fastkin.plain_error()}")
    built = fastkin.plain_folder() / "libdcmik_fastkin.so"
    compiler = tmp_path / "cxx"
    compiler.write_text(f'#!/bin/sh\nfor a; do last="$a"; done\ncp "{built}" "$last"\n')
    compiler.chmod(compiler.stat().st_mode | stat.S_IXUSR)
    monkeypatch.setenv("DCMIK_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("CXX", str(compiler))
    folder = fastkin.plain_folder()
    shutil.copytree(built.parent, folder)
    digest = hashlib.sha256(built.read_bytes()).hexdigest()
    (folder / "dcmik.built").write_text(f"{folder.name} {digest}\n")  # as a build writes it
    libm = next((p for p in ("/lib/x86_64-linux-gnu/libm.so.6", "/usr/lib/libm.so.6") if os.path.exists(p)), None)
    if damage == "garbage":
        (folder / "libdcmik_fastkin.so").write_text("not a library\n")
    elif damage.startswith("truncated"):  # dlopen mapped past its end: SIGBUS, no message, nothing written
        (folder / "libdcmik_fastkin.so").write_bytes(built.read_bytes()[:1000])
        if damage.endswith("an old marker"):  # written before the digest was: built again
            (folder / "dcmik.built").write_text(f"{folder.name}\n")
    elif damage.startswith("garbage in its code"):
        data = built.read_bytes()
        (folder / "libdcmik_fastkin.so").write_bytes(data[:4096] + b"\xff" * (len(data) - 8192) + data[-4096:])
        (folder / "dcmik.built").write_text(f"{folder.name}\n")
    elif damage == "no marker":
        (folder / "dcmik.built").unlink()
    elif damage == "a loadable prefix":  # loads and solves today: still not what was built
        (folder / "libdcmik_fastkin.so").write_bytes(built.read_bytes()[:-4000])
    elif libm is None:
        pytest.skip("no libm to copy over the library")
    else:
        shutil.copy(libm, folder / "libdcmik_fastkin.so")
    monkeypatch.delitem(fastkin._state, "plain")
    monkeypatch.delitem(fastkin._state, "plain_error", raising=False)
    lib = fastkin.plain_library()
    assert lib is not None, fastkin.plain_error()
    assert all(hasattr(lib, name) for name in fastkin.PLAIN_FUNCTIONS)
    assert (folder / "libdcmik_fastkin.so").read_bytes() == built.read_bytes()
    assert (folder / "dcmik.built").read_text().split() == [folder.name, digest]


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (("--lock", "0,1,2,3,4,5,6"), "--lock locks all 7 joint values: nothing would move"),
        (("--lock", "0,1,2,3,4,5,6", "--sequential"), "--lock locks all 7 joint values: nothing would move"),
        (("--restarts", "1000000000"), "1 targets × 1000000001 starts needs about"),
    ],
)
def test_a_refused_solve_draws_no_progress_bar(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: tuple[str, ...], message: str
) -> None:
    """The lock and the memory were checked inside the solve, after the bar began: a refusal left the bar's
    line ('solve panda-panda_hand exact 0/500') on stdout, on both paths."""
    out = tmp_path / "s.json"
    code, stdout, err = dcmik_in_process(capsys, *SOLVE, "--pose", "0.5,0.1,0.4", *extra, "--out", str(out))
    assert (code, stdout) == (2, "") and message in err and len(err.strip().splitlines()) == 1, (stdout, err)
    assert list(tmp_path.iterdir()) == []
