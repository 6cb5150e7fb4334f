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
- :func:`command_files` is how a command declares, once, which of its parameters are files it reads
  and which it writes (files, or folders it writes files into). Before the command's body runs, every
  output is checked (:func:`check_output`) against every input and every other output, so no writer
  of any command can destroy an input; while it runs, :func:`atomic_path` checks each write against
  the same inputs again, refuses (a :class:`RuntimeError`: a dcmik bug) a path that no declared output
  names, and resolves relative paths against the folder the command started in, whatever user code
  (a plant) did to the working directory meanwhile.
- :func:`interrupts_raise` makes SIGTERM (and SIGINT, should it be ignored or replaced) raise
  :class:`Interrupted`, a ``KeyboardInterrupt``, so the same clean-up runs for a ``timeout`` or a CI
  cancel as for Ctrl-C.
"""

from __future__ import annotations

import contextlib
import contextvars
import errno
import functools
import inspect
import os
import secrets
import signal
import stat
import string
import sys
import threading
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from dcmik_cli.errors import DcmikError, ref

OUT = ref("out")  # the output a command writes (its --out flag)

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


def check_output(path: PathLike, flag: str = OUT, inputs: Inputs = ()) -> Path:
    """Refuse an output path that would destroy something or could not be written; returns it as a Path.

    ``inputs`` are the files the command reads: a mapping ``{flag: path}`` or an iterable of paths or
    ``(flag, path)`` pairs (``None`` entries are skipped); inside a command declared with
    :func:`command_files` its inputs are added. Nothing is created, not even the folder.
    """
    target = _anchored(Path(path))
    inputs = [*_input_pairs(inputs), *_active_inputs()]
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
    _check_declared(target, flag)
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


# --- the files of a command ----------------------------------------------------------------------
F = TypeVar("F", bound=Callable[..., Any])
Expand = Callable[[Any], Iterable[PathLike]]
# a parameter name (its flag: --name-with-dashes), (name, flag), or for an output that writes companion
# files beside the one it names (a solution JSON's NAME.meta.json), (name, flag, every file it writes)
Param = str | tuple[str, str] | tuple[str, str, Expand]


@dataclass(frozen=True)
class CommandFiles:
    """What a command reads and writes, as ``(parameter name, flag)`` pairs (see :func:`command_files`);
    ``expand`` maps an output parameter to the function giving every file it writes."""

    inputs: tuple[tuple[str, str], ...]
    outputs: tuple[tuple[str, str], ...]
    folders: tuple[tuple[str, str], ...]
    expand: tuple[tuple[str, Expand], ...] = ()

    @property
    def parameters(self) -> set[str]:
        return {name for name, _ in (*self.inputs, *self.outputs, *self.folders)}

    def companions(self, name: str, value: Any) -> list[Path]:
        """The files output parameter ``name`` writes for ``value`` besides ``value`` itself."""
        how = dict(self.expand).get(name)
        return [Path(v) for v in how(value) if Path(v) != Path(value)] if how is not None else []


@dataclass(frozen=True)
class _Run:
    cwd: Path
    inputs: tuple[tuple[str, Path], ...]
    outputs: tuple[Path, ...]  # absolute, not resolved
    folders: tuple[Path, ...]


_RUN: contextvars.ContextVar[_Run | None] = contextvars.ContextVar("dcmik_command_files", default=None)


def _pairs(params: Sequence[Param]) -> tuple[tuple[str, str], ...]:
    return tuple((p, "--" + p.replace("_", "-")) if isinstance(p, str) else (p[0], p[1]) for p in params)


def _expansions(params: Sequence[Param]) -> tuple[tuple[str, Expand], ...]:
    return tuple((p[0], p[2]) for p in params if not isinstance(p, str) and len(p) == 3)


def _values(value: Any) -> list[Any]:
    if value is None:
        return []
    if isinstance(value, (list, tuple)):
        return [v for v in value if v is not None]
    return [value]


def _spec_paths(value: Any) -> list[Path]:
    """The file paths a value may name: itself, and for ``FILE.py:FUNCTION`` (a plant) also ``FILE.py``."""
    text = os.fspath(value)
    paths = [Path(text)]
    head, sep, tail = text.rpartition(":")
    if sep and head and tail.isidentifier():
        paths.append(Path(head))
    return paths


def _absolute(path: Path, cwd: Path) -> Path:
    return Path(os.path.normpath(cwd / path))


def _anchored(path: Path) -> Path:
    """A relative path taken from the folder the running command started in (user code may chdir)."""
    run = _RUN.get()
    if run is None or path.is_absolute():
        return path
    with contextlib.suppress(OSError):
        if Path.cwd() == run.cwd:
            return path
    return run.cwd / path


def _active_inputs() -> list[tuple[str, Path]]:
    run = _RUN.get()
    return list(run.inputs) if run is not None else []


def _check_declared(target: Path, flag: str) -> None:
    run = _RUN.get()
    if run is None:
        return
    path = _absolute(target, run.cwd)
    if path in run.outputs or any(path.is_relative_to(folder) for folder in run.folders):
        return
    raise RuntimeError(
        f"dcmik bug: {flag} {target} is written by a command that does not declare it (dcmik_cli.io.command_files)"
    )


def _check_input(value: Any, flag: str) -> None:
    """Refuse an input path the file system cannot even look up (a name over ``NAME_MAX`` bytes, a
    folder without permission); a missing file is left to the command, which says what it wanted."""
    problems: list[OSError] = []
    for path in _spec_paths(value):
        try:
            kind = _kind(os.stat(path).st_mode)
            if kind is not None:  # a FIFO would block the reader; a directory is no file
                raise DcmikError(f"{flag} {value} is {kind}; dcmik reads regular files")
            return
        except (FileNotFoundError, NotADirectoryError):
            continue
        except OSError as exc:
            problems.append(exc)
        except ValueError:  # an embedded NUL byte
            raise DcmikError(f"{flag} {value!r} is not a file name") from None
    if problems:
        exc = problems[-1]
        if exc.errno == errno.ENAMETOOLONG:
            raise DcmikError(f"{flag} {value}: the file name is longer than the file system allows")
        raise DcmikError(f"cannot read {flag} {value}: {exc.strerror or exc}")


def check_command_files(files: CommandFiles, values: Mapping[str, Any]) -> _Run:
    """Check every output of a command against all of its inputs and its other outputs (before any
    work); returns what :func:`atomic_path` checks while the command runs."""
    inputs: list[tuple[str, Path]] = []
    for name, flag in files.inputs:
        for value in _values(values.get(name)):
            _check_input(value, flag)
            inputs += [(flag, p) for p in _spec_paths(value)]
    cwd = Path.cwd()
    written: list[tuple[str, Path]] = []
    for name, flag in files.folders:
        for value in _values(values.get(name)):
            folder = Path(value)
            for in_flag, in_path in inputs + written:
                if _same_file(folder, in_path):
                    raise DcmikError(
                        f"{flag} {value} is the same file as {in_flag} {in_path}; writing it would destroy it"
                    )
            written.append((flag, folder))
    outputs: list[Path] = []

    def add(path: Path, flag: str) -> None:
        check_output(path, flag, [*inputs, *written])
        written.append((flag, path))
        outputs.append(_absolute(path, cwd))

    for name, flag in files.outputs:
        for value in _values(values.get(name)):
            add(Path(value), flag)  # first: finding its companions may refuse the name itself
            for path in files.companions(name, value):
                add(path, flag)
    folders = [_absolute(Path(v), cwd) for name, _ in files.folders for v in _values(values.get(name))]
    absolute_inputs = tuple((flag, cwd / p) for flag, p in inputs)
    return _Run(cwd, absolute_inputs, tuple(outputs), tuple(folders))


@contextlib.contextmanager
def files_of_command(files: CommandFiles, values: Mapping[str, Any]) -> Iterator[None]:
    """Within the block, :func:`atomic_path` and :func:`check_output` know the command's files."""
    token = _RUN.set(check_command_files(files, values))
    try:
        yield
    finally:
        _RUN.reset(token)


