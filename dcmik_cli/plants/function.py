"""``--plant FILE.py:FUNCTION``: the measured pose from user code (issue 11).

``FILE.py`` is imported from its path (not from ``sys.path``) under a private module name, and
``FUNCTION`` is called once per batch with a float64 numpy array ``(B, dof)`` of joint values in the
arm's joint order (a copy: the plant may write into it). It returns ``(B, 7)`` ``[x, y, z, qx, qy, qz,
qw]`` in metres or ``(B, 4, 4)`` homogeneous matrices. An import that fails, a function that raises,
returns the wrong shape or NaN is one :class:`~dcmik_cli.errors.DcmikError` line.

User code is trusted to run, not to break dcmik's promises (issue 22). The import, the call and the
conversion of the answer to numbers (``__array__`` is user code too) run in :func:`user_code`:

- anything raised — ``SystemExit`` (``sys.exit``, ``exit()``), ``KeyboardInterrupt`` raised by the code
  (a real Ctrl-C or SIGTERM still interrupts), ``GeneratorExit``, an exception whose ``__str__`` raises —
  is one ``DcmikError`` line that says what the code did;
- the working folder, ``sys.stdout``/``sys.stderr`` and ``sys.argv`` are restored afterwards (a plant
  that calls ``os.chdir`` or closes ``sys.stdout`` does not move dcmik's writes or silence its errors);
- an answer that is a torch tensor (with ``requires_grad`` too) is detached; complex values are
  refused, not cut to their real part;
- a process that ran user code ends with ``os._exit`` once its output is written and flushed
  (:func:`dcmik_cli.io.end_process`), so a non-daemon thread the code started, or its ``atexit`` hooks, cannot keep
  dcmik running or print a traceback after it is done.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import os
import re
import signal
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from dcmik_cli.errors import DcmikError, ref
from dcmik_cli.io import Interrupted, note_user_code
from dcmik_cli.plants.base import Plant, as_numbers, register_plant_kind

SPEC = re.compile(r"^(?P<file>.+\.py):(?P<function>[A-Za-z_][A-Za-z0-9_]*)$")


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


@register_plant_kind
class FunctionPlant(Plant):
    """A Python function of joint rows."""

    kind = "function"
    form, summary, rank = "FILE.py:FUNCTION", "your code", 2

    @classmethod
    def accepts(cls, spec: str) -> bool:
        return SPEC.match(spec) is not None

    def __init__(self, spec: str, arm: Any, ee_link: str | None = None) -> None:
        super().__init__(spec, arm, ee_link)
        if ee_link is not None:
            raise DcmikError(f"{ref('plant_ee_link')} applies to {ref('plant')} PATH.urdf only")
        match = SPEC.match(spec)
        assert match is not None
        path = Path(match["file"])
        if not path.is_file():
            raise DcmikError(f"{ref('plant')} {spec}: file not found: {path}")
        name = "dcmik_plant_" + hashlib.sha1(str(path.resolve()).encode()).hexdigest()[:12]
        module_spec = importlib.util.spec_from_file_location(name, path)
        if module_spec is None or module_spec.loader is None:
            raise DcmikError(f"{ref('plant')} {spec}: cannot import {path}")
        module = importlib.util.module_from_spec(module_spec)
        with user_code(f"{ref('plant')} {spec}: importing {path}"):
            module_spec.loader.exec_module(module)
            fn = getattr(module, match["function"], None)
            if fn is None or not callable(fn):
                raise DcmikError(f"{ref('plant')} {spec}: {path} has no function {match['function']!r}")
        self.function = fn

    def measure_metres(self, q: np.ndarray) -> Any:
        with user_code(f"plant {self.spec}"):
            raw = self.function(q)
            return as_numbers(raw, f"plant {self.spec}")  # __array__ and friends are user code too
