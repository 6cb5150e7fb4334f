"""Arms known only by measurement: joint names, limits and an arm length, no kinematics.

A ``measured`` arm is what ``dcmik gen-data --measurements FILE`` makes of a table of measured joint
values and end-effector poses (:mod:`dcmik_cli.data.measurements`). dcmik cannot compute its pose: it has
no frames, forward kinematics or Jacobian, and asking for them raises a :class:`DcmikError` that says
so. Its poses come from the measurements (datasets) or from a plant (``--plant``: a simulator or the
real arm, :mod:`dcmik_cli.solving.plants`), whose measured pose feeds the solvers' eq. 4. Every artefact's
``ARM`` object says ``kind: "measured"``; ``label`` names the arm (default ``measured``).

``scale`` is the arm length in metres: the 9-vector's position is the measured position divided by it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NoReturn

import numpy as np

from dcmik_cli.errors import DcmikError, ref
from dcmik_cli.geometry.arms.base import Arm, register_arm_kind

if TYPE_CHECKING:
    from torch import Tensor


@register_arm_kind
@dataclass(frozen=True, kw_only=True)
class MeasuredArm(Arm):
    """An arm seen only through measurements of its end-effector pose; one joint value per step."""

    kind = "measured"
    has_kinematics = False

    label: str = "measured"

    @property
    def name(self) -> str:
        return self.label

    def _no_kinematics(self, what: str) -> NoReturn:
        raise DcmikError(
            f"{self.name} is known only by measurement: dcmik has no {what} for it; "
            f"give a plant ({ref('plant')}) for its measured pose"
        )

    def frames(self, q: Tensor) -> tuple[Tensor, Tensor]:
        self._no_kinematics("forward kinematics")

    def jacobian(self, q: Tensor) -> tuple[Tensor, Tensor]:
        self._no_kinematics("Jacobian")

    def dataset_poses(self) -> tuple[Callable[[np.ndarray], np.ndarray], Callable[[], None], str]:
        self._no_kinematics(f"poses to sample a dataset from (use gen-data {ref('measurements')})")

    def json_fields(self) -> dict[str, Any]:
        return {"label": self.label}

    @classmethod
    def from_json_fields(cls, d: dict[str, Any]) -> Arm:
        names = tuple(str(n) for n in d["joint_names"])
        return measured_arm(names, d["lower"], d["upper"], float(d["scale"]), label=str(d.get("label", "measured")))


def measured_arm(
    joint_names: tuple[str, ...] | list[str],
    lower: Any,
    upper: Any,
    scale: float,
    label: str = "measured",
) -> MeasuredArm:
    """A :class:`MeasuredArm`; bad names, limits or arm length are a :class:`DcmikError`."""
    names = tuple(str(n) for n in joint_names)
    if not names:
        raise DcmikError("a measured arm needs at least one joint")
    if len(set(names)) != len(names):
        twice = sorted({n for n in names if names.count(n) > 1})
        raise DcmikError(f"joint name {twice[0]!r} appears twice")
    lo = np.asarray(lower, dtype=np.float64).reshape(-1)
    hi = np.asarray(upper, dtype=np.float64).reshape(-1)
    if len(lo) != len(names) or len(hi) != len(names):
        raise DcmikError(f"the arm has {len(names)} joints but {len(lo)} lower and {len(hi)} upper limits")
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        raise DcmikError("joint limits must be finite numbers")
    if (lo > hi).any():
        j = int(np.argmax(lo > hi))
        raise DcmikError(f"joint {names[j]!r} has lower limit {lo[j]:g} above its upper limit {hi[j]:g}")
    if not (np.isfinite(scale) and scale > 0):
        raise DcmikError(f"the arm length must be positive, got {scale}")
    return MeasuredArm(
        dof=len(names),
        joint_names=names,
        lower=tuple(float(v) for v in lo),
        upper=tuple(float(v) for v in hi),
        scale=float(scale),
        label=label,
    )
