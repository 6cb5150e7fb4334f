"""The solver's default start and the arm measures it rests on: the velocity Jacobian and
the manipulability. Pure torch and numpy on an arm's own kinematics (``arm.jacobian``, or the plain compiled library's
without torch: :func:`manipulability_array`); no IO.

The middle of the limits is the paper's start, and a good one for most arms; a UR5's or an iiwa's
symmetric ranges put it at all zeros, the arm stretched out straight, where the Jacobian loses rank.
:func:`default_start` keeps the middle unless a URDF arm is singular there.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from dcmik_cli.lazytorch import torch

if TYPE_CHECKING:
    from torch import Tensor

    from dcmik_cli.geometry.arms import Arm


def velocity_jacobian(arm: Arm, q: Tensor) -> Tensor:
    """The geometric Jacobian ``(N, 6, dof)`` of the end effector at ``q (N, dof)``, float64: rows 0-2
    the linear velocity in arm lengths per joint unit, rows 3-5 the angular velocity, in the base frame
    (:func:`velocity_of` on the arm's Jacobian of the 9-vector)."""
    pose, J = arm.jacobian(q.to(torch.float64))  # (N, 9), (N, 9, dof)
    return torch.from_numpy(velocity_of(pose.detach().cpu().numpy(), J.detach().cpu().numpy())).to(q.device)


def velocity_of(pose: np.ndarray, J: np.ndarray) -> np.ndarray:
    """The geometric Jacobian ``(N, 6, dof)`` from the 9-vector pose ``(N, 9)`` and its Jacobian ``(N, 9,
    dof)`` (``∂p/∂q``, ``∂z/∂q = ω × z``, ``∂x/∂q = ω × x``): ``ω = z × ∂z/∂q + z (y · ∂x/∂q)``, with
    ``y = z × x``."""
    z, x = pose[:, 3:6, None], pose[:, 6:9, None]
    y = np.cross(z, x, axis=1)
    dz, dx = J[:, 3:6], J[:, 6:9]
    omega = np.cross(np.broadcast_to(z, dz.shape), dz, axis=1) + z * (y * dx).sum(1, keepdims=True)
    return np.concatenate([J[:, :3], omega], axis=1)


def manipulability_of(V: np.ndarray) -> np.ndarray:
    """Yoshikawa's measure ``sqrt(det(V Vᵀ))`` ``(N,)`` of velocity Jacobians ``V (N, 6, dof)``;
    ``sqrt(det(Vᵀ V))`` for fewer than six joint values. 0: singular."""
    VV = V @ V.transpose(0, 2, 1) if V.shape[2] >= 6 else V.transpose(0, 2, 1) @ V
    return np.sqrt(np.maximum(np.linalg.det(VV), 0.0))


START_SEED = 0x57A27  # the seeded candidates of the default start: one fixed draw, so every run starts alike
START_CANDIDATES = 256
START_SPREAD = 0.5  # candidates lie within ±25 % of each joint's range around the middle
SINGULAR_SHARE = 0.5  # a start less manipulable than half the arm's typical pose is (near) singular


def manipulability(arm: Arm, q: Tensor) -> Tensor:
    """Yoshikawa's measure ``(N,)`` (:func:`manipulability_of`) of the velocity Jacobian (arm lengths,
    radians) at ``q (N, dof)``."""
    return torch.from_numpy(manipulability_of(velocity_jacobian(arm, q).cpu().numpy())).to(q.device)


def manipulability_array(arm: Arm, q: np.ndarray) -> np.ndarray | None:
    """:func:`manipulability` of ``q (N, dof)`` on numpy, the kinematics from the plain compiled library
    (:func:`dcmik_cli.kernels.fastkin.plain_fk_jac`: the extension's numbers), or ``None`` without it."""
    from dcmik_cli.kernels import fastkin

    kin = fastkin.plain_fk_jac(arm, q)
    return None if kin is None else manipulability_of(velocity_of(*kin))


def default_start(arm: Arm) -> np.ndarray:
    """The solver's start when none is given, ``(dof,)``: the middle of the limits, unless a URDF arm is
    singular there; then the candidate nearest the middle, of a fixed seeded draw, that is not.

    The middle of a UR5's or an iiwa's symmetric ranges is all zeros: the arm stretched out straight,
    where its Jacobian loses rank and a step cannot turn toward some targets. "Singular" is a
    manipulability (:func:`manipulability`) below half the arm's typical one, the median over the draw
    (uniform within ±25 % of every range around the middle); "nearest" is in joint ranges. The paper's
    chains keep the middle (its protocol), and so do arms known only by measurement (no Jacobian).
    Deterministic; computed once per arm.
    """
    return _default_start(arm).copy()


@functools.lru_cache(maxsize=64)
def _default_start(arm: Arm) -> np.ndarray:
    lo, hi = arm.limits()
    mid = 0.5 * (lo + hi)
    if arm.kind != "urdf" or not arm.has_kinematics:
        return mid
    span = np.where(hi > lo, hi - lo, 1.0)
    offsets = START_SPREAD * np.random.default_rng(START_SEED).uniform(-0.5, 0.5, (START_CANDIDATES, arm.dof))
    candidates = np.vstack([mid, mid + offsets * span])
    m = manipulability_array(arm, candidates)  # the plain compiled kinematics, no torch, where they load
    if m is None:
        with torch.no_grad():
            m = manipulability(arm, torch.from_numpy(candidates)).numpy()
    fine = m >= SINGULAR_SHARE * np.median(m[1:])
    if fine[0]:
        return mid
    distance = np.where(fine, np.linalg.norm((candidates - mid) / span, axis=1), np.inf)
    return candidates[int(np.argmin(distance))] if fine.any() else mid


# targets ranked against the pool at a time: a (block, pool) distance matrix small enough to stay in the
# cache and off fresh pages (1,024 x 4,096 float64 was 32 MB of page faults per call)
POOL_BLOCK = 256


def pool_starts(
    pool_q: Tensor,
    model: Callable[[Tensor], Tensor],
    targets: Tensor,
    weights: Tensor,
    keep: int,
    rank: Callable[[Tensor, Tensor, Tensor, int], Tensor] | None = None,
) -> Tensor:
    """``(N, keep, dof)``: for each of ``targets (N, 9)``, the ``keep`` joint vectors of ``pool_q (M, dof)``
    whose poses by ``model`` are nearest to it in the weighted error ``Σ w (z − y)²``, nearest first.

    Only the learned model ranks them (the point of the learned solvers: no kinematic model), in one
    batched forward pass; the pool is fixed by the caller (a seeded draw), so the answer of a target does
    not depend on the other targets of its batch. ``rank(y, targets, weights, keep) -> (N, keep)`` indices,
    where given, ranks in place of the distance matrix and topk below (a compiled scan: the same order,
    ties aside)."""
    with torch.no_grad():
        y = model(pool_q).to(torch.float64)  # (M, 9)
    y = torch.nan_to_num(y, nan=1e6, posinf=1e6, neginf=-1e6)
    keep = min(keep, pool_q.shape[0])
    if rank is not None:
        return pool_q[rank(y, targets, weights, keep)]
    yy = (weights * y * y).sum(-1)  # (M,)
    out = []
    for z in targets.split(POOL_BLOCK):
        d = torch.addmm(yy, z * weights, y.T, alpha=-2.0)  # Σ w (z − y)² less the row constant Σ w z²
        out.append(pool_q[torch.topk(d, keep, dim=1, largest=False).indices])
    return torch.cat(out)
