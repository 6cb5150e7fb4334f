"""Start-up (issue 21): what ``dcmik`` imports before it does anything. Structural, never timed: a fresh
interpreter runs the command line and reports which heavy modules ended up in ``sys.modules``.

``dcmik --version`` and the help need none of torch, PyBullet, matplotlib and pyarrow; a command's
module (and what it needs) is imported when that command runs or shows its own help
(:class:`~dcmik_cli.cli.app.LazyGroup`). A one-target exact solve of a URDF arm into JSON needs none of
them either: the URDF is read with the standard library (``arms/urdf_reader.py``, not yourdfpy with
trimesh, scipy and networkx), pyarrow loads only where Parquet is read or written, and the exact solve
runs in the plain compiled library (:func:`dcmik_cli.kernels.fastkin.plain_library`, through ctypes) with torch
imported nowhere on its way (:mod:`dcmik_cli.lazytorch`); it writes what the torch path writes, byte
for byte but the wall time.
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
from pathlib import Path

import pytest
from kernels import need

from dcmik_cli.cli.app import COMMANDS, command_help, load_command

HEAVY = ("torch", "pybullet", "matplotlib", "pyarrow")
# what a one-target exact solve into JSON does without (yourdfpy and the mesh stack it drags in)
NOT_FOR_A_SOLVE = ("pybullet", "matplotlib", "pyarrow", "yourdfpy", "trimesh", "scipy", "networkx", "lxml")


def _imports(*args: str, heavy: tuple[str, ...] = HEAVY, env: dict[str, str] | None = None) -> tuple[set[str], str]:
    """``(the modules of ``heavy`` imported, stdout)`` of ``dcmik ARGS`` in a fresh interpreter (``env``: its
    environment)."""
    code = (
        "import json, sys\n"
        "from dcmik_cli.cli.app import main\n"
        "try:\n"
        f"    main({list(args)!r})\n"
        "except SystemExit:\n"
        "    pass\n"
        f"print(json.dumps([m for m in {heavy!r} if m in sys.modules]), file=sys.stderr)\n"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env)
    return set(json.loads(run.stderr.strip().splitlines()[-1])), run.stdout


@pytest.mark.parametrize("args", [("--version",), ("--help",), ()])
def test_version_and_help_import_nothing_heavy(args: tuple[str, ...]) -> None:
    heavy, out = _imports(*args)
    assert heavy == set(), f"dcmik {' '.join(args)} imported {sorted(heavy)}"
    if args == ("--version",):
        assert out.startswith("dcmik ")
    else:
        assert all(name in out for name in COMMANDS), out


def test_python_m_dcmik_starts_light() -> None:
    """``python -m dcmik_cli --version``: the module the console script's ``main`` lives in, run as users run it."""
    code = (
        "import runpy, sys\n"
        "sys.argv = ['dcmik', '--version']\n"
        "try:\n"
        "    runpy.run_module('dcmik_cli', run_name='__main__')\n"
        "except SystemExit as exc:\n"
        "    assert exc.code in (0, None), exc.code\n"
        f"print('HEAVY', *[m for m in {HEAVY!r} if m in sys.modules], file=sys.stderr)\n"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert run.stdout.startswith("dcmik "), run.stdout
    assert [line.split()[1:] for line in run.stderr.splitlines() if line.startswith("HEAVY")] == [[]], run.stderr


def test_a_command_that_runs_imports_what_it_needs() -> None:
    heavy, out = _imports("solve", "--help")
    assert "--method" in out  # its options come from the solver's settings: its module loaded
    assert heavy == set()  # and the solvers' registry, which names them, imports no torch


def test_a_one_target_exact_solve_into_json_imports_no_torch_no_urdf_mesh_stack_and_no_pyarrow(
    tmp_path: Path,
) -> None:
    """issue 21: the one-target solve of the README imports neither torch nor any of ``NOT_FOR_A_SOLVE``."""
    from dcmik_cli.kernels import fastkin

    need(fastkin.plain_library() is not None, f"the plain compiled library did not build: {fastkin.plain_error()}")
    out = tmp_path / "s.json"
    args = ["solve", "--urdf", "franka_panda/panda.urdf", "--ee-link", "panda_hand", "--method", "exact"]
    imported, _ = _imports(*args, "--pose", "0.5,0.1,0.4", "--out", str(out), heavy=("torch", *NOT_FOR_A_SOLVE))
    assert imported == set(), f"the solve imported {sorted(imported)}"
    rows = json.loads(out.read_text())  # and it solved, into the JSON rows of docs/design.md §2.3
    assert len(rows) == 1 and rows[0]["converged"] is True
    assert (out.parent / "s.meta.json").is_file()


@pytest.mark.parametrize(
    "extra",
    [
        ("--pose", "0.4,0.1,0.5,1,0,0,0"),  # the README's target, the default (lazy) restarts
        ("--pose", "0.5,0.1,0.4,1,0,0,0", "--pose", "0.3,-0.2,0.6,0,1,0,0", "--restarts", "2", "--threads", "2"),
        ("--pose", "3,0,0"),  # beyond the reach: the warning, and the closest pose
    ],
)
def test_the_solve_without_torch_writes_what_the_torch_path_writes(tmp_path: Path, extra: tuple[str, ...]) -> None:
    """The same command with ``DCMIK_FASTKIN_PLAIN=0`` (torch, its extension, the loop's call): the same
    output files byte for byte, wall time aside, the same lines printed; only the torch-free one imports no
    torch."""
    import os

    from dcmik_cli.kernels import fastkin

    need(
        not (fastkin.plain_library() is None or fastkin.ops() is None),
        f"the compiled kernels did not build: {fastkin.plain_error() or fastkin.build_error()}",
    )
    args = ["solve", "--urdf", "franka_panda/panda.urdf", "--ee-link", "panda_hand", "--method", "exact", *extra]
    seen = {}
    for name, plain in (("plain", "1"), ("torch", "0")):
        out = tmp_path / name / "s.json"
        out.parent.mkdir()
        env = {**os.environ, "DCMIK_FASTKIN_PLAIN": plain, "COLUMNS": "120"}
        imported, text = _imports(*args, "--out", str(out), heavy=("torch",), env=env)
        meta = json.loads((out.parent / "s.meta.json").read_text())
        meta.pop("seconds")
        lines = [line for line in text.splitlines() if "seconds" not in line and "targets/s" not in line]
        seen[name] = (
            imported,
            out.read_bytes(),
            meta,
            [line.replace(str(out), "OUT") for line in lines if "━" not in line],
        )
    assert seen["plain"][0] == set() and seen["torch"][0] == {"torch"}
    assert seen["plain"][1] == seen["torch"][1]  # the solutions, byte for byte
    assert seen["plain"][2] == seen["torch"][2]  # the metadata, but its wall time
    assert seen["plain"][3] == seen["torch"][3]  # the summary


@pytest.mark.parametrize("name", list(COMMANDS))
def test_the_root_help_lists_each_command_by_its_own_help(name: str) -> None:
    assert command_help(name) == load_command(name).help
    assert command_help(name).strip()


def test_the_compiled_kernels_load_without_torchs_extension_builder() -> None:
    """A kernel built before loads without ``torch.utils.cpp_extension`` (it imports setuptools), from
    the folder torch's builder would use."""
    from torch.utils.cpp_extension import _get_build_directory

    from dcmik_cli.kernels import fastcell, fastkin

    need(fastkin.ops() is not None, f"the compiled kernels did not build: {fastkin.build_error()}")
    name = "dcmik_fastkin_probe"
    torch_folder = Path(_get_build_directory(name, False))  # made by torch's builder: removed again
    with contextlib.suppress(OSError):
        torch_folder.rmdir()
    assert fastcell.build_folder(name) == torch_folder
    code = (
        "import sys\n"
        "from dcmik_cli.kernels import fastkin\n"
        "assert fastkin.ops() is not None, fastkin.build_error()\n"
        "print('torch.utils.cpp_extension' in sys.modules)\n"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split() == ["False"], run.stdout


def test_without_a_compiler_the_solve_takes_the_torch_path(tmp_path: Path) -> None:
    """A plain library that cannot be built (no compiler, an empty cache) leaves today's path: the same
    answer, torch imported; the failure is said by ``python -m dcmik_cli.kernels.fastkin`` (``make setup``)."""
    import os

    env = {**os.environ, "CXX": str(tmp_path / "no-compiler"), "DCMIK_CACHE_DIR": str(tmp_path / "cache")}
    out = tmp_path / "s.json"
    args = ["solve", "--urdf", "franka_panda/panda.urdf", "--ee-link", "panda_hand", "--method", "exact"]
    imported, _ = _imports(*args, "--pose", "0.5,0.1,0.4,1,0,0,0", "--out", str(out), heavy=("torch",), env=env)
    assert imported == {"torch"}
    assert json.loads(out.read_text())[0]["converged"] is True
    run = subprocess.run(
        [sys.executable, "-m", "dcmik_cli.kernels.fastkin"], capture_output=True, text=True, timeout=300, env=env
    )
    assert "dcmik fastkin plain: unavailable (FileNotFoundError" in run.stdout, run.stdout
