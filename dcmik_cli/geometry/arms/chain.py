"""The paper's arm: a chain of universal joints (docs/design.md §1.1).

``joints`` universal joints, each ``Rz(a)·Ry(b)·Rx(c)`` with limits ±45°, ±90°, ±90°, followed by a
segment of length ``1 / joints`` along the joint frame's z axis; the whole arm has length 1, so its
unit *is* the arm length (``scale = 1``). Three joint values per recurrent step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from dcmik_cli.errors import DcmikError, FieldError
from dcmik_cli.geometry.arms.base import Arm, geometric_jacobian, register_arm_kind
from dcmik_cli.geometry.kinematics import rot_x, rot_y, rot_z
from dcmik_cli.kernels import fastkin
from dcmik_cli.lazytorch import torch
from dcmik_cli.limits import MAX_JOINTS, check_size

if TYPE_CHECKING:
    from torch import Tensor

CHAIN_LIMITS = ((-math.pi / 4, math.pi / 4), (-math.pi / 2, math.pi / 2), (-math.pi / 2, math.pi / 2))


@register_arm_kind
@dataclass(frozen=True, kw_only=True)
class ChainArm(Arm):
    """``joints`` universal joints; ``dof = 3 * joints``."""

    kind = "chain"
    step_width = 3
    stands_on_floor = False
    unit = "arm lengths"  # the chain has length 1: its unit is the arm length

    joints: int

    @property
    def name(self) -> str:
        return f"chain{self.joints}"

    def frames(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """``(R (..., n, 3, 3), p (..., n, 3))``: frame ``j`` is the tip of segment ``j``."""
        n = self.steps
        angles = q.unflatten(-1, (n, 3))
        R_local = rot_z(angles[..., 0]) @ rot_y(angles[..., 1]) @ rot_x(angles[..., 2])  # (..., n, 3, 3)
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

    def serial_chain(self) -> np.ndarray:
        # joint j's Rz(a)·Ry(b)·Rx(c) as three revolute joints about z, y, x; each segment's 1/n along
        # the new z axis is the next joint's constant transform (and the tail's)
        n, dof = self.steps, self.dof
        T_prev = np.tile(np.eye(4), (dof, 1, 1))
        T_prev[3::3, 2, 3] = 1.0 / n
        axes = np.tile(np.eye(3)[[2, 1, 0]], (n, 1))
        tail = np.eye(4)
        tail[2, 3] = 1.0 / n
        return fastkin.chain_from_transforms(T_prev, axes, np.zeros(dof, dtype=bool), tail, 1.0)

    def jacobian(self, q: Tensor) -> tuple[Tensor, Tensor]:
        q = q.to(torch.float64)
        fast = fastkin.fk_jac(self, q)  # compiled where it can (fastkin.py), the same to rounding
        if fast is not None:
            return fast
        B, dof = q.shape
        R, p = self.frames(q)  # (B, n, 3, 3), (B, n, 3): frame after every joint
        n = self.steps
        eye = torch.eye(3, dtype=q.dtype, device=q.device).expand(B, 1, 3, 3)
        R_prev = torch.cat([eye, R[:, :-1]], dim=1)
        origin = torch.cat([torch.zeros_like(p[:, :1]), p[:, :-1]], dim=1)  # (B, n, 3)
        a = q.view(B, n, 3)[..., 0]
        # the three axes of joint j in the world: z of the previous frame, y after Rz(a), x of frame j
        local_y = torch.stack([-torch.sin(a), torch.cos(a), torch.zeros_like(a)], dim=-1)
        w_a = R_prev[..., :, 2]
        w_b = (R_prev @ local_y[..., None])[..., 0]
        w_c = R[..., :, 0]
        omega = torch.stack([w_a, w_b, w_c], dim=2).reshape(B, dof, 3)
        prismatic = torch.zeros(dof, dtype=torch.bool, device=q.device)
        return geometric_jacobian(omega, origin.repeat_interleave(3, dim=1), prismatic, R[:, -1], p[:, -1], 1.0)

    @property
    def joint_types(self) -> tuple[str, ...]:
        return tuple("universal (" + "zyx"[i % 3] + ")" for i in range(self.dof))

    def describe(self) -> list[tuple[str, Any]]:
        return [
            ("joints", f"{self.joints} universal"),
            ("dof", self.dof),
            ("arm length", "1 (the unit: positions are in arm lengths)"),
        ]

    def json_fields(self) -> dict[str, Any]:
        return {"joints": self.joints}

    @classmethod
    def from_json_fields(cls, d: dict[str, Any]) -> Arm:
        return chain_arm(int(d["joints"]))

    @classmethod
    def check_json_fields(cls, d: dict[str, Any], dof: int, what: str) -> None:
        joints = check_size(f"{what}: arm field 'joints'", d.get("joints"), MAX_JOINTS)
        if dof != 3 * joints:
            raise DcmikError(f"{what}: arm field 'dof' is {dof}, but a {joints}-joint chain has {3 * joints}")


def chain_arm(joints: int, angle_scale: float = 1.0) -> ChainArm:
    """The universal-joint chain with ``joints`` joints and ``3 * joints`` values."""
    if isinstance(joints, bool) or int(joints) != joints or joints < 1:
        raise FieldError("chain", f"must be at least 1, got {joints}")
    joints = int(joints)
    if joints > MAX_JOINTS:
        raise FieldError("chain", f"is {joints:,} joints, more than the {MAX_JOINTS:,} dcmik accepts")
    lower = tuple(lim[0] for _ in range(joints) for lim in CHAIN_LIMITS)
    upper = tuple(lim[1] for _ in range(joints) for lim in CHAIN_LIMITS)
    names = tuple(f"j{j}_{axis}" for j in range(joints) for axis in ("a", "b", "c"))
    arm = ChainArm(dof=3 * joints, joint_names=names, lower=lower, upper=upper, scale=1.0, joints=joints)
    return arm if angle_scale == 1.0 else arm.with_angle_scale(angle_scale)  # type: ignore[return-value]
