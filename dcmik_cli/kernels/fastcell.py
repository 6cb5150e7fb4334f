"""The gated cells' step kernels, compiled once per machine (``fastcell.cpp``), or ``None``.

:mod:`dcmik_cli.learning.recurrent.fused` runs its step loop through :func:`ops` where it can and through its own
pure-torch steps otherwise: the same equations and buffers, the same results to rounding (tested).
The kernels replace the ~15 torch operators of a layer's step, each dispatched from Python and
each one more pass over memory, by a few loops; a training step or a solver iteration then costs
about half (``reports/bench``).

They are built with PyTorch's own extension builder on first use and cached by it (under
``TORCH_EXTENSIONS_DIR``, default ``~/.cache/torch_extensions``; ``make setup`` builds them, so no
timed run pays for it). That needs a C++ compiler and ``ninja`` (a dependency of dcmik): nothing is
downloaded. Without a compiler, on CUDA tensors, under ``torch.func`` transforms, or with ``DCMIK_FASTCELL=0`` in the
environment, dcmik runs the pure-torch steps.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import platform
import shutil
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from dcmik_cli.lazytorch import torch

SOURCE = Path(__file__).with_name("fastcell.cpp")
KERNELS = SOURCE.with_name("gated_kernels.h")  # what it includes from beside it (fastkin.cpp too)
_state: dict[str, Any] = {}


def cpu_flags() -> list[str]:
    """Vector instructions the compiler may use: the ones this machine's CPU reports (the build is
    cached per machine, under a name that includes the flags)."""
    if platform.machine() not in ("x86_64", "AMD64"):
        return []
    try:
        info = Path("/proc/cpuinfo").read_text(errors="replace")
    except OSError:
        return []
    flags = set(next((line.split(":", 1)[1].split() for line in info.splitlines() if line.startswith("flags")), []))
    return ["-mavx2", "-mfma"] if {"avx2", "fma"} <= flags else []


@contextlib.contextmanager
def _ninja_on_path() -> Iterator[None]:
    """torch's builder runs ``ninja`` from ``PATH``; the one pip installed with dcmik (the ``ninja``
    dependency) sits beside this interpreter, which need not be on ``PATH`` (``.venv/bin/python``)."""
    old = os.environ.get("PATH", "")
    here = str(Path(sys.executable).parent)
    if shutil.which("ninja") is None and (Path(here) / "ninja").exists():
        os.environ["PATH"] = here + os.pathsep + old
    try:
        yield
    finally:
        os.environ["PATH"] = old


@contextlib.contextmanager
def build_lock(folder: Path) -> Iterator[None]:
    """One dcmik process builds at a time, under a lock the kernel drops when its holder dies.

    torch's builder has its own lock, a file it deletes when done: a build killed midway (Ctrl-C, a
    time limit) leaves that file behind, and every later build waits for it forever. Whoever holds
    this lock knows any such file to be stale and removes it. :mod:`dcmik_cli.kernels.fastkin`'s plain library
    is built under it too."""
    import fcntl  # POSIX: elsewhere the ImportError leaves the pure-torch steps

    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "dcmik.lock", "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            (folder / "lock").unlink(missing_ok=True)
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def build_folder(name: str) -> Path:
    """Where ``torch.utils.cpp_extension`` builds extension ``name`` (its ``_get_build_directory``),
    worked out without importing it: it imports setuptools, a third of a second of every start-up that
    only loads a library built before. tests/test_startup.py holds the two equal; a wrong answer would
    cost only that import (:func:`load_extension` asks torch where this folder holds no finished build)."""
    root = os.environ.get("TORCH_EXTENSIONS_DIR")
    if root is None:
        import torch._appdirs

        hip, cuda = torch.version.hip, torch.version.cuda
        accelerator = f"rocm{hip.replace('.', '')}" if hip else f"cu{cuda.replace('.', '')}" if cuda else "cpu"
        python = f"py{sys.version_info.major}{sys.version_info.minor}{getattr(sys, 'abiflags', '')}"
        cache = os.path.realpath(torch._appdirs.user_cache_dir(appname="torch_extensions"))
        root = os.path.join(cache, f"{python}_{accelerator}")
    return Path(root) / name


def load_extension(prefix: str, source: Path, flags: list[str], includes: tuple[Path, ...] = ()) -> Path:
    """Build (once per machine, sources and flags) and load the torch extension ``source``, which may
    ``#include`` the files ``includes`` beside it; raises where it cannot (no compiler, a failed build).
    Shared by :mod:`dcmik_cli.kernels.fastkin`. Returns the library.

    A library is opened only where its bytes are the ones its build recorded
    (:func:`dcmik_cli.kernels.cache.trusted`): a truncated or otherwise damaged one is relinked (from its
    object files), and built from its sources where that fails, never opened (it would kill the process)."""
    from dcmik_cli.kernels import cache as kernelcache

    text = source.read_bytes() + b"".join(p.read_bytes() for p in includes)
    tag = hashlib.sha256(text + " ".join(flags).encode()).hexdigest()[:12]
    name = f"{prefix}_{tag}"
    folder = build_folder(name)
    library, done = folder / f"{name}.so", folder / kernelcache.MARKER
    if kernelcache.trusted(library, done):  # built before: no need to ask torch's builder (setuptools)
        torch.ops.load_library(str(library))
        return library
    from torch.utils.cpp_extension import _get_build_directory, load

    folder = Path(_get_build_directory(name, False))
    library, done = folder / f"{name}.so", folder / kernelcache.MARKER

    def build() -> None:
        load(
            name=name,
            sources=[str(source)],
            extra_cflags=flags,
            build_directory=str(folder),
            is_python_module=False,
            verbose=False,
        )

    # the marker only once a build has loaded, so a library that a killed link left half-written is never
    # taken for a good one; torch's loader is not asked to load a library built before (it would run ninja
    # in the shared folder again, in every process, several at once under torchrun)
    with _ninja_on_path(), build_lock(folder):
        if kernelcache.trusted(library, done):  # built before, or by another process meanwhile
            torch.ops.load_library(str(library))
            return library
        kernelcache.clear(folder, ("*.so",))  # damaged or unrecorded: ninja relinks it from the objects
        try:
            build()
        except Exception:  # the objects damaged too: from the sources
            kernelcache.clear(folder, ("*.so", "*.o", ".ninja_deps", ".ninja_log"))
            build()
        kernelcache.write_marker(done, name, library)
    return library


def enabled() -> bool:
    """Whether the environment allows the compiled kernels (``DCMIK_FASTCELL=0`` turns them off)."""
    return os.environ.get("DCMIK_FASTCELL", "1") != "0"


def ops() -> Any | None:
    """``torch.ops.dcmik_fastcell`` (``step_forward``, ``step_backward``), built on first use, or
    ``None`` where they cannot be had (:func:`build_error` says why). Tried once per process."""
    if not enabled():
        return None
    if "ops" not in _state:
        _state["ops"] = None
        try:
            # no fused multiply-add contraction: the vector loop body and its scalar tail must round alike,
            # so a row gets the same bits whatever its position in the batch (tested)
            _state["library"] = load_extension(
                "dcmik_fastcell", SOURCE, ["-O3", "-ffp-contract=off", *cpu_flags()], (KERNELS,)
            )
            _state["ops"] = torch.ops.dcmik_fastcell
        except Exception as exc:  # no compiler, no headers, a failed build: the pure-torch steps remain
            _state["error"] = f"{type(exc).__name__}: {str(exc).strip().splitlines()[-1] if str(exc).strip() else ''}"
    return _state["ops"]


def build_error() -> str | None:
    """Why :func:`ops` is ``None`` after it was tried (``None`` if it built or was not tried)."""
    return _state.get("error")


if __name__ == "__main__":  # `python -m dcmik_cli.kernels.fastcell`: build now (make setup), say what happened
    print("dcmik fastcell:", "built" if ops() is not None else f"unavailable ({build_error() or 'DCMIK_FASTCELL=0'})")
