"""Soft continuum arms (``soft``, docs/design.md §1.8): a tendon-driven Cosserat rod, no URDF.

The arm's joint values are its tendons' tensions in newtons (``s{k}_t{j}``: tendon ``j`` of segment
``k``), its limits the spec's tension limits, one recurrent step per segment (``step_width`` = tendons
per segment), ``scale`` the rod's length in metres. Its pose is the tip's: the position and the rod's
material frame there (the z axis the tangent). No closed form gives it: poses come from the static
Cosserat-rod equilibrium (:mod:`dcmik_cli.geometry.cosserat`), which makes datasets (``gen-data --soft``) and
stands for the real arm as a plant (``--plant SPEC.json``, :mod:`dcmik_cli.solving.plants.soft`); so the arm
has no kinematics of its own (``has_kinematics = False``: no exact solve, no analytic Jacobian) and
everything that needs a measured pose takes it from that plant. The spec travels inside the ``ARM``
object (field ``spec``, the canonical JSON of :mod:`dcmik_cli.geometry.soft_spec`), so every artefact rebuilds
the arm without the file.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, Any, ClassVar, NoReturn

import numpy as np

from dcmik_cli.errors import DcmikError, ref
from dcmik_cli.geometry.arms.base import Arm, register_arm_kind
from dcmik_cli.geometry.soft_spec import MAX_TENDONS, SoftSpec, read_spec, spec_from_json

if TYPE_CHECKING:
    from torch import Tensor

POSE_SOURCE = "cosserat"  # the dataset provenance of a soft arm's poses


def pose9_of_tip(p: np.ndarray, R: np.ndarray, scale: float) -> np.ndarray:
    """The 9-vector ``(N, 9)`` of tip positions ``p (N, 3)`` metres and frames ``R (N, 3, 3)``."""
    return np.concatenate([p / scale, R[:, :, 2], R[:, :, 0]], axis=1)


@register_arm_kind
@dataclass(frozen=True, kw_only=True)
class SoftArm(Arm):
    """A tendon-driven continuum arm, known through its Cosserat-rod simulator."""

    kind = "soft"
    has_kinematics = False
    stands_on_floor = False

    max_step_width: ClassVar[int] = MAX_TENDONS  # the step width is each arm's; this is its bound
    spec_text: str = "{}"  # the canonical spec JSON (hashable; :attr:`spec` parses it once)

    @cached_property
    def spec(self) -> SoftSpec:
        return spec_from_json(json.loads(self.spec_text), "the soft arm's spec")

    @property  # type: ignore[override]
    def step_width(self) -> int:  # one recurrent step per segment: its tendons' tensions
        return self.spec.tendons_per_segment

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def joint_units(self) -> tuple[str, ...]:
        return ("N",) * self.dof

    @property
    def joint_types(self) -> tuple[str, ...]:
        return ("tendon",) * self.dof

    def _no_kinematics(self, what: str) -> NoReturn:
        raise DcmikError(
            f"{self.name} is a soft arm whose pose comes from its Cosserat-rod simulator: dcmik has no {what} "
            f"for it; give its spec as a plant ({ref('plant')} SPEC.json) for the measured pose"
        )

    def frames(self, q: Tensor) -> tuple[Tensor, Tensor]:
        self._no_kinematics("forward kinematics")

    def jacobian(self, q: Tensor) -> tuple[Tensor, Tensor]:
        self._no_kinematics("analytic Jacobian")

    def dataset_poses(self) -> tuple[Callable[[np.ndarray], np.ndarray], Callable[[], None], str]:
        from dcmik_cli.geometry.cosserat import tip_frames

        def poses(q: np.ndarray) -> np.ndarray:
            p, R = tip_frames(self.spec, q)
            return pose9_of_tip(p, R, self.scale)

        return poses, lambda: None, POSE_SOURCE

    def describe(self) -> list[tuple[str, Any]]:
        s = self.spec
        g = np.asarray(s.gravity)
        return [
            ("robot", "tendon-driven continuum arm (Cosserat rod)"),
            ("dof", f"{self.dof} tendon tensions (N)"),
            ("arm length", f"{self.scale!r} m"),
            ("segments", f"{len(s.segments)} x {s.tendons_per_segment} tendons"),
            ("segment lengths (m)", ", ".join(f"{seg.length:g}" for seg in s.segments)),
            ("radii (mm)", ", ".join(f"{1e3 * seg.radius:g}" for seg in s.segments)),
            ("mass", f"{s.mass():.4g} kg, payload {s.payload:g} kg"),
            ("gravity", f"{np.linalg.norm(g):g} m/s² along {np.round(g / max(np.linalg.norm(g), 1e-300), 3).tolist()}"),
            ("base link", "the clamp (the rod leaves along +z)"),
            ("end-effector link", "the rod's tip"),
        ]

    def json_fields(self) -> dict[str, Any]:
        return {"spec": json.loads(self.spec_text)}

    @classmethod
    def check_json_fields(cls, d: dict[str, Any], dof: int, what: str) -> None:
        spec = spec_from_json(d.get("spec"), f"{what}: the soft arm's spec")
        if spec.dof != dof:
            raise DcmikError(f"{what}: the soft arm's spec has {spec.dof} tendons, the arm {dof} joint values")

    @classmethod
    def from_json_fields(cls, d: dict[str, Any]) -> Arm:
        return soft_arm(spec_from_json(d["spec"], "the soft arm's spec"))


def soft_arm(spec: SoftSpec) -> SoftArm:
    """The arm of a checked spec, at its full tension limits."""
    lo, hi = spec.limits()
    if not math.isfinite(spec.length) or spec.length <= 0:
        raise DcmikError("a soft arm needs a positive length")
    return SoftArm(
        dof=spec.dof,
        joint_names=spec.joint_names,
        lower=tuple(float(v) for v in lo),
        upper=tuple(float(v) for v in hi),
        scale=spec.length,
        spec_text=json.dumps(spec.to_json(), sort_keys=True),
    )


def soft_arm_from_file(path: Any) -> SoftArm:
    """``--soft SPEC.json``: the arm of the spec file (bad specs are one line)."""
    return soft_arm(read_spec(path, f"{ref('soft')} {path}"))
