"""``--plant PATH.urdf``: the measured pose of a URDF simulated in PyBullet.

The plant URDF is the *real* arm (a calibrated or perturbed twin of the model's arm). Its path runs
from its root (or the model arm's base link, where the plant has it) to ``--plant-ee-link`` (default:
the model arm's end-effector link where the plant has it, else the deepest link). Its movable joints
on that path must be exactly the model arm's joints, matched by name (the order may differ); joint
limits are not enforced (a real arm's controller would). Poses come from PyBullet one row at a time
(it has no batched API) and are converted from the plant's metres into the model arm's lengths.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from dcmik_cli.errors import DcmikError, name_mismatch, ref, rename
from dcmik_cli.geometry.units import pose9_to_metres
from dcmik_cli.solving.plants.base import Plant, register_plant_kind


@register_plant_kind
class UrdfPlant(Plant):
    """A URDF in its own PyBullet DIRECT client."""

    kind = "urdf"
    form, summary, rank = "PATH.urdf", "simulated in PyBullet", 0

    @classmethod
    def accepts(cls, spec: str) -> bool:
        return spec.lower().endswith(".urdf")

    def __init__(self, spec: str, arm: Any, ee_link: str | None = None, timeout: float | None = None) -> None:
        super().__init__(spec, arm, ee_link, timeout)
        from dcmik_cli.geometry.arms import urdf_arm
        from dcmik_cli.geometry.arms.pybullet import PyBulletArm
        from dcmik_cli.geometry.arms.urdf import resolve_urdf_path
        from dcmik_cli.geometry.arms.urdf_reader import read_urdf

        try:  # a URDF that is missing or no URDF: one line naming --plant
            path = resolve_urdf_path(spec)
            links = set(read_urdf(path.read_text(), str(spec)).links)
        except DcmikError as exc:
            raise DcmikError(f"{ref('plant')} {spec}: {exc.template}") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise DcmikError(f"{ref('plant')} {spec}: cannot read it ({type(exc).__name__})") from None
        ee = ee_link
        if ee is None and getattr(arm, "ee_link", None) in links:
            ee = arm.ee_link
        base = arm.base_link if getattr(arm, "base_link", None) in links else None
        try:
            plant_arm = urdf_arm(path, ee_link=ee, base_link=base)
        except DcmikError as exc:
            raise DcmikError(f"{ref('plant')} {spec}: {rename(exc.template, 'ee_link', 'plant_ee_link')}") from None
        ours, theirs = list(arm.joint_names), list(plant_arm.joint_names)
        why = name_mismatch(ours, theirs, "has no joint {}", "moves joint {}, which the arm lacks")
        if why:
            raise DcmikError(
                f"{ref('plant')} {spec} (path {plant_arm.base_link} -> {plant_arm.ee_link}) {why}; its joints are "
                f"matched to {arm.name}'s by name: {', '.join(ours)}"
            )
        # PyBulletArm maps q's columns to PyBullet joints by name: the model arm's order
        self.plant_arm = replace(plant_arm, joint_names=tuple(ours))
        self.sim = PyBulletArm(self.plant_arm)

    def measure_metres(self, q: np.ndarray) -> Any:
        xyz, quat = pose9_to_metres(self.plant_arm, self.sim.poses(q))
        return np.concatenate([xyz, quat], axis=1)

    def close(self) -> None:
        self.sim.close()
