"""A learned residual over a kinematic prior (``dcmik train --prior PRIOR.urdf``).

The model's pose is the prior's forward kinematics composed with a learned correction, and its
Jacobian the prior's analytic one plus the correction's::

    p(q) = p_prior(q) + Δp(q)      a(q) = a_prior(q) + δ(q) × a_prior(q)   (a: the z and x axes)

where the prior is a URDF arm's (the nominal or the calibrated URDF; its analytic Jacobian,
docs/design.md §6.4) and ``(Δp, δ) = net(q)[:6]`` is any cell's :class:`~dcmik_cli.learning.model.PoseModel`,
trained on the measured pose's difference from the prior's: the position difference ``Δp`` (arm
lengths) and the **rotation vector** ``δ = log(R_meas · R_priorᵀ)`` (radians, base frame).

**Why this representation.** A joint that misses its command by ``e_j(q)`` turns the end effector by
``e_j`` about that joint's axis: the rotation vector is a sum of such terms, a smooth function of ``q``.
The differences of the 9-vector's axes are that vector crossed with the end-effector's axes: a product
with a factor that turns with every joint, a harder function to learn (on the Panda of ``make realarm``
with transmission and compliance error, a network trained on the axis differences left 2.6 of the
calibrated URDF's 3.5 mrad of rotation error). The correction is applied to
first order (``a + δ × a``): for a residual of milliradians the frame it gives differs from
``Exp(δ)·R_prior`` by ``|δ|²/2`` (6e-6 rad at 0.2°), every consumer re-orthonormalises the axes
(:func:`~dcmik_cli.geometry.kinematics.pose_to_rotation`), and the Jacobian stays exact and cheap:
``J_a = (I + [δ]×) J_a,prior − [a_prior]× J_δ``. The network keeps its nine outputs (the last three are
trained to zero and unused), so every cell and the solvers need no change; its output normalisation
(``out_mean``/``out_std``, fitted on the residuals) scales each component to unit variance.

The checkpoint embeds the prior under ``"prior"`` (plain data: the URDF text, its links, the
representation), so it stays one self-describing file loaded with ``weights_only=True``;
:func:`~dcmik_cli.learning.checkpoint.load_checkpoint` wraps such a network in :class:`ResidualModel`. The
prior's movable joints must be the model arm's, matched by name (any order).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from dcmik_cli.errors import DcmikError, name_mismatch, ref, rename
from dcmik_cli.geometry.kinematics import skew
from dcmik_cli.limits import check_fits

PRIOR_KEY = "prior"
REPRESENTATION = "position-and-rotation-vector"


@dataclass(frozen=True)
class Prior:
    """A URDF arm as the kinematic prior of a model arm: joints matched by name, positions in the
    model arm's lengths (``scale``)."""

    arm: Any  # the prior's UrdfArm
    perm: tuple[int, ...]  # model arm column of each prior joint
    scale: float  # the model arm's length (m)

    def _q(self, q: Tensor) -> Tensor:
        return q.to(torch.float64)[..., list(self.perm)]

    def check_data(self, q: np.ndarray, pose: np.ndarray, data_arm: Any, what: str) -> None:
        """:func:`check_data_fits_prior` of a dataset's ``q`` and ``pose`` (its ``data_arm``'s lengths)."""
        check_data_fits_prior(self, q, pose, data_arm, what)

    def pose9(self, q: Tensor) -> Tensor:
        """The prior's 9-vector pose ``(..., 9)`` in the model arm's lengths, float64, differentiable."""
        from dcmik_cli.geometry.kinematics import encode_pose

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
        from dcmik_cli.geometry.arms.urdf import urdf_digest

        d = {
            "kind": "urdf",
            "urdf": self.arm.urdf,
            "ee_link": self.arm.ee_link,
            "base_link": self.arm.base_link,
            "robot": self.arm.robot,
            "representation": REPRESENTATION,
            "urdf_sha256": urdf_digest(self.arm.urdf),
        }
        terms = self.arm.json_fields().get("terms")
        if terms is not None:  # a calibrated arm (calibrate --out X.json): its joints' terms travel too
            d["terms"] = terms
        return d


def _prior_of_arm(prior_arm: Any, arm: Any, what: str) -> Prior:
    ours, theirs = list(arm.joint_names), list(prior_arm.joint_names)
    why = name_mismatch(ours, theirs, "has no joint {}", "moves joint {}, which the data's arm lacks")
    if why:
        raise DcmikError(
            f"{what} (path {prior_arm.base_link} -> {prior_arm.ee_link}) {why}; its joints are matched to "
            f"{arm.name}'s by name: {', '.join(ours)}"
        )
    return Prior(arm=prior_arm, perm=tuple(ours.index(n) for n in theirs), scale=float(arm.scale))


