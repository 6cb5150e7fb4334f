"""The walk of a serial chain of revolute and prismatic joints (docs/design.md §1.2, §1.6): one batched,
differentiable primitive under every such chain's frames — :class:`~dcmik_cli.geometry.arms.urdf.UrdfArm`'s
(constants from the URDF, shared by every row) and the calibration chain's
(:class:`~dcmik_cli.calibration.calibrate.CalibrationChain`: constants that are differentiable
functions of the calibration parameters, shared or one set per row).

A chain is its movable joints ``0 .. dof − 1``, each with a constant origin ``T_j = [R_j | t_j]`` (the
transform from the previous joint's moving frame, or the base, to this joint's frame, the fixed joints
in between folded in) and an axis, then a constant tail ``[R_tail | t_tail]`` to the end frame. The frame
after joint ``j`` at ``q_j``:

- revolute: ``R ← R · (A_j + sin q_j · B_j + (1 − cos q_j) · C_j)``, the origin's rotation folded into
  Rodrigues' formula once (:func:`fold_revolute`: ``A = R_j``, ``B = R_j·K``, ``C = R_j·K²``, ``K`` the
  axis' cross-product matrix), one product per joint and row;
- prismatic: ``R ← R · R_j``, ``p ← p + q_j · R · axis_j`` (the axis as written, not normalised);

with ``p ← p + R · t_j`` first for both. Every constant is either shared, ``(dof, ...)``, or one per
row, ``(..., dof, ...)`` broadcasting against the joints' batch ``(...)``. Pure torch, no IO, no cache:
the callers keep their constants (an arm per dtype and device, a fit per parameter vector).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from dcmik_cli.geometry.kinematics import skew
from dcmik_cli.lazytorch import torch

if TYPE_CHECKING:
    from torch import Tensor


def fold_revolute(rotations: Tensor, axes: Tensor) -> Tensor:
    """``(..., dof, 3, 3, 3)``: per joint ``[A, B, C] = [R, R·K, R·K²]`` of the origin rotations
    ``rotations (..., dof, 3, 3)`` and unit axes ``axes (dof, 3)`` (``K = skew(axis)``), so that
    ``R · Rot(axis, θ) = A + sin θ · B + (1 − cos θ) · C``. Differentiable in both."""
    K = skew(axes)
    B = rotations @ K
    return torch.stack([rotations, B, B @ K], -3)


@dataclass(frozen=True)
class FoldedChain:
    """The constants of a serial chain's walk, shared (no leading batch) or one set per row.

    ``rotations (..., dof, 3, 3)`` and ``translations (..., dof, 3)``: every movable joint's origin
    (its rotation is read for prismatic joints; a revolute joint's is in ``folded``);
    ``folded (..., dof, 3, 3, 3)``: :func:`fold_revolute` (read for revolute joints only); ``axes
    (dof, 3)``; ``prismatic``: per joint, whether it slides; ``tail_rotation (..., 3, 3)``,
    ``tail_translation (..., 3)``: the fixed transform after the last movable joint."""

    rotations: Tensor
    translations: Tensor
    folded: Tensor
    axes: Tensor
    prismatic: tuple[bool, ...]
    tail_rotation: Tensor
    tail_translation: Tensor


def folded_chain(
    rotations: Tensor,
    translations: Tensor,
    axes: Tensor,
    prismatic: Sequence[bool],
    tail_rotation: Tensor,
    tail_translation: Tensor,
) -> FoldedChain:
    """The :class:`FoldedChain` of origins ``rotations (..., dof, 3, 3)``, ``translations (..., dof, 3)``,
    axes ``(dof, 3)`` (unit for revolute joints) and a tail; differentiable in every tensor."""
    return FoldedChain(
        rotations,
        translations,
        fold_revolute(rotations, axes),
        axes,
        tuple(bool(b) for b in prismatic),
        tail_rotation,
        tail_translation,
    )


def walk_chain(chain: FoldedChain, q: Tensor, keep: bool) -> tuple[list[Tensor], list[Tensor]]:
    """``(rotations, positions)``: lists of ``(..., 3, 3)`` and ``(..., 3)`` tensors, the frames after
    every movable joint and then the end frame (``dof + 1`` entries), or with ``keep`` false the end
    frame alone (one entry), for joints ``q (..., dof)`` (metres and radians) in the chain's units and
    ``q``'s dtype. Differentiable in ``q`` and in every constant of ``chain``."""
    batch = q.shape[:-1]
    R = torch.eye(3, dtype=q.dtype, device=q.device).expand(*batch, 3, 3)
    p = torch.zeros(*batch, 3, dtype=q.dtype, device=q.device)
    rotations, positions = [], []
    for i, prismatic in enumerate(chain.prismatic):
        p = p + (R @ chain.translations[..., i, :, None])[..., 0]
        if prismatic:
            R = R @ chain.rotations[..., i, :, :]
            p = p + q[..., i, None] * (R @ chain.axes[i, :, None])[..., 0]
        else:
            A, B, C = chain.folded[..., i, :, :, :].unbind(-3)
            angle = q[..., i, None, None]
            R = R @ (A + torch.sin(angle) * B + (1.0 - torch.cos(angle)) * C)
        if keep:
            rotations.append(R)
            positions.append(p)
    p = p + (R @ chain.tail_translation[..., :, None])[..., 0]
    R = R @ chain.tail_rotation
    rotations.append(R)
    positions.append(p)
    return rotations, positions
