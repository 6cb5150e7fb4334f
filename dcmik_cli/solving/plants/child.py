"""A ``FILE.py:FUNCTION`` plant in a process of its own, so that user code cannot end or hang dcmik.

In dcmik's own process, user code that calls ``os._exit(0)`` ended dcmik with exit status 0, no output
and no message; one that segfaults (a C extension) ended it with 139; one that never returns (a tracker
that stopped answering) hung it forever. :class:`PlantProcess` starts one child Python per plant, which
imports ``FILE.py`` (its folder first on ``sys.path``, as for a script run as ``python FILE.py``, so a
module beside it imports) and answers each batch of joint rows, for as long as the plant is open. The
parent waits at most ``timeout`` seconds for each answer (``--plant-timeout``) and the import: a child that
dies, or does not answer in time, is one :class:`~dcmik_cli.errors.DcmikError` line naming ``--plant``
(the child killed, nothing written), never a crash of dcmik or a hang.

The child keeps the in-process rules (:func:`user_code`, listed in :mod:`dcmik_cli.solving.plants.function`):
anything user code raises (``SystemExit`` too) is one line; its answer is converted to float64 numbers there
(``__array__`` is user code); ``os.chdir``, closed streams and threads stay in the child. Ctrl-C and SIGTERM
are the parent's to handle: the child ignores SIGINT, and dies with its parent (``PR_SET_PDEATHSIG`` on Linux,
else at the end of its request pipe).

Protocol, :mod:`multiprocessing.connection` messages on two pipes: the parent sends each batch as
``.npy`` bytes (float64, no pickles); the child answers ``b"R"`` (imported) once, then per batch
``b"A" + .npy`` (its float64 answer, any shape: the parent checks it) or ``b"E" + text`` (the error line).
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import io
import os
import re
import signal
import subprocess
import sys
import weakref
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from dcmik_cli.errors import DcmikError, ref
from dcmik_cli.io import Interrupted, note_user_code
from dcmik_cli.solving.plants.base import DEFAULT_TIMEOUT_S, as_numbers


def _npy(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, np.ascontiguousarray(array), allow_pickle=False)
    return buffer.getvalue()


def _array(data: bytes) -> np.ndarray:
    return np.load(io.BytesIO(data), allow_pickle=False)


def _signal_name(code: int) -> str:
    with contextlib.suppress(ValueError):
        return f"was killed by {signal.Signals(-code).name}"
    return f"was killed by signal {-code}"


class PlantProcess:
    """The child process of one ``FILE.py:FUNCTION`` plant (see the module docstring)."""

    def __init__(self, path: Path, function: str, spec: str, timeout: float) -> None:
        from multiprocessing.connection import Connection

        self.spec, self.timeout, self.broken = spec, float(timeout), ""
        requests_r, requests_w = os.pipe()
        answers_r, answers_w = os.pipe()
        root = str(Path(__file__).resolve().parents[2])  # the dcmik_cli this process runs
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)}
        code = "from dcmik_cli.solving.plants.child import serve; serve()"
        args = [sys.executable, "-c", code, str(requests_r), str(answers_w), str(path.resolve()), function, spec]
        try:
            self.process = subprocess.Popen(
                args, pass_fds=(requests_r, answers_w), stdin=subprocess.DEVNULL, env=env, close_fds=True
            )
        except OSError as exc:  # no process to run it in (out of processes, say)
            for fd in (requests_w, answers_r):
                os.close(fd)
            raise DcmikError(f"{ref('plant')} {spec}: cannot start its process ({exc.strerror or exc})") from None
        finally:
            os.close(requests_r)
            os.close(answers_w)
        self.requests, self.answers = Connection(requests_w, readable=False), Connection(answers_r, writable=False)
        # ended when closed, when the plant is dropped unclosed (the API), or at this interpreter's exit
        self._end = weakref.finalize(self, _end_child, self.process, self.requests, self.answers)
        self._answer(f"importing {path}")

    def _fail(self, message: str) -> DcmikError:
        self.broken = message
        self.close()
        return DcmikError(message)

    def _answer(self, doing: str) -> bytes:
        """The child's next message, or the error of a child that died, hung or said why."""
        try:
            ready = self.answers.poll(self.timeout)
        except (OSError, EOFError):
            ready = True
        if not ready:
            raise self._fail(
                f"{ref('plant')} {self.spec} did not answer within {self.timeout:g} s ({doing}; "
                f"{ref('plant_timeout')} sets how long a plant may take)"
            )
        try:
            message = self.answers.recv_bytes()
        except (OSError, EOFError):
            try:
                code = self.process.wait(timeout=5)
            except subprocess.TimeoutExpired:
                code = None
            how = "ended" if code is None else f"exited with status {code}" if code >= 0 else _signal_name(code)
            raise self._fail(
                f"{ref('plant')} {self.spec}: its process {how} while {doing}, instead of returning"
            ) from None
        if message[:1] == b"E":
            raise self._fail(message[1:].decode("utf-8", "replace"))
        return message

    def measure(self, q: np.ndarray) -> np.ndarray:
        """The child's float64 answer to the joint rows ``q``."""
        if self.broken:
            raise DcmikError(self.broken)
        with contextlib.suppress(OSError):  # the child is gone: _answer says how
            self.requests.send_bytes(_npy(q))
        message = self._answer(f"measuring {len(q)} joint rows")
        if message[:1] != b"A":
            raise self._fail(f"{ref('plant')} {self.spec}: its process answered out of turn")
        return _array(message[1:])

    def close(self) -> None:
        """End the child (it may be hung in user code: killed, not asked)."""
        self._end()