def command_files(inputs: Sequence[Param] = (), outputs: Sequence[Param] = (), folders: Sequence[Param] = ()) -> Any:
    """Decorator of a command function: the parameters that are files it reads (``inputs``), files it
    writes (``outputs``) and folders it writes into (``folders``), each a parameter name (its flag is
    ``--name-with-dashes``) or ``(name, flag)``; an output that writes more than the file it names is
    ``(name, flag, function of its value giving every file written)``. A list value is several files;
    a ``FILE.py:FUNCTION`` value names ``FILE.py`` too. The checks (:func:`check_command_files`) run before the body."""
    files = CommandFiles(_pairs(inputs), _pairs(outputs), _pairs(folders), _expansions(outputs))

    def decorate(fn: F) -> F:
        signature = inspect.signature(fn)
        missing = files.parameters - set(signature.parameters)
        if missing:
            raise TypeError(f"{fn.__name__} has no parameter {sorted(missing)[0]!r}")

        @functools.wraps(fn)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            bound = signature.bind_partial(*args, **kwargs)
            with files_of_command(files, bound.arguments):
                return fn(*args, **kwargs)

        wrapper.dcmik_files = files  # type: ignore[attr-defined]
        return wrapper  # type: ignore[return-value]

    return decorate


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


# --- processes that ran user code ----------------------------------------------------------------
_USER_CODE = {"ran": False}


def note_user_code() -> None:
    """Record that this process runs user code (a ``--plant FILE.py:FUNCTION``)."""
    _USER_CODE["ran"] = True


def end_process(code: int) -> None:
    """End the process now with ``code``, streams flushed, if it ran user code (else return): a
    non-daemon thread that code started would keep the interpreter waiting forever at exit, and its
    ``atexit`` hooks could print after dcmik's last line. dcmik's own files are written and closed."""
    if not _USER_CODE["ran"]:
        return
    for stream in (sys.stdout, sys.stderr, sys.__stdout__, sys.__stderr__):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(code)
