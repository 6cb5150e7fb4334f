"""Whether a cached compiled library may be opened: its digest against the one its build wrote.

The compiled kernels (:mod:`dcmik_cli.kernels.fastcell`'s and :mod:`dcmik_cli.kernels.fastkin`'s torch extensions under
``TORCH_EXTENSIONS_DIR``, fastkin's plain library under ``DCMIK_CACHE_DIR``) are built once and opened by
every later process. Opening a damaged library is not an error that can be caught: ``dlopen`` maps the
file, and a truncated one dies of SIGBUS (exit 135), garbage in its code of SIGSEGV (139), in every run
until someone deletes the cache by hand. So a build writes a marker, ``dcmik.built``, holding
``NAME SHA256`` of the library it has just loaded, and a later process opens the library only where
:func:`trusted` says its bytes are those: otherwise it builds it again.

A marker without a digest was written by an older dcmik: its library is built again too. Opening it in
a child process first would not do: a library whose code is damaged past its loader's reach opens, and
resolves its functions, and dies only when a damaged function runs (SIGILL or SIGSEGV, in the solve).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

MARKER = "dcmik.built"


def digest(path: Path) -> str:
    """The sha256 of a file (a few hundred KB: about a millisecond)."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


def write_marker(done: Path, name: str, library: Path) -> None:
    """Record that ``library`` was built and opened: ``NAME SHA256`` in ``done``, written whole
    (a temporary file renamed over it), so that a half-written marker is never read."""
    partial = done.with_name(done.name + ".partial")
    partial.write_text(f"{name} {digest(library)}\n")
    partial.replace(done)


def trusted(library: Path, done: Path) -> bool:
    """Whether ``library`` is the one whose build wrote ``done``: the marker's digest equals the file's
    (see the module docstring). ``False`` where either file is missing or unreadable, or the marker has
    no digest (an older dcmik's)."""
    try:
        words = done.read_text(errors="replace").split()
        return len(words) == 2 and library.is_file() and words[1] == digest(library)
    except OSError:
        return False


def clear(folder: Path, patterns: tuple[str, ...]) -> None:
    """Remove the marker and the build outputs matching ``patterns`` in ``folder`` (under the build
    lock): what a rebuild must not take for finished (ninja relinks a library it finds missing)."""
    (folder / MARKER).unlink(missing_ok=True)
    for pattern in patterns:
        for path in folder.glob(pattern):
            path.unlink(missing_ok=True)