def _end_child(process: subprocess.Popen[bytes], *connections: Any) -> None:
    for connection in connections:
        with contextlib.suppress(OSError):
            connection.close()
    if process.poll() is None:
        process.kill()
    with contextlib.suppress(subprocess.TimeoutExpired):
        process.wait(timeout=10)


# --- in the child: user code under the in-process rules -------------------------------------------
_PRINTABLE = re.compile(r"[^\x20-\x7e\u00a0-\uffff]")


def _safe(text_of: Any, limit: int = 200) -> str:
    """``text_of()`` as one printable line, or a note where user code's ``__str__``/``__repr__`` fails."""
    try:
        text = str(text_of())
    except BaseException:
        return "(its message cannot be printed)"
    lines = text.strip().splitlines()
    return _PRINTABLE.sub("?", lines[0])[:limit] if lines else ""


def _first_line(exc: BaseException) -> str:
    """What user code did, in words, e.g. ``ValueError: bad q`` or ``called sys.exit(2)``."""
    name = _safe(lambda: type(exc).__name__)
    if isinstance(exc, SystemExit):
        code = _safe(lambda: repr(exc.code))
        return f"SystemExit: the code called sys.exit({'' if exc.code is None else code}) instead of returning"
    if isinstance(exc, KeyboardInterrupt):
        return f"{name} (raised by the code, not by Ctrl-C)"
    text = _safe(lambda: exc)
    return f"{name}: {text}" if text else name


def _user_interrupt(exc: BaseException) -> bool:
    """Whether a ``KeyboardInterrupt`` came from user code rather than from a signal: under the CLI a
    real SIGINT/SIGTERM raises :class:`~dcmik_cli.io.Interrupted`; elsewhere (the API) one cannot tell."""
    if isinstance(exc, Interrupted):
        return False
    return signal.getsignal(signal.SIGINT) is not signal.default_int_handler


