"""The piecewise-constant-curvature (PCC) model of a soft arm: the soft roboticist's kinematic model.

Each segment is a circular arc of its length whose body curvature follows from the tensions of the
tendons that cross it (its own and those of the segments beyond it, all pulling along the rod)::

    u_k = K_k⁻¹ Σ_{tendons crossing segment k} T (e3 × r)        (K = diag(E I, E I, G J))

and the segments are composed base to tip, ``F_k = F_{k-1} · Exp(L_k u_k)`` with the exponential of
SE(3) (rotation ``Exp(L_k [u_k]×)``, translation ``L_k V(L_k u_k) e3``). It ignores what the Cosserat
rod (:mod:`dcmik_cli.geometry.cosserat`) adds: gravity, the payload, the axial and shear strain. Batched torch,
differentiable, in any float dtype: the baseline row of the soft report and the kinematic prior of a
residual model (``train --prior SPEC.json``). tests/test_soft_rod.py holds it to the closed-form arc.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from dcmik_cli.geometry.kinematics import exp_so3_left_jacobian
from dcmik_cli.geometry.soft_spec import SoftSpec
from dcmik_cli.lazytorch import torch

if TYPE_CHECKING:
    from torch import Tensor

SMALL = 1e-4  # |θ| below which the exponential's coefficients are their Taylor series


def curvature_map(spec: SoftSpec) -> np.ndarray:
    """``C (segments, dof, 3)``: segment ``k``'s body curvature per newton of each tendon."""
    n_seg, width = len(spec.segments), spec.tendons_per_segment
    offsets = np.array([s.offsets for s in spec.segments]).reshape(-1)
    angles = np.array([s.angles for s in spec.segments]).reshape(-1)
    e3_cross_r = np.stack([-offsets * np.sin(angles), offsets * np.cos(angles), np.zeros_like(offsets)], axis=1)
    anchor = np.repeat(np.arange(n_seg), width)
    crosses = (np.arange(n_seg)[:, None] <= anchor[None, :]).astype(np.float64)  # (segments, dof)
    inertia = np.array([np.pi * s.radius**4 / 4 for s in spec.segments])
    k = np.stack(
        [
            np.array([s.youngs_modulus for s in spec.segments]) * inertia,
            np.array([s.youngs_modulus for s in spec.segments]) * inertia,
            np.array([s.shear_modulus for s in spec.segments]) * 2 * inertia,
        ],
        axis=1,
    )
    return crosses[:, :, None] * e3_cross_r[None, :, :] / k[:, None, :]


def arc(w: Tensor, length: Tensor) -> tuple[Tensor, Tensor]:
    """The rotation ``(..., 3, 3)`` and translation ``(..., 3)`` of an arc of ``length`` with the
    rotation vector ``w = length · u (..., 3)``: SE(3)'s exponential of the body twist ``(w, length · e3)``
    (:func:`~dcmik_cli.geometry.kinematics.exp_so3_left_jacobian`, Taylor near 0)."""
    R, V = exp_so3_left_jacobian(w)
    return R, length[..., None] * V[..., :, 2]


class PccModel:
    """The PCC kinematics of a spec: ``frames(q)`` after every segment, tensions in newtons."""

    def __init__(self, spec: SoftSpec) -> None:
        self.spec = spec
        self._C = curvature_map(spec)
        self._L = np.array([s.length for s in spec.segments])

    def frames(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """``(R (..., segments, 3, 3), p (..., segments, 3))`` in metres after every segment."""
        C = torch.as_tensor(self._C, dtype=q.dtype, device=q.device)
        L = torch.as_tensor(self._L, dtype=q.dtype, device=q.device)
        u = torch.einsum("...d,kdj->...kj", q, C)  # (..., segments, 3)
        dR, dp = arc(u * L[:, None], L.expand(u.shape[:-1]))
        Rs, ps = [], []
        R = torch.eye(3, dtype=q.dtype, device=q.device).expand(*q.shape[:-1], 3, 3)
        p = torch.zeros(*q.shape[:-1], 3, dtype=q.dtype, device=q.device)
        for k in range(len(self._L)):  # the segments of one arm, not samples
            p = p + (R @ dp[..., k, :, None])[..., 0]
            R = R @ dR[..., k, :, :]
            Rs.append(R)
            ps.append(p)
        return torch.stack(Rs, dim=-3), torch.stack(ps, dim=-2)

    def tip(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """The tip frame ``(R (..., 3, 3), p (..., 3))`` in metres."""
        R, p = self.frames(q)
        return R[..., -1, :, :], p[..., -1, :]
