"""Atomic file output: write beside the target, then rename, so no reader ever sees half a file.

Contract:

- :func:`check_output` is what a command calls up front, before any work, for each file it will write:
  it refuses (:class:`DcmikError`) an existing output that is not a regular file (a directory, a
  character device such as ``/dev/null``, a FIFO, a socket; a symlink counts as what it points to),
  an output that is the same file as one of the command's inputs (same inode, or the same resolved
  path when the output does not exist yet), and an output that cannot be created (its folder is a file,
  not writable, on a read-only file system, or the name is longer than the file system allows).
- :func:`atomic_path` repeats the cheap part of those checks, then yields a temporary path in the
  target's folder and renames it onto the target only if the block succeeds; on any exception,
  ``KeyboardInterrupt`` included, the temporary file is removed. Its name (``.<head>~<6 random>.tmp``)
  is never longer than ``max(len(name), 16)`` bytes, so every name the file system accepts works.
- :func:`interrupts_raise` makes SIGTERM (and SIGINT, should it be ignored or replaced) raise
  :class:`Interrupted`, a ``KeyboardInterrupt``, so the same clean-up runs for a ``timeout`` or a CI
  cancel as for Ctrl-C.
"""

from __future__ import annotations

import contextlib
import errno
import os
import secrets
import signal
import stat
import string
import threading
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path

from dcmik_cli.errors import DcmikError

PathLike = str | os.PathLike[str]
Inputs = Mapping[str, PathLike | None] | Iterable[PathLike | tuple[str, PathLike | None] | None]

_TMP_SUFFIX = ".tmp"
_RANDOM = 6  # 36**6 ≈ 2e9 names; a clash just draws again
_POSIX_NAME_MAX = 14  # the smallest NAME_MAX POSIX allows: every file system takes this many bytes
_ALPHABET = string.ascii_lowercase + string.digits


def _kind(mode: int) -> str | None:
    """What a non-regular file is, in words (``None`` for a regular file)."""
    if stat.S_ISREG(mode):
        return None
    for test, name in (
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISFIFO, "a FIFO"),
        (stat.S_ISSOCK, "a socket"),
    ):
        if test(mode):
            return name
    return "not a regular file"


def _input_pairs(inputs: Inputs) -> list[tuple[str, Path]]:
    pairs: list[tuple[str, Path]] = []
    items = inputs.items() if isinstance(inputs, Mapping) else inputs
    for item in items:
        if item is None:
            continue
        flag, p = item if isinstance(item, tuple) else ("an input", item)
        if p is not None:
            pairs.append((flag, Path(p)))
    return pairs


def _same_file(a: Path, b: Path) -> bool:
    try:
        if os.path.samefile(a, b):
            return True
    except OSError:  # one of them does not exist (yet)
        pass
    return Path(os.path.realpath(a)) == Path(os.path.realpath(b))


def _name_max(folder: Path) -> int:
    try:
        return int(os.pathconf(folder, "PC_NAME_MAX"))
    except (OSError, ValueError):
        return 255


def _existing_ancestor(folder: Path) -> Path:
    cur = folder
    while not cur.exists() and cur != cur.parent:
        cur = cur.parent
    return cur