def check_data_fits_prior(prior: Prior, q: np.ndarray, pose: np.ndarray, data_arm: Any, what: str) -> None:
    """Refuse data that is not in the prior's units (``train --prior``): a joint value beyond the prior's
    limits (degrees for radians; a continuous joint has none), or a measured point beyond the prior's
    reach (millimetres for metres). Trained on, either gave a model half a metre off with no word."""
    specs = getattr(prior.arm, "joint_specs", None)
    lo, hi = prior.arm.limits()
    bounded = np.array([s.type != "continuous" for s in specs]) if specs is not None else np.ones(len(lo), bool)
    travel = 0.0
    if specs is not None:
        travel = sum(max(abs(a), abs(b)) for s, a, b in zip(specs, lo, hi, strict=True) if s.type == "prismatic")
    units = list(getattr(prior.arm, "joint_units", ["rad"] * len(lo)))
    cols = np.asarray(q, dtype=np.float64)[:, list(prior.perm)]  # the prior's joint order
    limits = (list(prior.arm.joint_names), lo, hi, bounded, units)
    check_fits(cols, limits, float(prior.arm.scale) + travel, pose, float(data_arm.scale), what)


def load_prior(path: str | os.PathLike[str], ee_link: str | None, arm: Any, base_link: str | None = None) -> Prior:
    """``--prior PATH.urdf [--prior-ee-link LINK]`` for a dataset of ``arm``; a soft arm's spec (``SPEC.json``)
    is its PCC model (:mod:`dcmik_cli.learning.soft_prior`)."""
    from dcmik_cli.geometry.arms import urdf_arm
    from dcmik_cli.geometry.soft_spec import is_soft_spec_file

    if is_soft_spec_file(path):
        from dcmik_cli.learning.soft_prior import load_pcc_prior

        if ee_link is not None:
            raise DcmikError(f"{ref('prior_ee_link')} applies to a prior URDF only, not the soft arm spec {path}")
        return load_pcc_prior(path, arm, f"{ref('prior')} {path}", REPRESENTATION)  # type: ignore[return-value]

    try:
        prior_arm = urdf_arm(path, ee_link=ee_link, base_link=base_link)
    except DcmikError as exc:
        raise DcmikError(f"{ref('prior')} {path}: {rename(exc.template, 'ee_link', 'prior_ee_link')}") from None
    return _prior_of_arm(prior_arm, arm, f"{ref('prior')} {path}")


def prior_of_run(config: Any, arm: Any, init: Any) -> Any:
    """The kinematic prior of a new training run (a ``TrainConfig``): ``config.prior``'s URDF, or the
    ``init_from`` model's own; a model of whole poses cannot be fine-tuned into a residual (its outputs
    mean something else)."""
    from dcmik_cli.errors import FieldError

    init_prior = getattr(init.model, "prior", None) if init is not None else None
    if config.prior is None:
        if config.prior_ee_link is not None:
            raise FieldError("prior_ee_link", f"applies to a prior URDF only (give {ref('prior')})")
        if getattr(config, "residual_shrink", None) is not None and init_prior is None:
            raise FieldError("residual_shrink", f"applies to a residual only (give {ref('prior')})")
        return init_prior
    if init is not None and init_prior is None:
        raise DcmikError(
            f"{ref('init_from')} {config.init_from} models whole poses, not a residual over a prior; train the "
            f"residual from scratch (drop {ref('init_from')})"
        )
    return load_prior(config.prior, config.prior_ee_link, arm)


def residual_arm(arm: Any, prior: Any) -> tuple[Any, Any]:
    """``(model arm, prior)`` of a residual trained on ``arm``'s data: a measured arm (named after its
    file, its length the farthest measured point or ``--arm-length``) becomes one with the same joints
    and limits and the URDF prior's **name and reach** (its arm length, the sum of its joint offsets), the
    prior rescaled into it; any other arm or prior is returned as it is."""
    from dataclasses import replace

    if not isinstance(prior, Prior) or getattr(arm, "kind", None) != "measured":
        return arm, prior
    from dcmik_cli.geometry.arms.measured import measured_arm

    model_arm = measured_arm(arm.joint_names, arm.lower, arm.upper, float(prior.arm.scale), label=prior.arm.name)
    return model_arm, replace(prior, scale=model_arm.scale)


def in_arm_lengths(pose: np.ndarray, data_arm: Any, arm: Any) -> np.ndarray:
    """A dataset's 9-vector poses of ``data_arm`` in ``arm``'s lengths (itself when they are the same)."""
    if float(data_arm.scale) == float(arm.scale):
        return pose
    out = pose.copy()
    out[:, :3] *= float(data_arm.scale) / float(arm.scale)
    return out


