"""Batched, differentiable forward kinematics and pose errors (DESIGN §1.1–§1.3). Pure torch, no IO.

Every function takes joint values ``q`` of shape ``(..., dof)`` in any float dtype and device and
returns tensors of the same dtype and device, so autograd gives Jacobians and the solvers run batched.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from dcmik_cli.arms import Arm
from dcmik_cli.errors import DcmikError

POSE_DIM = 9


def _rot_x(t: Tensor) -> Tensor:
    c, s, o, z = torch.cos(t), torch.sin(t), torch.ones_like(t), torch.zeros_like(t)
    return torch.stack([o, z, z, z, c, -s, z, s, c], dim=-1).unflatten(-1, (3, 3))


def _rot_y(t: Tensor) -> Tensor:
    c, s, o, z = torch.cos(t), torch.sin(t), torch.ones_like(t), torch.zeros_like(t)
    return torch.stack([c, z, s, z, o, z, -s, z, c], dim=-1).unflatten(-1, (3, 3))


def _rot_z(t: Tensor) -> Tensor:
    c, s, o, z = torch.cos(t), torch.sin(t), torch.ones_like(t), torch.zeros_like(t)
    return torch.stack([c, -s, z, s, c, z, z, z, o], dim=-1).unflatten(-1, (3, 3))


def axis_angle_rotation(axis: Tensor, angle: Tensor) -> Tensor:
    """Rodrigues' rotation about unit ``axis`` (3,) by ``angle`` (...,), shape ``(..., 3, 3)``."""
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero]).reshape(3, 3)
    s = torch.sin(angle)[..., None, None]
    c = torch.cos(angle)[..., None, None]
    eye = torch.eye(3, dtype=axis.dtype, device=axis.device)
    return eye + s * K + (1.0 - c) * (K @ K)


def chain_frames(arm: Arm, q: Tensor) -> tuple[Tensor, Tensor]:
    """Frames of a universal-joint chain after every joint.

    Returns ``(R_base_joint (..., n, 3, 3), p_base_joint (..., n, 3))``: frame ``j`` is the tip of
    segment ``j`` (DESIGN §1.1), unscaled (the chain has length 1 and ``scale = 1``).
    """
    n = arm.steps
    angles = q.unflatten(-1, (n, 3))
    R_local = _rot_z(angles[..., 0]) @ _rot_y(angles[..., 1]) @ _rot_x(angles[..., 2])  # (..., n, 3, 3)
    seg = 1.0 / n
    R = R_local[..., 0, :, :]
    p = seg * R[..., :, 2]
    rotations, positions = [R], [p]
    for j in range(1, n):
        R = R @ R_local[..., j, :, :]
        p = p + seg * R[..., :, 2]
        rotations.append(R)
        positions.append(p)
    return torch.stack(rotations, dim=-3), torch.stack(positions, dim=-2)


def _urdf_constants(arm: Arm, dtype: torch.dtype, device: torch.device) -> tuple[Tensor, Tensor, Tensor]:
    T_prev = torch.tensor([s.T_prev_joint for s in arm.joint_specs], dtype=dtype, device=device)
    axes = torch.tensor([s.axis for s in arm.joint_specs], dtype=dtype, device=device)
    T_tail = torch.tensor(arm.T_last_ee, dtype=dtype, device=device)
    return T_prev, axes, T_tail


def urdf_frames(arm: Arm, q: Tensor) -> tuple[Tensor, Tensor]:
    """Frames of a URDF arm after every movable joint and at the end effector.

    Returns ``(R_base_frame (..., dof + 1, 3, 3), p_base_frame (..., dof + 1, 3))`` in metres; the last
    entry is the end-effector link frame.
    """
    T_prev, axes, T_tail = _urdf_constants(arm, q.dtype, q.device)
    batch = q.shape[:-1]
    R = torch.eye(3, dtype=q.dtype, device=q.device).expand(*batch, 3, 3)
    p = torch.zeros(*batch, 3, dtype=q.dtype, device=q.device)
    rotations, positions = [], []
    for i, spec in enumerate(arm.joint_specs):
        p = p + (R @ T_prev[i, :3, 3, None])[..., 0]
        R = R @ T_prev[i, :3, :3]
        if spec.type == "prismatic":
            p = p + q[..., i, None] * (R @ axes[i, :, None])[..., 0]
        else:
            R = R @ axis_angle_rotation(axes[i], q[..., i])
        rotations.append(R)
        positions.append(p)
    p = p + (R @ T_tail[:3, 3, None])[..., 0]
    R = R @ T_tail[:3, :3]
    rotations.append(R)
    positions.append(p)
    return torch.stack(rotations, dim=-3), torch.stack(positions, dim=-2)