@contextlib.contextmanager
def user_code(what: str) -> Iterator[None]:
    """Run user code: whatever it raises is one :class:`DcmikError` (``what`` raised ...), and the
    working folder and standard streams are as before afterwards (see the module docstring)."""
    note_user_code()
    cwd = os.getcwd()
    streams = (sys.stdout, sys.stderr)
    argv = list(sys.argv)
    try:
        yield
    except DcmikError:
        raise
    except KeyboardInterrupt as exc:
        if not _user_interrupt(exc):
            raise
        raise DcmikError(f"{what} raised {_first_line(exc)}") from None
    except BaseException as exc:
        raise DcmikError(f"{what} raised {_first_line(exc)}") from None
    finally:
        with contextlib.suppress(OSError):
            if os.getcwd() != cwd:
                os.chdir(cwd)
        sys.argv[:] = argv
        sys.stdout, sys.stderr = (_usable(s, fd) for s, fd in zip(streams, (1, 2), strict=True))


def _usable(stream: Any, fd: int) -> Any:
    """``stream`` if it is still open, else a new text stream on the same file descriptor."""
    if stream is not None and not getattr(stream, "closed", True):
        return stream
    return open(fd, "w", encoding="utf-8", errors="backslashreplace", buffering=1, closefd=False)


def import_function(path: Path, function: str, spec: str) -> Any:
    """Import ``path`` under a private module name and return its callable ``function`` (user code: run
    in :func:`user_code`; in the plant's own process, :mod:`dcmik_cli.solving.plants.child`)."""
    name = "dcmik_plant_" + hashlib.sha1(str(path.resolve()).encode()).hexdigest()[:12]
    module_spec = importlib.util.spec_from_file_location(name, path)
    if module_spec is None or module_spec.loader is None:
        raise DcmikError(f"{ref('plant')} {spec}: cannot import {path}")
    module = importlib.util.module_from_spec(module_spec)
    with user_code(f"{ref('plant')} {spec}: importing {path}"):
        module_spec.loader.exec_module(module)
        fn = getattr(module, function, None)
        if fn is None or not callable(fn):
            raise DcmikError(f"{ref('plant')} {spec}: {path} has no function {function!r}")
    return fn


def measure_with(fn: Any, q: np.ndarray, spec: str) -> np.ndarray:
    """``fn(q)`` as float64 numbers (user code: the call and the conversion, ``__array__`` included)."""
    with user_code(f"plant {spec}"):
        return as_numbers(fn(q), f"plant {spec}")


def _die_with_parent() -> None:
    with contextlib.suppress(Exception):
        import ctypes

        ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


def serve() -> None:
    """The child's main: import the plant, then answer batches until the request pipe ends."""
    from multiprocessing.connection import Connection

    requests_fd, answers_fd, path, function, spec = sys.argv[1:6]
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's: it closes this process
    _die_with_parent()
    requests, answers = Connection(int(requests_fd), writable=False), Connection(int(answers_fd), readable=False)
    sys.argv = [path]
    if sys.path and sys.path[0] == "":  # `-c`'s working folder: not a script's
        del sys.path[0]
    sys.path.insert(0, str(Path(path).parent))  # as `python FILE.py` would: modules beside the plant import
    code = 0
    try:
        try:
            fn = import_function(Path(path), function, spec)
        except DcmikError as exc:
            answers.send_bytes(b"E" + exc.template.encode("utf-8", "replace"))
            return
        answers.send_bytes(b"R")
        while True:
            try:
                q = _array(requests.recv_bytes())
            except (EOFError, OSError):
                return
            try:
                answer = b"A" + _npy(measure_with(fn, q, spec))
            except DcmikError as exc:
                answer = b"E" + exc.template.encode("utf-8", "replace")
            answers.send_bytes(answer)
    except (OSError, EOFError):  # the parent went away
        code = 1
    finally:
        with contextlib.suppress(Exception):
            sys.stdout.flush()
        os._exit(code)  # the plant's threads and atexit hooks do not keep this process


def open_child(path: Path, function: str, spec: str, timeout: float | None) -> Any:
    """A started :class:`PlantProcess` (its plant imported), ``timeout`` seconds per answer (default 60)."""
    return PlantProcess(path, function, spec, DEFAULT_TIMEOUT_S if timeout is None else timeout)
