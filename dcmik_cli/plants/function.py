"""``--plant FILE.py:FUNCTION``: the measured pose from user code (issue 11).

``FILE.py`` is imported from its path (not from ``sys.path``) under a private module name, and
``FUNCTION`` is called once per batch with a float64 numpy array ``(B, dof)`` of joint values in the
arm's joint order (a copy: the plant may write into it). It returns ``(B, 7)`` ``[x, y, z, qx, qy, qz,
qw]`` in metres or ``(B, 4, 4)`` homogeneous matrices. An import that fails, a function that raises,
returns the wrong shape or NaN is one :class:`~dcmik_cli.errors.DcmikError` line.
"""

from __future__ import annotations

import hashlib
import importlib.util
import re
from pathlib import Path
from typing import Any

import numpy as np

from dcmik_cli.errors import DcmikError
from dcmik_cli.plants.base import Plant, register_plant_kind

SPEC = re.compile(r"^(?P<file>.+\.py):(?P<function>[A-Za-z_][A-Za-z0-9_]*)$")


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0][:200]}" if text else type(exc).__name__


@register_plant_kind
class FunctionPlant(Plant):
    """A Python function of joint rows."""

    kind = "function"

    @classmethod
    def accepts(cls, spec: str) -> bool:
        return SPEC.match(spec) is not None

    def __init__(self, spec: str, arm: Any, ee_link: str | None = None) -> None:
        super().__init__(spec, arm, ee_link)
        if ee_link is not None:
            raise DcmikError("--plant-ee-link applies to --plant PATH.urdf only")
        match = SPEC.match(spec)
        assert match is not None
        path = Path(match["file"])
        if not path.is_file():
            raise DcmikError(f"--plant {spec}: file not found: {path}")
        name = "dcmik_plant_" + hashlib.sha1(str(path.resolve()).encode()).hexdigest()[:12]
        module_spec = importlib.util.spec_from_file_location(name, path)
        if module_spec is None or module_spec.loader is None:
            raise DcmikError(f"--plant {spec}: cannot import {path}")
        module = importlib.util.module_from_spec(module_spec)
        try:
            module_spec.loader.exec_module(module)
        except Exception as exc:  # user code: anything may go wrong on import
            raise DcmikError(f"--plant {spec}: importing {path} raised {_first_line(exc)}") from None
        fn = getattr(module, match["function"], None)
        if fn is None or not callable(fn):
            raise DcmikError(f"--plant {spec}: {path} has no function {match['function']!r}")
        self.function = fn

    def measure_metres(self, q: np.ndarray) -> Any:
        try:
            return self.function(q)
        except Exception as exc:  # user code: one line, whatever it raised
            raise DcmikError(f"plant {self.spec} raised {_first_line(exc)}") from None
