"""Plants: the arm whose measured pose feeds eq. 4 in place of dcmik's own kinematics.

A plant is a :data:`~dcmik_cli.solving.solvers.PoseSource` that counts the joint rows it is asked about: called
with ``q (R, dof)`` float64 in the model's arm's joint order, it returns the measured 9-vector poses
``(R, 9)`` in that arm's lengths, and adds ``R`` to :attr:`Plant.queries`. Each kind is one module of
this package with one :class:`Plant` subclass decorated by :func:`register_plant_kind` (imported
here); :func:`plant_from_spec` picks the first kind whose :meth:`Plant.accepts` takes the spec:

- ``PATH.urdf`` (:mod:`.urdf`): the URDF simulated in PyBullet, joints matched to the arm's by name;
- ``FILE.py:FUNCTION`` (:mod:`.function`): user code, ``(B, dof)`` → ``(B, 7)`` or ``(B, 4, 4)`` metres;
- ``SPEC.json`` (:mod:`.soft`): a soft arm's spec, its Cosserat rod at rest (the spec's own arm, so
  ``fd`` needs no other: :func:`plant_arm`);
- ``PLANT.json`` (:mod:`.joint_errors`): a URDF whose joints have transmission error and compliance.
"""

from __future__ import annotations

import importlib
import pkgutil
from typing import Any

from dcmik_cli.errors import DcmikError, ref
from dcmik_cli.solving.plants.base import PLANT_KINDS, Plant, PlantConfig, register_plant_kind, to_pose9

for _module in pkgutil.iter_modules(__path__):
    importlib.import_module(f"{__name__}.{_module.name}")


def plant_forms() -> str:
    """The ``--plant`` values the registered kinds take, each with its summary, from the registry:
    ``PATH.urdf (simulated in PyBullet), PLANT.json (a URDF with joint errors) or FILE.py:FUNCTION (your code)``."""
    forms = [(cls.form or cls.kind) + (f" ({cls.summary})" if cls.summary else "") for cls in PLANT_KINDS.values()]
    return " or ".join([", ".join(forms[:-1]), forms[-1]] if len(forms) > 1 else forms)


def plant_arm(spec: str) -> Any:
    """The arm that ``spec`` describes when its plant kind knows one (a soft arm's spec), else ``None``:
    a model-free method (``fd``) on that plant then needs no other arm."""
    for cls in PLANT_KINDS.values():
        if cls.accepts(spec):
            return cls.arm_of(spec)
    return None


def plant_from_spec(spec: str, arm: Any, ee_link: str | None = None, timeout: float | None = None) -> Plant:
    """The plant of ``--plant SPEC`` for the model's ``arm`` (``ee_link``: ``--plant-ee-link``; ``timeout``:
    :attr:`PlantConfig.plant_timeout`, for the kinds that run user code)."""
    for cls in PLANT_KINDS.values():
        if cls.accepts(spec):
            return cls(spec, arm, ee_link, timeout)
    raise DcmikError(f"{ref('plant')} {spec!r} is not a plant; give {plant_forms()}")


__all__ = [
    "PLANT_KINDS",
    "Plant",
    "PlantConfig",
    "plant_arm",
    "plant_forms",
    "plant_from_spec",
    "register_plant_kind",
    "to_pose9",
]
