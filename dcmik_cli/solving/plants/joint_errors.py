"""``--plant PLANT.json``: a URDF whose joints do not go where they are told.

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
     "coupled": {"joint3": [["joint2", 1, 0.0004, 0.1]]},  # [other joint, n, amplitude, phase]: θ_3 += A sin(n q_2 + φ)
     "compliance": 1e-4,                      # rad per N·m, every movable joint; or {"joint2": 1e-4, ...}
     "payload": {"mass": 1.5, "centre": [0, 0, 0.1]},   # kg, metres in the end-effector link's frame
     "gravity": 9.81,                         # m/s², along −z of the URDF root (default 9.81)
     "calibration": {...}}                    # provenance, when `dcmik calibrate --out X.json` wrote it

The compliance acts on the torque of the URDF's own masses (PyBullet's inverse dynamics) plus the
payload's (:func:`dcmik_cli.geometry.joint_terms.gravity_torque` on the real arm's frames). The file is read by
:func:`dcmik_cli.geometry.joint_terms.read_spec`, the same reader as the calibrated arm's (``--urdf X.json``).

Everything else is the URDF plant's (:mod:`.urdf`): joints matched by name, PyBullet poses, counted rows.
A file that is not such an object, names an unknown joint or gives a non-finite number is one line.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from dcmik_cli.errors import DcmikError, ref
from dcmik_cli.solving.plants.base import register_plant_kind
from dcmik_cli.solving.plants.urdf import UrdfPlant


@register_plant_kind
class JointErrorPlant(UrdfPlant):
    """A URDF in PyBullet with transmission error and gravity compliance at its joints."""

    kind = "joint-errors"
    form, summary, rank = "PLANT.json", "a URDF with joint errors", 1

    @classmethod
    def accepts(cls, spec: str) -> bool:
        return spec.lower().endswith(".json")

    def __init__(self, spec: str, arm: Any, ee_link: str | None = None, timeout: float | None = None) -> None:
        from dcmik_cli.geometry.arms.urdf import resolve_urdf_path
        from dcmik_cli.geometry.joint_terms import mass_model, read_spec, terms_from_keys

        where = f"{ref('plant')} {spec}"
        path = Path(spec)
        d = read_spec(path, where)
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
        terms = terms_from_keys(d, tuple(arm.joint_names), where)
        self.terms = terms
        self.compliance = terms.compliance
        self.gravity = terms.gravity
        # the payload's torque (the URDF's own masses are PyBullet's): the real arm's frames, no link mass
        model = mass_model(self.plant_arm.urdf, self.plant_arm.base_link, self.plant_arm.ee_link)
        self._payload_model = type(model)(
            np.zeros_like(model.mass), np.zeros_like(model.moment), model.tail, model.axes, model.prismatic
        )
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

    def payload_torque(self, theta: np.ndarray) -> np.ndarray:
        """``(B, dof)`` N·m: the torque that holds the payload still at ``theta``."""
        import torch

        from dcmik_cli.geometry.joint_terms import gravity_torque

        t = self.terms
        if not (t.payload_mass or t.payload_moment.any()):
            return np.zeros_like(theta)
        with torch.no_grad():
            R, p = self.plant_arm.frames(torch.as_tensor(theta, dtype=torch.float64))
            tau = gravity_torque(
                self._payload_model, R[:, :-1], p[:, :-1], t.payload_mass, torch.from_numpy(t.payload_moment), t.gravity
            )
        return tau.numpy()

    def joint_angles(self, q: np.ndarray) -> np.ndarray:
        """The angles the joints really take for commanded ``q (B, dof)``."""
        theta = np.asarray(q, dtype=np.float64) + self.terms.error(q)
        if self.compliance.any():
            theta = theta - self.compliance * (self.gravity_torque(theta) + self.payload_torque(theta))
        return theta

    def measure_metres(self, q: np.ndarray) -> Any:
        return super().measure_metres(self.joint_angles(q))