def check_q(arm: Arm, q: Tensor) -> None:
    if q.shape[-1] != arm.dof:
        raise DcmikError(f"joint vectors have width {q.shape[-1]}, the arm has {arm.dof} values")


def joint_positions(arm: Arm, q: Tensor) -> Tensor:
    """Positions of the base and of every joint frame in arm lengths, ``(..., K, 3)`` (for figures)."""
    check_q(arm, q)
    _, p = chain_frames(arm, q) if arm.kind == "chain" else urdf_frames(arm, q)
    base = torch.zeros_like(p[..., :1, :])
    return torch.cat([base, p], dim=-2) / arm.scale


def end_effector(arm: Arm, q: Tensor) -> tuple[Tensor, Tensor]:
    """``(R_base_ee (..., 3, 3), p_base_ee (..., 3))``, the position in arm lengths."""
    check_q(arm, q)
    R, p = chain_frames(arm, q) if arm.kind == "chain" else urdf_frames(arm, q)
    return R[..., -1, :, :], p[..., -1, :] / arm.scale


def encode_pose(R_base_ee: Tensor, p_base_ee: Tensor) -> Tensor:
    """The 9-vector pose of DESIGN §1.3: ``[p (3), z axis (3), x axis (3)]``, shape ``(..., 9)``."""
    return torch.cat([p_base_ee, R_base_ee[..., :, 2], R_base_ee[..., :, 0]], dim=-1)


def forward_kinematics(arm: Arm, q: Tensor) -> Tensor:
    """The true pose of joint values ``q (..., dof)`` as the 9-vector of DESIGN §1.3, ``(..., 9)``."""
    R, p = end_effector(arm, q)
    return encode_pose(R, p)


def pose_to_rotation(pose: Tensor) -> Tensor:
    """Rotation matrices ``(..., 3, 3)`` from the z and x axes of poses ``(..., 9)``.

    The axes are re-orthonormalised (z first), so slightly off estimates still give a rotation.
    """
    z = torch.nn.functional.normalize(pose[..., 3:6], dim=-1)
    x = pose[..., 6:9]
    x = torch.nn.functional.normalize(x - (x * z).sum(-1, keepdim=True) * z, dim=-1)
    y = torch.linalg.cross(z, x)
    return torch.stack([x, y, z], dim=-1)


def pose_errors(pose: Tensor, target: Tensor) -> tuple[Tensor, Tensor]:
    """``(pos_err, rot_err)``, each ``(...,)``: Euclidean position error in arm lengths and the
    geodesic angle between the two orientations in radians (DESIGN §1.3)."""
    pos_err = torch.linalg.vector_norm(pose[..., :3] - target[..., :3], dim=-1)
    # 2 asin(|R1 - R2|_F / sqrt 8) is the geodesic angle and, unlike acos of the trace, exact near 0.
    diff = torch.linalg.matrix_norm(pose_to_rotation(pose) - pose_to_rotation(target))
    rot_err = 2.0 * torch.asin(torch.clamp(diff / math.sqrt(8.0), max=1.0))
    return pos_err, rot_err


def sample_joints(arm: Arm, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` joint vectors drawn uniformly within the limits, float64 ``(n, dof)``.

    Consecutive calls on one generator draw the same stream as one large call, so chunked dataset
    generation gives the same bytes whatever the chunk size.
    """
    lo, hi = arm.limits()
    u = rng.random((n, arm.dof))
    return lo + u * (hi - lo)


def clamp_to_limits(arm: Arm, q: Tensor) -> Tensor:
    """Project ``q (..., dof)`` onto the joint limits."""
    lo = torch.tensor(arm.lower, dtype=q.dtype, device=q.device)
    hi = torch.tensor(arm.upper, dtype=q.dtype, device=q.device)
    return torch.minimum(torch.maximum(q, lo), hi)
