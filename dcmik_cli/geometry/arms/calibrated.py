"""A calibrated arm: a URDF plus its joints' physics (``--urdf X.json``, ``--prior X.json``).

``dcmik calibrate --out X.json`` writes the calibrated geometry as a URDF beside the JSON and the
non-geometric terms (transmission error, compliance under gravity and payload,
:mod:`dcmik_cli.geometry.joint_terms`) in the plant file's format. Read back as an arm, the commanded joints
``q`` go through those terms before the URDF's kinematics: ``pose(q) = FK_urdf(θ'(q))``, and the
Jacobian is the URDF's analytic one at ``θ'`` times ``dθ'/dq`` (forward mode, ``dof`` tangents). The
arm's name and reach are its URDF's; its ``ARM`` object (kind ``calibrated-urdf``) carries the URDF text
and the terms, so artefacts rebuild it without the files. Its dataset poses are dcmik's own
kinematics (the terms are dcmik's model; PyBullet knows only the URDF).
"""

from __future__ import annotations

import functools
import json
from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dcmik_cli.errors import DcmikError, ref
from dcmik_cli.geometry.arms.base import register_arm_kind
from dcmik_cli.geometry.arms.urdf import UrdfArm, resolve_urdf_path, urdf_arm_from_text
from dcmik_cli.lazytorch import torch

if TYPE_CHECKING:
    from torch import Tensor


@register_arm_kind
@dataclass(frozen=True, kw_only=True)
class CalibratedArm(UrdfArm):
    """A URDF arm whose joints miss their command by the calibrated terms."""

    kind = "calibrated-urdf"

    terms_json: str = "{}"  # the plant file's term keys (JSON text: hashable, as the arm must be)

    def geometric(self) -> UrdfArm:
        """The URDF alone (the same fields, no terms)."""
        names = {f.name for f in fields(UrdfArm)}
        return UrdfArm(**{k: getattr(self, k) for k in names})

    def _parts(self) -> tuple[Any, Any, Any]:
        return _terms_of(self.geometric(), self.terms_json)

    def actual(self, q: Tensor) -> Tensor:
        """The angles the joints take for commanded ``q (..., dof)``, differentiable."""
        from dcmik_cli.geometry.joint_terms import actual_angles

        geo, terms, masses = self._parts()
        shape = q.shape
        flat = q.reshape(-1, self.dof).to(torch.float64)

        def frames(th: Tensor) -> tuple[Tensor, Tensor]:
            R, p = geo.frames(th)
            return R[:, :-1], p[:, :-1]

        out = actual_angles(flat, terms.tensors(), frames, masses if terms.needs_gravity else None, terms.gravity)
        return out.reshape(shape).to(q.dtype)

    def frames(self, q: Tensor) -> tuple[Tensor, Tensor]:
        return self.geometric().frames(self.actual(q))

    def end_effector(self, q: Tensor) -> tuple[Tensor, Tensor]:
        self.check_q(q)
        return self.geometric().end_effector(self.actual(q))

    def serial_chain(self) -> None:  # type: ignore[override]
        return None  # no compiled fast path: it would skip the terms

    def jacobian(self, q: Tensor) -> tuple[Tensor, Tensor]:
        q = q.to(torch.float64)
        theta = self.actual(q)
        pose, J = self.geometric().jacobian(theta)
        eye = torch.eye(self.dof, dtype=q.dtype)
        dtheta = torch.func.vmap(lambda v: torch.func.jvp(self.actual, (q,), (v.expand_as(q),))[1], out_dims=2)(
            eye
        )  # (B, dof, dof): d θ'_i / d q_j
        return pose, J @ dtheta

    def dataset_poses(self) -> tuple[Callable[[np.ndarray], np.ndarray], Callable[[], None], str]:
        from dcmik_cli.geometry.kinematics import encode_pose

        def poses(q: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                R, p = self.end_effector(torch.as_tensor(q, dtype=torch.float64))
                return encode_pose(R, p).numpy()

        return poses, lambda: None, "dcmik (calibrated URDF + joint terms)"

    def describe(self) -> list[tuple[str, Any]]:
        d = json.loads(self.terms_json)
        kept = ", ".join(k for k in ("transmission", "coupled", "compliance", "payload") if d.get(k)) or "none"
        return [*super().describe(), ("joint terms", kept)]

    def json_fields(self) -> dict[str, Any]:
        return {**super().json_fields(), "terms": json.loads(self.terms_json)}

    @classmethod
    def from_json_fields(cls, d: dict[str, Any]) -> CalibratedArm:
        arm = urdf_arm_from_text(d["urdf"], ee_link=d["ee_link"], base_link=d["base_link"])
        return with_terms(arm, d.get("terms"), "the arm description")

    @classmethod
    def check_json_fields(cls, d: dict[str, Any], dof: int, what: str) -> None:
        super().check_json_fields(d, dof, what)
        if not isinstance(d.get("terms"), dict):
            raise DcmikError(f"{what}: the calibrated arm's description holds no joint terms")


@functools.lru_cache(maxsize=16)
def _terms_of(geo: UrdfArm, terms_json: str) -> tuple[Any, Any, Any]:
    from dcmik_cli.geometry.joint_terms import mass_model, terms_from_keys

    terms = terms_from_keys(json.loads(terms_json), geo.joint_names, "the calibrated arm")
    return geo, terms, mass_model(geo.urdf or "", geo.base_link or "", geo.ee_link or "")


def with_terms(arm: UrdfArm, keys: Any, where: str) -> CalibratedArm:
    """``arm`` with the terms of a plant file's keys (checked: joints by name, finite numbers)."""
    from dcmik_cli.geometry.joint_terms import TERM_KEYS, terms_from_keys

    if not isinstance(keys, dict):
        raise DcmikError(f"{where}: malformed joint terms")
    keys = {k: v for k, v in keys.items() if k in TERM_KEYS}
    terms_from_keys(keys, arm.joint_names, where)  # refuses what is wrong, before any use
    names = {f.name for f in fields(UrdfArm)}
    return CalibratedArm(**{k: getattr(arm, k) for k in names}, terms_json=json.dumps(keys, sort_keys=True))


def calibrated_arm(path: str | Path, ee_link: str | None = None, base_link: str | None = None) -> CalibratedArm:
    """``--urdf X.json``: the URDF the file names (beside it, absolute or in PyBullet's data) with its
    terms; an ``ee_link`` given must agree with the file's (or the file names none)."""
    from dcmik_cli.geometry.arms.urdf import urdf_arm
    from dcmik_cli.geometry.joint_terms import read_spec

    path = Path(path)
    where = f"{path}"
    d = read_spec(path, where)
    own = d.get("ee_link")
    if ee_link is not None and own is not None and ee_link != own:
        raise DcmikError(f"{ref('ee_link')} {ee_link} disagrees with {path}'s ee_link {own}; give the same or omit it")
    urdf = Path(d["urdf"])
    if not urdf.is_absolute() and (path.parent / urdf).is_file():
        urdf = path.parent / urdf
    arm = urdf_arm(resolve_urdf_path(urdf), ee_link=ee_link or own, base_link=base_link)
    return with_terms(arm, d, where)
