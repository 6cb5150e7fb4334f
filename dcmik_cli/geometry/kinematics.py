"""Batched, differentiable pose maths (docs/design.md §1.3): rotations, the 9-vector pose, pose errors,
and joint angles moved by whole turns (:func:`nearest_equivalent`, which reads an arm's limits). Pure
torch (and one numpy twin), no IO; nothing here computes an arm's kinematics.

It is dcmik's one SO(3) module for tensors: the elementary rotations, Rodrigues' rotation
(:func:`axis_angle_rotation`), the cross-product matrix and its inverse on a matrix's skew part
(:func:`skew`, :func:`skew_vector`) and the exponential (:func:`exp_so3`, with its left Jacobian
:func:`exp_so3_left_jacobian`); the numpy conversions at the boundary (quaternions, roll/pitch/yaw) are
:mod:`dcmik_cli.geometry.units`'.

Every function takes tensors of shape ``(..., k)`` in any float dtype and device and returns tensors of
the same dtype and device, so autograd gives Jacobians and the solvers run batched. The kinematics
themselves belong to each arm kind (:mod:`dcmik_cli.geometry.arms`: ``arm.forward_kinematics(q)``,
``arm.sample_joints(n, rng)``, ...), which builds its poses with :func:`encode_pose`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Protocol

import numpy as np

from dcmik_cli.lazytorch import torch

if TYPE_CHECKING:
    from torch import Tensor

POSE_DIM = 9


class JointRanges(Protocol):
    """What the whole-turn helpers read of an arm (every :class:`~dcmik_cli.geometry.arms.Arm` is one):
    declared here so that pose maths never imports the arms, which build their poses with it."""

    joint_units: Sequence[str]
    lower: Sequence[float]
    upper: Sequence[float]


def rot_x(t: Tensor) -> Tensor:
    c, s, o, z = torch.cos(t), torch.sin(t), torch.ones_like(t), torch.zeros_like(t)
    return torch.stack([o, z, z, z, c, -s, z, s, c], dim=-1).unflatten(-1, (3, 3))


def rot_y(t: Tensor) -> Tensor:
    c, s, o, z = torch.cos(t), torch.sin(t), torch.ones_like(t), torch.zeros_like(t)
    return torch.stack([c, z, s, z, o, z, -s, z, c], dim=-1).unflatten(-1, (3, 3))


def rot_z(t: Tensor) -> Tensor:
    c, s, o, z = torch.cos(t), torch.sin(t), torch.ones_like(t), torch.zeros_like(t)
    return torch.stack([c, -s, z, s, c, z, z, z, o], dim=-1).unflatten(-1, (3, 3))


def axis_angle_rotation(axis: Tensor, angle: Tensor) -> Tensor:
    """Rodrigues' rotation about unit ``axis`` (3,) by ``angle`` (...,), shape ``(..., 3, 3)``."""
    K = skew(axis)
    s = torch.sin(angle)[..., None, None]
    c = torch.cos(angle)[..., None, None]
    eye = torch.eye(3, dtype=axis.dtype, device=axis.device)
    return eye + s * K + (1.0 - c) * (K @ K)


def skew(w: Tensor) -> Tensor:
    """The cross-product matrices ``(..., 3, 3)`` of vectors ``w (..., 3)``: ``skew(w) @ v = w × v``."""
    x, y, z = w.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], -1).unflatten(-1, (3, 3))


def skew_vector(M: Tensor) -> Tensor:
    """``(..., 3)``: the vector ``w`` of the skew part of ``M (..., 3, 3)``, ``(M − Mᵀ) / 2 = skew(w)``;
    for a rotation, ``sin θ`` times its axis (the small-angle logarithm)."""
    return 0.5 * torch.stack(
        [M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], -1
    )


def _exp(omega: Tensor, left_jacobian: bool) -> tuple[Tensor, Tensor | None]:
    """``(Exp(ω), V or None)`` of rotation vectors ``omega (..., 3)``; below ``θ = 1e-4`` the coefficients
    are their Taylor series (the guarded ``θ²`` keeps the other branch finite, and its gradient too)."""
    t2 = (omega * omega).sum(-1)
    small = t2 < 1e-8
    t2s = torch.where(small, torch.ones_like(t2), t2)
    t = torch.sqrt(t2s)
    a = torch.where(small, 1.0 - t2 / 6.0, torch.sin(t) / t)  # sin θ / θ
    b = torch.where(small, 0.5 - t2 / 24.0, (1.0 - torch.cos(t)) / t2s)  # (1 − cos θ) / θ²
    c = torch.where(small, 1.0 / 6.0 - t2 / 120.0, (t - torch.sin(t)) / (t2s * t)) if left_jacobian else None
    K = skew(omega)
    K2 = K @ K
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device)
    R = eye + a[..., None, None] * K + b[..., None, None] * K2
    return R, None if c is None else eye + b[..., None, None] * K + c[..., None, None] * K2


def exp_so3(omega: Tensor) -> Tensor:
    """Rotations ``(..., 3, 3)`` of rotation vectors ``(..., 3)``, smooth (and differentiable) at zero."""
    return _exp(omega, left_jacobian=False)[0]


