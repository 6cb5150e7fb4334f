"""``--plant PLANT.json``: a URDF whose joints do not go where they are told (issue 20).

Errors no URDF can express, on top of whatever geometry the URDF has (a perturbed twin, say):

- **transmission error**: each joint's angle is the commanded one plus a few harmonics of it,
  ``θ = q + Σ_k a_k sin(n_k q + φ_k)`` (a gear's or a strain wave's periodic error);
- **compliance under gravity**: each joint gives way to the torque that holds the arm still,
  ``θ ← θ − c · G(θ)``, ``G`` PyBullet's ``calculateInverseDynamics`` at zero velocity and acceleration
  (the motor side holds ``G`` through a spring of stiffness ``1/c``; the link sags).

The file (JSON object)::

    {"urdf": "real.urdf",                     # relative to the JSON file, absolute, or in PyBullet's data
     "ee_link": "panda_hand",                 # optional (--plant-ee-link wins)
     "transmission": {"joint1": [[1, 0.001, 0.3], [2, 0.0005, 1.2]], ...},   # [n, amplitude rad, phase rad]
     "compliance": 1e-4,                      # rad per N·m, every movable joint; or {"joint2": 1e-4, ...}
     "gravity": 9.81}                         # m/s², along −z of the URDF root (default 9.81)

Everything else is the URDF plant's (:mod:`.urdf`): joints matched by name, PyBullet poses, counted rows.
A file that is not such an object, names an unknown joint or gives a non-finite number is one line.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from dcmik_cli.errors import DcmikError, ref
from dcmik_cli.plants.base import register_plant_kind
from dcmik_cli.plants.urdf import UrdfPlant

KEYS = {"urdf", "ee_link", "transmission", "compliance", "gravity", "note"}


def _number(value: Any, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise DcmikError(f"{what} must be a finite number, got {value!r}")
    return float(value)


@register_plant_kind
class JointErrorPlant(UrdfPlant):
    """A URDF in PyBullet with transmission error and gravity compliance at its joints."""

    kind = "joint-errors"
    form, summary, rank = "PLANT.json", "a URDF with joint errors", 1

    @classmethod
    def accepts(cls, spec: str) -> bool:
        return spec.lower().endswith(".json")

    def __init__(self, spec: str, arm: Any, ee_link: str | None = None, timeout: float | None = None) -> None:
        from dcmik_cli.arms.urdf import resolve_urdf_path

        where = f"{ref('plant')} {spec}"
        path = Path(spec)
        try:
            d = json.loads(path.read_text())
        except FileNotFoundError:
            raise DcmikError(f"{where}: file not found") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise DcmikError(f"{where}: not a readable JSON file ({str(exc).splitlines()[0][:120]})") from None
        if not isinstance(d, dict) or not isinstance(d.get("urdf"), str):
            raise DcmikError(f'{where}: expected a JSON object with "urdf" (and "transmission", "compliance")')
        unknown = sorted(set(d) - KEYS)
        if unknown:
            raise DcmikError(f"{where}: unknown key {unknown[0]!r}; known: {', '.join(sorted(KEYS))}")
        urdf = Path(d["urdf"])
        if not urdf.is_absolute() and (path.parent / urdf).is_file():
            urdf = path.parent / urdf
        ee = ee_link if ee_link is not None else d.get("ee_link")
        if ee is not None and not isinstance(ee, str):
            raise DcmikError(f"{where}: ee_link must be a link name")
        try:  # the URDF's errors name the file that named it, and --plant
            resolved = resolve_urdf_path(urdf)
        except DcmikError as exc:
            raise DcmikError(f'{where}: its "urdf" {d["urdf"]!r}: {exc.template}') from None
        try:
            super().__init__(str(resolved), arm, ee, timeout)
        except DcmikError as exc:
            raise DcmikError(exc.template if spec in exc.template else f"{where}: {exc.template}") from None
        self.spec = spec
        names = list(arm.joint_names)
        # transmission: per joint, arrays of harmonic numbers, amplitudes and phases
        self.harmonics: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]] = []
        transmission = d.get("transmission", {})
        if not isinstance(transmission, dict):
            raise DcmikError(f"{where}: transmission must map joint names to [[n, amplitude, phase], ...]")
        for joint, terms in transmission.items():
            if joint not in names:
                raise DcmikError(f"{where}: transmission names joint {joint!r}, not one of {', '.join(names)}")
            if not isinstance(terms, list) or not all(isinstance(t, list) and len(t) == 3 for t in terms):
                raise DcmikError(f"{where}: transmission of {joint} must be a list of [n, amplitude, phase]")
            values = np.array([[_number(v, f"{where}: transmission of {joint}") for v in t] for t in terms])
            if len(values):
                self.harmonics.append((names.index(joint), values[:, 0], values[:, 1], values[:, 2]))
        compliance = d.get("compliance", 0.0)
        self.compliance = np.zeros(len(names))
        if isinstance(compliance, dict):
            for joint, value in compliance.items():
                if joint not in names:
                    raise DcmikError(f"{where}: compliance names joint {joint!r}, not one of {', '.join(names)}")
                self.compliance[names.index(joint)] = _number(value, f"{where}: compliance of {joint}")
        else:
            self.compliance[:] = _number(compliance, f"{where}: compliance")
        self.gravity = _number(d.get("gravity", 9.81), f"{where}: gravity")
        if self.compliance.any():
            self._gravity_setup()

    def _gravity_setup(self) -> None:
        import pybullet as pb

        ids = self.sim.ids
        pb.setGravity(0.0, 0.0, -self.gravity, physicsClientId=ids.client)
        movable = [
            i
            for i in range(pb.getNumJoints(ids.body, physicsClientId=ids.client))
            if pb.getJointInfo(ids.body, i, physicsClientId=ids.client)[2] != pb.JOINT_FIXED
        ]
        self._movable = movable  # PyBullet's order of the inverse dynamics' values
        self._slot = [movable.index(j) for j in ids.joints]  # where each of q's joints sits in it

    def gravity_torque(self, theta: np.ndarray) -> np.ndarray:
        """``(B, dof)`` N·m: the torque that holds each joint still at ``theta`` (other joints at 0)."""
        import pybullet as pb

        ids = self.sim.ids
        out = np.empty_like(theta)
        full = [0.0] * len(self._movable)
        zeros = [0.0] * len(self._movable)
        for n, row in enumerate(theta):
            for slot, value in zip(self._slot, row, strict=True):
                full[slot] = float(value)
            tau = pb.calculateInverseDynamics(ids.body, full, zeros, zeros, physicsClientId=ids.client)
            out[n] = [tau[s] for s in self._slot]
        return out

    def joint_angles(self, q: np.ndarray) -> np.ndarray:
        """The angles the joints really take for commanded ``q (B, dof)``."""
        theta = np.array(q, dtype=np.float64, copy=True)
        for j, n, amp, phase in self.harmonics:
            theta[:, j] += (amp * np.sin(n * q[:, j, None] + phase)).sum(axis=1)
        if self.compliance.any():
            theta -= self.compliance * self.gravity_torque(theta)
        return theta

    def measure_metres(self, q: np.ndarray) -> Any:
        return super().measure_metres(self.joint_angles(q))
