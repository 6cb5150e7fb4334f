"""A damaged compiled kernel in the cache: every cached library (fastcell's and fastkin's torch extensions
under ``TORCH_EXTENSIONS_DIR``, fastkin's plain library under ``DCMIK_CACHE_DIR``) is checked against the
digest its build recorded before it is opened, and built again where it differs; a marker written by an
older dcmik (no digest) has its library opened in a child process first. A truncated library killed
every ``solve`` and ``train`` with SIGBUS (exit 135), garbage in its code with SIGSEGV (139), and was never
rebuilt. Each case runs in a child process (a crash there fails the test instead of the suite), on a
private copy of the cache."""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from dcmik_cli.kernels import cache as kernelcache
from dcmik_cli.kernels import fastcell, fastkin

ROOT = Path(__file__).resolve().parents[1]

DAMAGES = [
    "truncated",
    "garbage in its middle",
    "random bytes",
    "truncated, no marker",
    "truncated, an old marker",
    "garbage in its middle, an old marker",
]


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _damage(library: Path, done: Path, damage: str) -> None:
    data = library.read_bytes()
    if damage.startswith("truncated"):
        library.write_bytes(data[: len(data) // 3])
    elif damage.startswith("garbage"):  # the same length: only the digest tells it from the build
        middle = len(data) // 2
        library.write_bytes(data[:middle] + os.urandom(4096) + data[middle + 4096 :])
    else:
        library.write_bytes(os.urandom(len(data)))
    if damage.endswith("no marker"):
        done.unlink()
    elif damage.endswith("an old marker"):  # as dcmik wrote it before the digest was
        done.write_text(done.read_text().split()[0] + "\n")


def _env(**extra: str) -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT), **extra}


