"""A learned residual over a kinematic prior (``dcmik train --prior PRIOR.urdf``, issue 20).

The model's pose is the prior's forward kinematics plus a learned correction, and so is its
Jacobian::

    pose(q) = FK_prior(q) + net(q)          J(q) = J_prior(q) + J_net(q)

where ``FK_prior`` is a URDF arm's (the nominal or the calibrated URDF; its analytic Jacobian,
docs/design.md §6.4) and ``net`` is any cell's :class:`~dcmik_cli.model.PoseModel`, trained on
``pose_measured − FK_prior(q)``.

**The correction's representation** is the difference of the 9-vectors (docs/design.md §1.3): the
position difference in arm lengths and the differences of the end-effector's z and x axes. For a small
rotation ``δ`` between prior and arm (what a residual is: millimetres and milliradians) an axis ``a``
moves by ``δ × a + O(|δ|²)``, so the axis differences *are* the small rotation vector, to second order
(``|δ|²/2``: 6e-6 rad at 0.2°), while the model stays a sum: its Jacobian is exactly the prior's plus
the network's, the network keeps its nine outputs, and the solvers, which work on the 9-vector,
need no change. The network's output normalisation (``out_mean``/``out_std``, fitted on the
residuals) scales every component to unit variance, so a correction of 1e-3 arm lengths is learned
as well as a pose is. A correction that also re-orthonormalised the axes would buy nothing here: every
consumer re-orthonormalises (:func:`~dcmik_cli.kinematics.pose_to_rotation`).

The checkpoint embeds the prior under ``"prior"`` (plain data: the URDF text, its links, the
representation), so it stays one self-describing file loaded with ``weights_only=True``;
:func:`~dcmik_cli.checkpoint.load_checkpoint` wraps such a network in :class:`ResidualModel`. The
prior's movable joints must be the model arm's, matched by name (any order).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from dcmik_cli.errors import DcmikError

PRIOR_KEY = "prior"
REPRESENTATION = "pose9-difference"


@dataclass(frozen=True)
class Prior:
    """A URDF arm as the kinematic prior of a model arm: joints matched by name, positions in the
    model arm's lengths (``scale``)."""

    arm: Any  # the prior's UrdfArm
    perm: tuple[int, ...]  # model arm column of each prior joint
    scale: float  # the model arm's length (m)

    def _q(self, q: Tensor) -> Tensor:
        return q.to(torch.float64)[..., list(self.perm)]

    def pose9(self, q: Tensor) -> Tensor:
        """The prior's 9-vector pose ``(..., 9)`` in the model arm's lengths, float64, differentiable."""
        from dcmik_cli.kinematics import encode_pose

        R, p = self.arm.end_effector(self._q(q))
        return encode_pose(R, p * (self.arm.scale / self.scale))

    def jacobian(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """``(pose (B, 9), J (B, 9, dof))`` float64 in the model arm's joint order and lengths."""
        pose, J = self.arm.jacobian(self._q(q))
        ratio = self.arm.scale / self.scale
        pose = torch.cat([pose[:, :3] * ratio, pose[:, 3:]], 1)
        J = torch.cat([J[:, :3] * ratio, J[:, 3:]], 1)
        out = torch.zeros_like(J)
        out[:, :, list(self.perm)] = J
        return pose, out

    def to_json(self) -> dict[str, Any]:
        return {
            "kind": "urdf",
            "urdf": self.arm.urdf,
            "ee_link": self.arm.ee_link,
            "base_link": self.arm.base_link,
            "robot": self.arm.robot,
            "representation": REPRESENTATION,
        }


def _prior_of_arm(prior_arm: Any, arm: Any, what: str) -> Prior:
    ours, theirs = list(arm.joint_names), list(prior_arm.joint_names)
    missing = [n for n in ours if n not in theirs]
    extra = [n for n in theirs if n not in ours]
    if missing or extra:
        why = (f"has no joint {', '.join(missing)}" if missing else "") + ("; " if missing and extra else "")
        why += f"moves joint {', '.join(extra)}, which the data's arm lacks" if extra else ""
        raise DcmikError(
            f"{what} (path {prior_arm.base_link} -> {prior_arm.ee_link}) {why}; its joints are matched to "
            f"{arm.name}'s by name: {', '.join(ours)}"
        )
    return Prior(arm=prior_arm, perm=tuple(ours.index(n) for n in theirs), scale=float(arm.scale))


def load_prior(path: str | os.PathLike[str], ee_link: str | None, arm: Any, base_link: str | None = None) -> Prior:
    """``--prior PATH.urdf [--prior-ee-link LINK]`` for a dataset of ``arm``."""
    from dcmik_cli.arms import urdf_arm

    try:
        prior_arm = urdf_arm(path, ee_link=ee_link, base_link=base_link)
    except DcmikError as exc:
        raise DcmikError(f"--prior {path}: {str(exc).replace('--ee-link', '--prior-ee-link')}") from None
    return _prior_of_arm(prior_arm, arm, f"--prior {path}")


def prior_from_json(d: Any, arm: Any, what: str) -> Prior:
    """The prior stored in a checkpoint (checked: plain text, a URDF dcmik reads, the arm's joints)."""
    from dcmik_cli.arms import urdf_arm_from_text
    from dcmik_cli.limits import MAX_URDF_CHARS, check_size

    if not isinstance(d, dict) or d.get("kind") != "urdf" or not isinstance(d.get("urdf"), str):
        raise DcmikError(f"{what}: malformed kinematic prior (no URDF text)")
    if d.get("representation") != REPRESENTATION:
        raise DcmikError(f"{what}: unknown residual representation {d.get('representation')!r}")
    check_size(f"{what}: length of the prior's URDF", len(d["urdf"]), MAX_URDF_CHARS)
    for key in ("ee_link", "base_link"):
        if d.get(key) is not None and not isinstance(d[key], str):
            raise DcmikError(f"{what}: malformed kinematic prior ({key})")
    prior_arm = urdf_arm_from_text(d["urdf"], ee_link=d.get("ee_link"), base_link=d.get("base_link"), source=what)
    return _prior_of_arm(prior_arm, arm, f"{what}: the prior")


def residual_targets(prior: Prior, q: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """``pose − FK_prior(q)`` ``(N, 9)``: what the network of a residual model learns."""
    out = np.empty_like(pose)
    with torch.no_grad():
        for i in range(0, len(q), 65536):  # bounded temporaries on large datasets
            out[i : i + 65536] = pose[i : i + 65536] - prior.pose9(torch.from_numpy(q[i : i + 65536])).numpy()
    return out


class ResidualModel(nn.Module):
    """``q (..., dof) -> FK_prior(q) + net(q)``; ``jacobian`` is the prior's analytic one plus the
    network's. Behaves as a :class:`~dcmik_cli.model.PoseModel` toward the solvers."""

    def __init__(self, net: nn.Module, prior: Prior) -> None:
        super().__init__()
        self.net = net
        self.prior = prior

    @property
    def config(self) -> Any:
        return self.net.config

    def forward(self, q: Tensor) -> Tensor:
        """Pose estimates ``(..., 9)`` in ``q``'s floating dtype; differentiable w.r.t. ``q``."""
        out_dtype = q.dtype if q.is_floating_point() else torch.float32
        return (self.prior.pose9(q) + self.net(q).to(torch.float64)).to(out_dtype)

    def jacobian(self, q: Tensor, mode: str = "auto") -> tuple[Tensor, Tensor]:
        """``(y (N, 9), J (N, 9, dof))`` float64: the network's one-pass Jacobian plus the prior's."""
        y, J = self.net.jacobian(q, mode)
        py, pJ = self.prior.jacobian(q.detach())
        return py + y.to(torch.float64), pJ + J.to(torch.float64)

    def parameter_count(self) -> int:
        return self.net.parameter_count()