def exp_so3_left_jacobian(omega: Tensor) -> tuple[Tensor, Tensor]:
    """``(Exp(ω), V)``, each ``(..., 3, 3)``: :func:`exp_so3` and SO(3)'s left Jacobian ``V = I + (1 − cos θ)
    / θ² · K + (θ − sin θ) / θ³ · K²`` (SE(3)'s exponential moves by ``V`` times its translation)."""
    R, V = _exp(omega, left_jacobian=True)
    assert V is not None
    return R, V


def encode_pose(R_base_ee: Tensor, p_base_ee: Tensor) -> Tensor:
    """The 9-vector pose of docs/design.md §1.3: ``[p (3), z axis (3), x axis (3)]``, shape ``(..., 9)``."""
    return torch.cat([p_base_ee, R_base_ee[..., :, 2], R_base_ee[..., :, 0]], dim=-1)


def pose_to_rotation(pose: Tensor) -> Tensor:
    """Rotation matrices ``(..., 3, 3)`` from the z and x axes of poses ``(..., 9)``.

    The axes are re-orthonormalised (z first), so slightly off estimates still give a rotation.
    """
    z = torch.nn.functional.normalize(pose[..., 3:6], dim=-1)
    x = pose[..., 6:9]
    x = torch.nn.functional.normalize(x - (x * z).sum(-1, keepdim=True) * z, dim=-1)
    y = torch.linalg.cross(z, x)
    return torch.stack([x, y, z], dim=-1)


def pose_errors(pose: Tensor, target: Tensor, target_rotation: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """``(pos_err, rot_err)``, each ``(...,)``: Euclidean position error in arm lengths and the
    geodesic angle between the two orientations in radians (docs/design.md §1.3). ``target_rotation``:
    ``pose_to_rotation(target)`` where the caller keeps it (a solve's targets do not change)."""
    pos_err = torch.linalg.vector_norm(pose[..., :3] - target[..., :3], dim=-1)
    # 2 asin(|R1 - R2|_F / sqrt 8) is the geodesic angle and, unlike acos of the trace, exact near 0.
    Rz = pose_to_rotation(target) if target_rotation is None else target_rotation
    diff = torch.linalg.matrix_norm(pose_to_rotation(pose) - Rz)
    rot_err = 2.0 * torch.asin(torch.clamp(diff / math.sqrt(8.0), max=1.0))
    return pos_err, rot_err


TURN = 2.0 * math.pi


def full_turn_joints(arm: JointRanges) -> tuple[bool, ...]:
    """Per joint, whether it is revolute with a range of a full turn or more (``upper - lower ≥ 2π``)."""
    return tuple(
        unit == "rad" and h - l >= TURN - 1e-9 for unit, l, h in zip(arm.joint_units, arm.lower, arm.upper, strict=True)
    )


def nearest_equivalent(arm: JointRanges, q: Tensor, reference: Tensor) -> Tensor:
    """``q (..., dof)`` with every revolute joint whose range spans a full turn (``upper - lower ≥ 2π``)
    moved by whole turns to the equivalent angle within its limits nearest ``reference (..., dof)``.

    A joint at ``q + 2πk`` puts every link where ``q`` does, so the pose is unchanged; a UR5's ±2π
    joints would otherwise come back as whatever value the search wandered to (+5.5 rad where -0.8
    rad is the same pose). Prismatic joints and joints of a smaller range are returned as they are.
    """
    mask = full_turn_joints(arm)
    if not any(mask):
        return q
    lo = torch.tensor(arm.lower, dtype=q.dtype, device=q.device)
    hi = torch.tensor(arm.upper, dtype=q.dtype, device=q.device)
    turns = torch.tensor(mask, dtype=torch.bool, device=q.device)
    ref = reference.to(dtype=q.dtype, device=q.device).expand_as(q)
    c = q + TURN * torch.round((ref - q) / TURN)  # the nearest equivalent of all
    # outside the limits: the fewest whole turns back inside (a range of 2π or more has room)
    c = c - TURN * torch.ceil(torch.clamp(c - hi, min=0) / TURN) + TURN * torch.ceil(torch.clamp(lo - c, min=0) / TURN)
    inside = (c >= lo - 1e-9) & (c <= hi + 1e-9)
    c = torch.minimum(torch.maximum(c, lo), hi)  # rounding of a value at a limit
    return torch.where(turns & inside, c, q)


def nearest_equivalent_array(arm: JointRanges, q: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """:func:`nearest_equivalent` on float64 numpy arrays, operation for operation (the same bits)."""
    mask = np.asarray(full_turn_joints(arm), dtype=bool)
    if not mask.any():
        return q
    lo, hi = np.asarray(arm.lower, dtype=np.float64), np.asarray(arm.upper, dtype=np.float64)
    ref = np.broadcast_to(np.asarray(reference, dtype=np.float64), q.shape)
    c = q + TURN * np.round((ref - q) / TURN)  # numpy and torch both round half to even
    c = c - TURN * np.ceil(np.maximum(c - hi, 0) / TURN) + TURN * np.ceil(np.maximum(lo - c, 0) / TURN)
    inside = (c >= lo - 1e-9) & (c <= hi + 1e-9)
    c = np.minimum(np.maximum(c, lo), hi)
    return np.where(mask & inside, c, q)
