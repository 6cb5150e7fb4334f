"""dcmik: inverse kinematics of many-joint robot arms with learned recurrent forward models.

The package's folders are its layers, each importing only those below it (docs/design.md §9):
``kernels`` (compiled code) < ``geometry`` (arms, pose maths, units) < ``data`` (self-describing files) <
``calibration`` < ``learning`` (models, training) < ``solving`` (solvers, plants, starts) <
``application`` (what the front doors share, the Python API) < ``cli``. The modules at this top are the
core every layer may use: ``errors``, ``registry``, ``settings``, ``limits``, ``io``, ``lazytorch``.

``from dcmik_cli import IK`` is the Python API (:class:`dcmik_cli.application.api.IK`), imported on first
use so that ``import dcmik_cli`` stays cheap.
"""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"
__all__ = ["IK", "__version__"]


def __getattr__(name: str) -> Any:
    if name == "IK":
        from dcmik_cli.application.api import IK

        return IK
    raise AttributeError(f"module 'dcmik_cli' has no attribute {name!r}")
