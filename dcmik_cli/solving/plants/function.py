"""``--plant FILE.py:FUNCTION``: the measured pose from user code.

``FILE.py`` is imported from its path (not from ``sys.path``) under a private module name, and
``FUNCTION`` is called once per batch with a float64 numpy array ``(B, dof)`` of joint values in the
arm's joint order (a copy: the plant may write into it). It returns ``(B, 7)`` ``[x, y, z, qx, qy, qz,
qw]`` in metres or ``(B, 4, 4)`` homogeneous matrices. An import that fails, a function that raises,
returns the wrong shape or NaN is one :class:`~dcmik_cli.errors.DcmikError` line.

User code is trusted to run, not to break dcmik's promises. It runs in a process of its own
(:mod:`dcmik_cli.solving.plants.child`: an ``os._exit``, a crash or a hang there is one line, exit status 2,
after ``--plant-timeout`` seconds for a hang), with ``FILE.py``'s folder first on its import path.
There the import, the call and the conversion of the answer to numbers (``__array__`` is user code
too) run in :func:`dcmik_cli.solving.plants.child.user_code`:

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

import re
from pathlib import Path
from typing import Any

import numpy as np

from dcmik_cli.errors import DcmikError, ref
from dcmik_cli.io import note_user_code
from dcmik_cli.solving.plants.base import Plant, register_plant_kind
from dcmik_cli.solving.plants.child import open_child

SPEC = re.compile(r"^(?P<file>.+\.py):(?P<function>[A-Za-z_][A-Za-z0-9_]*)$")


@register_plant_kind
class FunctionPlant(Plant):
    """A Python function of joint rows, called in a process of its own (:mod:`dcmik_cli.solving.plants.child`)."""

    kind = "function"
    form, summary, rank = "FILE.py:FUNCTION", "your code", 2

    @classmethod
    def accepts(cls, spec: str) -> bool:
        return SPEC.match(spec) is not None

    def __init__(self, spec: str, arm: Any, ee_link: str | None = None, timeout: float | None = None) -> None:
        super().__init__(spec, arm, ee_link, timeout)
        if ee_link is not None:
            raise DcmikError(f"{ref('plant_ee_link')} applies to {ref('plant')} PATH.urdf only")
        match = SPEC.match(spec)
        assert match is not None
        path = Path(match["file"])
        if not path.is_file():
            raise DcmikError(f"{ref('plant')} {spec}: file not found: {path}")
        note_user_code()
        self.child = open_child(path, match["function"], spec, timeout)

    def measure_metres(self, q: np.ndarray) -> Any:
        return self.child.measure(q)

    def close(self) -> None:
        self.child.close()