def _build(module: str, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    """``python -m dcmik_cli.MODULE`` (make setup's build) as its own process: a crash fails the test."""
    return subprocess.run(
        [sys.executable, "-m", f"dcmik_cli.kernels.{module}"], capture_output=True, text=True, timeout=900, env=env
    )


def _extension(which: str) -> Path:
    module = fastcell if which == "fastcell" else fastkin
    if module.ops() is None:
        pytest.skip(f"the compiled kernels did not build: {module.build_error()}")
    return Path(module._state["library"])


@pytest.fixture(scope="module")
def private_extensions(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A private ``TORCH_EXTENSIONS_DIR`` holding this machine's builds of both extensions, built there once
    (a copied folder's ninja log names other paths, so its first rebuild compiles; later ones relink)."""
    root = tmp_path_factory.mktemp("extensions")
    for which in ("fastcell", "fastkin"):
        built = _extension(which)
        shutil.copytree(built.parent, root / built.parent.name, ignore=shutil.ignore_patterns("*.lock", "lock"))
        (root / built.parent.name / kernelcache.MARKER).unlink(missing_ok=True)  # built again here, once
        run = _build(which, _env(TORCH_EXTENSIONS_DIR=str(root)))
        assert run.returncode == 0 and "built" in run.stdout, run.stdout + run.stderr[-2000:]
    return root


@pytest.mark.parametrize("damage", DAMAGES)
@pytest.mark.parametrize("which", ["fastcell", "fastkin"])
def test_a_damaged_torch_extension_is_rebuilt_not_opened(private_extensions: Path, which: str, damage: str) -> None:
    built = _extension(which)
    folder = private_extensions / built.parent.name
    library, done = folder / built.name, folder / kernelcache.MARKER
    assert done.read_text().split() == [built.stem, _sha(library)]  # as a build writes it
    _damage(library, done, damage)
    run = _build(which, _env(TORCH_EXTENSIONS_DIR=str(private_extensions)))
    assert run.returncode == 0, (run.returncode, run.stderr[-2000:])
    assert f"dcmik {which}: built" in run.stdout, run.stdout + run.stderr[-2000:]
    assert done.read_text().split() == [built.stem, _sha(library)]
    assert _opens(library)


def _opens(library: Path) -> bool:
    """Whether ``library`` loads and its ops run (a child process: a crash fails the test, not pytest)."""
    code = "import sys, torch; torch.ops.load_library(sys.argv[1]); print('opened')"
    run = subprocess.run([sys.executable, "-c", code, str(library)], capture_output=True, text=True, timeout=600)
    return run.returncode == 0 and run.stdout.strip() == "opened"


def test_the_marker_is_trusted_only_with_the_librarys_digest(tmp_path: Path) -> None:
    library, done = tmp_path / "lib.so", tmp_path / kernelcache.MARKER
    library.write_bytes(b"\x7fELF" + os.urandom(1000))
    assert not kernelcache.trusted(library, done)  # no marker
    done.write_text("lib\n")  # an older dcmik's: no digest
    assert not kernelcache.trusted(library, done)
    kernelcache.write_marker(done, "lib", library)
    assert kernelcache.trusted(library, done) and done.read_text().split() == ["lib", _sha(library)]
    library.write_bytes(library.read_bytes()[:-1] + b"x")  # one byte
    assert not kernelcache.trusted(library, done)
    library.unlink()
    assert not kernelcache.trusted(library, done)


@pytest.mark.parametrize("command", ["solve", "train"])
def test_a_command_on_damaged_libraries_rebuilds_them_and_runs(
    private_extensions: Path, tmp_path: Path, command: str
) -> None:
    """The reported case end to end: ``train`` on a truncated fastcell extension (its steps), an exact
    ``solve`` on a plain library whose code is overwritten under an old marker and a truncated fastkin
    extension; each exits 0, its libraries rebuilt."""
    if fastkin.plain_library() is None:
        pytest.skip(f"the plain library did not build: {fastkin.plain_error()}")
    plain = fastkin.plain_folder()
    plain_copy = tmp_path / "cache" / plain.name
    shutil.copytree(plain, plain_copy, ignore=shutil.ignore_patterns("*.lock", "*.partial"))
    env = _env(TORCH_EXTENSIONS_DIR=str(private_extensions), DCMIK_CACHE_DIR=str(tmp_path / "cache"))
    py = [sys.executable, "-m", "dcmik_cli"]
    if command == "solve":
        damaged = [plain_copy / "libdcmik_fastkin.so", private_extensions / _extension("fastkin").parent.name]
        _damage(damaged[0], plain_copy / kernelcache.MARKER, "garbage in its middle, an old marker")
        args = ["solve", "--urdf", "franka_panda/panda.urdf", "--ee-link", "panda_hand", "--method", "exact"]
        args += ["--pose", "0.5,0.1,0.4", "--out", str(tmp_path / "s.json")]
    else:
        damaged = [private_extensions / _extension("fastcell").parent.name]
        data = tmp_path / "d.parquet"
        gen = subprocess.run(
            [*py, "gen-data", "--chain", "2", "--samples", "300", "--out", str(data)],
            env=env,
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert gen.returncode == 0, gen.stderr[-2000:]
        args = [
            "train",
            "--data",
            str(data),
            "--epochs",
            "1",
            "--blocks",
            "4",
            "--cells",
            "2",
            "--out",
            str(tmp_path / "m.pt"),
        ]
    for folder in damaged[1:] if command == "solve" else damaged:
        (library,) = folder.glob("*.so")
        _damage(library, folder / kernelcache.MARKER, "truncated")
    run = subprocess.run([*py, *args], capture_output=True, text=True, timeout=900, env=env)
    assert run.returncode == 0, (run.returncode, run.stderr[-2000:])
    if command == "solve":  # the plain library is the exact solve's; the extension is made setup's
        (library,) = plain_copy.glob("*.so")
        assert (plain_copy / kernelcache.MARKER).read_text().split()[1] == _sha(library)
        run = _build("fastkin", env)
        assert run.returncode == 0 and "unavailable" not in run.stdout, run.stdout + run.stderr[-2000:]
    for folder in damaged[1:] if command == "solve" else damaged:
        (library,) = folder.glob("*.so")
        assert (folder / kernelcache.MARKER).read_text().split()[1] == _sha(library), folder