def prior_from_json(d: Any, arm: Any, what: str) -> Prior:
    """The prior stored in a checkpoint (checked: plain text, a URDF dcmik reads, the arm's joints)."""
    from dcmik_cli.geometry.arms import urdf_arm_from_text
    from dcmik_cli.geometry.arms.urdf import check_urdf_digest
    from dcmik_cli.limits import MAX_URDF_CHARS, check_size

    if isinstance(d, dict) and d.get("kind") == "pcc" and d.get("representation") == REPRESENTATION:
        from dcmik_cli.learning.soft_prior import pcc_prior_from_json

        return pcc_prior_from_json(d, arm, what, REPRESENTATION)  # type: ignore[return-value]
    if not isinstance(d, dict) or d.get("kind") != "urdf" or not isinstance(d.get("urdf"), str):
        raise DcmikError(f"{what}: malformed kinematic prior (no URDF text)")
    if d.get("representation") != REPRESENTATION:
        raise DcmikError(f"{what}: unknown residual representation {d.get('representation')!r}")
    check_size(f"{what}: length of the prior's URDF", len(d["urdf"]), MAX_URDF_CHARS)
    check_urdf_digest(d, what, "the prior's URDF")
    for key in ("ee_link", "base_link"):
        if d.get(key) is not None and not isinstance(d[key], str):
            raise DcmikError(f"{what}: malformed kinematic prior ({key})")
    prior_arm = urdf_arm_from_text(d["urdf"], ee_link=d.get("ee_link"), base_link=d.get("base_link"), source=what)
    if "terms" in d:
        from dcmik_cli.geometry.arms.calibrated import with_terms

        prior_arm = with_terms(prior_arm, d["terms"], f"{what}: the prior's joint terms")
    return _prior_of_arm(prior_arm, arm, f"{what}: the prior")


def compose(prior: Tensor, correction: Tensor) -> Tensor:
    """The model pose ``(..., 9)``: ``prior (..., 9)`` moved by ``Δp`` and turned by ``δ`` (first order),
    ``correction (..., ≥ 6)`` = ``[Δp, δ, ...]``."""
    dp, delta = correction[..., :3], correction[..., 3:6]
    z, x = prior[..., 3:6], prior[..., 6:9]
    return torch.cat([prior[..., :3] + dp, z + torch.linalg.cross(delta, z), x + torch.linalg.cross(delta, x)], -1)


def residual_targets(prior: Prior, q: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """``(N, 9)``: what the network of a residual model learns, ``[Δp, δ, 0, 0, 0]`` with ``δ`` the
    rotation vector of ``R_meas · R_priorᵀ`` (base frame)."""
    from dcmik_cli.geometry.kinematics import pose_to_rotation
    from dcmik_cli.geometry.units import matrix_to_quat

    out = np.zeros_like(pose)
    for i in range(0, len(q), 65536):  # bounded temporaries on large datasets
        with torch.no_grad():
            ref = prior.pose9(torch.from_numpy(q[i : i + 65536]))
            M = pose_to_rotation(torch.from_numpy(pose[i : i + 65536])) @ pose_to_rotation(ref).transpose(-1, -2)
        quat = matrix_to_quat(M.numpy())  # w > 0: the short way round
        v, w = quat[:, :3], quat[:, 3:]
        sin_half = np.linalg.norm(v, axis=1, keepdims=True)
        scale = np.where(sin_half > 1e-12, 2.0 * np.arctan2(sin_half, w) / np.maximum(sin_half, 1e-300), 2.0)
        out[i : i + 65536, :3] = pose[i : i + 65536, :3] - ref[:, :3].numpy()
        out[i : i + 65536, 3:6] = v * scale
    return out


class ResidualModel(nn.Module):
    """``q (..., dof) ->`` the prior's pose corrected by ``net(q)`` (:func:`compose`); ``jacobian`` is the
    prior's analytic one plus the correction's. Behaves as a :class:`~dcmik_cli.learning.model.PoseModel` toward
    the solvers."""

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
        return compose(self.prior.pose9(q), self.net(q).to(torch.float64)).to(out_dtype)

    def jacobian(self, q: Tensor, mode: str = "auto") -> tuple[Tensor, Tensor]:
        """``(y (N, 9), J (N, 9, dof))`` float64: the prior's analytic Jacobian plus the correction's,
        from the network's one-pass Jacobian (chain rule of :func:`compose`)."""
        y, J = self.net.jacobian(q, mode)
        y, J = y.to(torch.float64), J.to(torch.float64)
        py, pJ = self.prior.jacobian(q.detach())
        delta, J_delta = y[:, 3:6], J[:, 3:6]
        turn = torch.eye(3, dtype=y.dtype, device=y.device) + skew(delta)  # (N, 3, 3)
        rows = [pJ[:, :3] + J[:, :3]]
        for k in (3, 6):  # the z and x axes
            rows.append(turn @ pJ[:, k : k + 3] - skew(py[:, k : k + 3]) @ J_delta)
        return compose(py, y), torch.cat(rows, 1)

    def parameter_count(self) -> int:
        return self.net.parameter_count()