def check_output(path: PathLike, flag: str = "--out", inputs: Inputs = ()) -> Path:
    """Refuse an output path that would destroy something or could not be written; returns it as a Path.

    ``inputs`` are the files the command reads: a mapping ``{flag: path}`` or an iterable of paths or
    ``(flag, path)`` pairs (``None`` entries are skipped). Nothing is created, not even the folder.
    """
    target = Path(path)
    if not target.name or target.name in (".", ".."):
        raise DcmikError(f"{flag} {path}: give a file name")
    try:
        st = os.stat(target)
    except (FileNotFoundError, NotADirectoryError):  # a file as a folder: refused below, by name
        st = None
    except OSError as exc:  # a file used as a folder (ENOTDIR), a loop of links, no permission...
        if exc.errno == errno.ENAMETOOLONG:
            raise DcmikError(
                f"cannot write {flag} {path}: the file name is longer than the file system allows"
            ) from None
        raise DcmikError(f"cannot write {flag} {path}: {exc.strerror or exc}") from None
    if st is not None:
        kind = _kind(st.st_mode)
        if kind is not None:
            hint = "; give a file name" if kind == "a directory" else "; dcmik writes regular files only"
            raise DcmikError(f"{flag} {path} is {kind}{hint}")
    for in_flag, in_path in _input_pairs(inputs):
        if _same_file(target, in_path):
            raise DcmikError(f"{flag} {path} is the same file as {in_flag} {in_path}; writing it would destroy it")
    folder = target.parent if str(target.parent) else Path(".")
    base = _existing_ancestor(folder)
    if not base.is_dir():
        raise DcmikError(f"cannot write {flag} {path}: {base} is not a folder")
    if len(os.fsencode(target.name)) > _name_max(base):
        raise DcmikError(f"cannot write {flag} {path}: the file name is longer than the file system allows")
    if not os.access(base, os.W_OK | os.X_OK):  # also false on a read-only file system, even for root
        reason = "read-only file system" if _read_only(base) else "permission denied"
        raise DcmikError(f"cannot write {flag} {path}: {reason} ({base})")
    return target


def _read_only(folder: Path) -> bool:
    try:
        return bool(os.statvfs(folder).f_flag & os.ST_RDONLY)
    except OSError:
        return False


def _temporary_name(name: str) -> tuple[str, int]:
    """``(prefix, budget)``: ``.<head>~`` where ``<head>`` is as much of ``name`` as fits so that the
    whole temporary name is at most ``max(len(name), 16)`` bytes (UTF-8 boundaries respected)."""
    budget = max(len(name.encode()), _POSIX_NAME_MAX + 2)
    room = budget - (2 + _RANDOM + len(_TMP_SUFFIX))  # "." + "~" + random + ".tmp"
    head = name.encode()[: max(room, 0)].decode("utf-8", errors="ignore")
    return f".{head}~", budget


def _create_temporary(folder: Path, name: str) -> Path:
    prefix, _ = _temporary_name(name)
    for _ in range(100):
        tmp = folder / f"{prefix}{''.join(secrets.choice(_ALPHABET) for _ in range(_RANDOM))}{_TMP_SUFFIX}"
        try:
            # O_EXCL: never open someone else's file; mode 0o666 minus the umask, like any new file.
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o666)
        except FileExistsError:
            continue
        os.close(fd)
        return tmp
    raise FileExistsError(errno.EEXIST, "no free temporary name", str(folder))


@contextlib.contextmanager
def atomic_path(path: PathLike, flag: str = "output", inputs: Inputs = ()) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; rename it onto ``path`` only if the block succeeds.

    Refuses (before creating anything) what :func:`check_output` refuses about the target itself and
    ``inputs``; the temporary file is removed on any exception, Ctrl-C and SIGTERM included.
    """
    target = check_output(path, flag, inputs)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = _create_temporary(target.parent, target.name)
    try:
        yield tmp
        # Checked again at the rename: a FIFO or device put in the way meanwhile is not swapped out.
        with contextlib.suppress(FileNotFoundError):
            kind = _kind(os.stat(target).st_mode)
            if kind is not None:
                raise DcmikError(f"{flag} {path} is {kind}; dcmik writes regular files only")
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


class Interrupted(KeyboardInterrupt):
    """A SIGTERM (or SIGINT) delivered to the CLI; ``signum`` says which."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


@contextlib.contextmanager
def interrupts_raise(signals: Iterable[int] = (signal.SIGTERM,)) -> Iterator[list[int]]:
    """Within the block, the given signals raise :class:`Interrupted`; yields the list of signals
    received (so a caller can tell SIGTERM from Ctrl-C). Outside the main thread it does nothing.

    A signal whose disposition is "ignore" (a job started with ``nohup`` or ``&``) stays ignored.
    """
    received: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield received
        return

    def handler(signum: int, frame: object) -> None:
        received.append(signum)
        raise Interrupted(signum)

    saved: dict[int, object] = {}
    for sig in signals:
        previous = signal.getsignal(sig)
        if previous is signal.SIG_IGN:
            continue
        saved[sig] = previous
        signal.signal(sig, handler)
    try:
        yield received
    finally:
        for sig, previous in saved.items():
            signal.signal(sig, previous)  # type: ignore[arg-type]
