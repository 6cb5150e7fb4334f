"""``--plant SPEC.json``: a soft arm's tip pose from its static Cosserat-rod equilibrium.

The spec (:mod:`dcmik_cli.geometry.soft_spec`, a JSON object with ``segments``) is the *real* soft arm: the
simulator (:mod:`dcmik_cli.geometry.cosserat`) gives the tip pose of every commanded row of tensions, the whole
batch at once. Its tendons must be the model arm's joints by name (``s{k}_t{j}``, any order); the rest
of the spec — moduli, gravity, a payload — may differ from the arm the model was trained on (a heavier
payload, a stiffer rod: a real arm that is not its model). Tensions outside the spec's limits are
refused rather than simulated (a tendon cannot push). Other JSON files are left to the next plant kind.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dcmik_cli.errors import DcmikError, name_mismatch, ref
from dcmik_cli.solving.plants.base import Plant, register_plant_kind


@register_plant_kind
class SoftPlant(Plant):
    """A soft arm's spec, simulated as a Cosserat rod at rest."""

    kind = "soft"
    form, summary, rank = "SPEC.json", "a soft arm's Cosserat rod", 0

    @classmethod
    def accepts(cls, spec: str) -> bool:
        from dcmik_cli.geometry.soft_spec import is_soft_spec_file

        return is_soft_spec_file(spec)

    @classmethod
    def arm_of(cls, spec: str) -> Any:
        from dcmik_cli.geometry.arms.soft import soft_arm
        from dcmik_cli.geometry.soft_spec import read_spec

        return soft_arm(read_spec(spec, f"{ref('plant')} {spec}"))

    def __init__(self, spec: str, arm: Any, ee_link: str | None = None, timeout: float | None = None) -> None:
        super().__init__(spec, arm, ee_link)
        from dcmik_cli.geometry.cosserat import rod_tables
        from dcmik_cli.geometry.soft_spec import read_spec

        if ee_link is not None:
            raise DcmikError(f"{ref('plant_ee_link')} does not apply to a soft arm's plant {spec} (its tip is the end)")
        self.soft = read_spec(spec, f"{ref('plant')} {spec}")
        ours, theirs = list(arm.joint_names), list(self.soft.joint_names)
        why = name_mismatch(ours, theirs, "has no tendon {}", "has tendon {}, which the arm lacks")
        if why:
            raise DcmikError(f"{ref('plant')} {spec} {why}; its tendons are matched to {arm.name}'s by name")
        self.columns = np.array([ours.index(n) for n in theirs])  # plant tendon -> arm column
        self.lower, self.upper = self.soft.limits()
        self.tables = rod_tables(self.soft)

    def measure_metres(self, q: np.ndarray) -> Any:
        from dcmik_cli.geometry.cosserat import CHUNK, solve_rod

        t = q[:, self.columns]
        out = (t < self.lower - 1e-9) | (t > self.upper + 1e-9)
        if out.any():
            row, j = np.argwhere(out)[0]
            raise DcmikError(
                f"plant {self.spec}: tension {t[row, j]:g} N of {self.soft.joint_names[j]} lies outside its limits "
                f"[{self.lower[j]:g}, {self.upper[j]:g}] N"
            )
        H = np.zeros((len(t), 4, 4))
        H[:, 3, 3] = 1.0
        for i in range(0, len(t), CHUNK):  # memory bounded; each chunk one batch
            p, R, _ = solve_rod(self.tables, t[i : i + CHUNK])
            H[i : i + CHUNK, :3, :3] = R
            H[i : i + CHUNK, :3, 3] = p
        return H
