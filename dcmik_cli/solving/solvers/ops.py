"""Numerical building blocks of the solvers, batched over rows (docs/design.md §6): the pose weights,
Jacobians of a model and of an arm, the damped least-squares step, the gradient's metric.

Shapes: ``B`` rows (targets × starts), ``dof`` joint values, 9 pose components. Everything here is pure
torch on float64 unless it says otherwise; non-finite values are zeroed where a step is computed, so a
singular row stands still instead of poisoning its batch.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from dcmik_cli.errors import DcmikError
from dcmik_cli.geometry.kinematics import POSE_DIM
from dcmik_cli.lazytorch import torch

if TYPE_CHECKING:
    from torch import Tensor

POSE_DOF = 6  # degrees of freedom of a pose: the curvature normaliser of the gradient loss

Model = Callable[["Tensor"], "Tensor"]


def pose_weights(
    rot_weight: float, dtype: torch.dtype | None = None, device: Any = "cpu", position_only: bool = False
) -> Tensor:
    """The row weights ``w`` (9,) of the pose error: 1 on the positions, ``rot_weight`` on the axes (0 for
    position-only targets: their orientation is ignored); ``dtype`` ``None``: float64."""
    dtype = torch.float64 if dtype is None else dtype
    w = torch.full((POSE_DIM,), 0.0 if position_only else float(rot_weight), dtype=dtype, device=device)
    w[:3] = 1.0
    return w


def feedback_gains(gamma_pos: float, gamma_rot: float, dtype: torch.dtype, device: Any) -> Tensor:
    """The feedback gains ``γ`` (9,) of eq. 4: ``gamma_pos`` on the positions, ``gamma_rot`` on the axes."""
    g = torch.full((POSE_DIM,), float(gamma_rot), dtype=dtype, device=device)
    g[:3] = gamma_pos
    return g


def model_dtype(model: Model) -> torch.dtype:
    """The float dtype a model computes in: its parameters' (a PoseModel's float32), else float64."""
    if isinstance(model, torch.nn.Module):
        for p in model.parameters():
            if p.is_floating_point():
                return p.dtype
    return torch.float64


def jacobian(fn: Model, q: Tensor, dtype: torch.dtype | None = None) -> tuple[Tensor, Tensor]:
    """``(y (B, 9), J (B, 9, dof))`` of any differentiable ``fn`` at ``q (B, dof)``, float64 (``dtype``:
    the model's, ``None`` float64).

    A model with its own ``jacobian`` (a :class:`~dcmik_cli.learning.model.PoseModel`: one pass for all nine
    rows) uses it. Any other callable: one forward and nine backward passes, one per pose component:
    nine batched vector–Jacobian products, which need nothing but first-order autograd from ``fn``
    (about twice as fast on CPU as one backward pass through a nine times replicated batch).
    """
    dtype = torch.float64 if dtype is None else dtype
    one_pass = getattr(fn, "jacobian", None)
    if callable(one_pass):  # a PoseModel: all nine rows in one sweep (or forward-mode tangents)
        y, J = one_pass(q.detach().to(dtype))
        return finite(y.to(torch.float64)), finite(J.to(torch.float64))
    B = q.shape[0]
    with torch.enable_grad():
        qm = q.detach().to(dtype).requires_grad_(True)
        y = fn(qm)
        eye = torch.eye(POSE_DIM, dtype=y.dtype, device=y.device)
        rows = [
            torch.autograd.grad(y, qm, grad_outputs=eye[k].expand(B, POSE_DIM), retain_graph=k < POSE_DIM - 1)[0]
            for k in range(POSE_DIM)
        ]
    J = torch.stack(rows, dim=1).detach().to(torch.float64)
    return finite(y.detach().to(torch.float64)), finite(J)


def input_gradient(
    fn: Model, q: Tensor, grad_out: Callable[[Tensor], Tensor], dtype: torch.dtype
) -> tuple[Tensor, Tensor]:
    """One forward pass of ``fn`` at ``q (B, dof)`` and the back-propagated input gradient.

    ``grad_out(y)`` gives ``∂L/∂y (B, 9)`` from the detached float64 output; returns
    ``(y (B, 9), ∂L/∂q (B, dof))``, both float64.
    """
    with torch.enable_grad():
        qm = q.detach().to(dtype).requires_grad_(True)
        y = fn(qm)
        y64 = finite(y.detach().to(torch.float64))
        (g,) = torch.autograd.grad(y, qm, grad_outputs=grad_out(y64).to(y.dtype))
    return y64, finite(g.detach().to(torch.float64))


def damped_step(J: Tensor, e: Tensor, w: Tensor, lam: Tensor, free: Tensor) -> Tensor:
    """The damped least-squares step ``Δ = (Jᵀ W J + λ I)⁻¹ Jᵀ W e`` over the free joints.

    ``J (B, 9, dof)``, ``e (B, 9)``, ``w (9,)`` row weights, ``lam (B,)``, ``free (dof,)`` or
    ``(B, dof)`` bool: the columns of joints that are not free are zeroed, so their step is exactly 0.
    For ``dof > 9`` the identical ``Jᵀ (J Jᵀ + λ I)⁻¹ e`` form (a 9 × 9 solve) is used. Non-finite
    values come back as 0.
    """
    sw = torch.sqrt(w)
    free_b = free.to(J.dtype).expand(J.shape[0], J.shape[2])
    Jw = J * sw[None, :, None] * free_b[:, None, :]
    ew = (e * sw)[..., None]
    m, dof = Jw.shape[1], Jw.shape[2]
    Jt = Jw.transpose(1, 2)
    if dof <= m:
        A = Jt @ Jw + lam[:, None, None] * torch.eye(dof, dtype=J.dtype, device=J.device)
        delta = torch.linalg.solve(A, Jt @ ew)[..., 0]
    else:
        A = Jw @ Jt + lam[:, None, None] * torch.eye(m, dtype=J.dtype, device=J.device)
        delta = (Jt @ torch.linalg.solve(A, ew))[..., 0]
    return finite(delta)


def gradient_metric(
    J: Tensor, w: Tensor, free: Tensor, whiten: bool, pose_dof: int = POSE_DOF, eps: float = 1e-2
) -> Tensor:
    """The metric ``M (B, 9, 9)`` of the gradient loss ``½ (y − z̃)ᵀ M (y − z̃)`` (solvers/gradient.py);
    ``eps``: its regularisation relative to the mean curvature (``SolveConfig.damping``)."""
    sw = torch.sqrt(w)
    Jw = J * sw[None, :, None] * free.to(J.dtype)[None, None, :]
    G = Jw @ Jw.transpose(1, 2)  # (B, 9, 9)
    s = torch.clamp(torch.diagonal(G, dim1=1, dim2=2).sum(-1) / pose_dof, min=1e-12)  # (B,)
    if not whiten:
        return torch.diag(w)[None] / s[:, None, None]
    # the pose has six degrees of freedom (fewer with fewer free joints): the other eigendirections
    # of G are the axes' unit-length and orthogonality constraints, which no joint motion changes
    k = min(pose_dof, int(free.sum()))
    lam, V = torch.linalg.eigh(G)
    lam, V = torch.clamp(lam[:, -k:], min=0.0), V[:, :, -k:]
    inner = (V / (lam + (eps * s)[:, None])[:, None, :]) @ V.transpose(1, 2)
    inner = 0.5 * (inner + inner.transpose(1, 2))
    return finite(sw[None, :, None] * inner * sw[None, None, :])


def finite(x: Tensor) -> Tensor:
    return torch.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)


def as_batch(x: Tensor | np.ndarray, width: int, rows: int | None, what: str) -> Tensor:
    """``x`` as a float64 ``(rows or 1, width)`` tensor; a bad shape or a non-finite value is a
    :class:`DcmikError` naming ``what`` (:func:`as_rows`, the same checks on numpy arrays)."""
    t = x if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x, dtype=np.float64))
    t = t.detach().to(torch.float64)
    if t.ndim == 1:
        t = t[None, :]
    _check_rows(tuple(t.shape), width, rows, what)
    # numpy's check of a CPU tensor costs a microsecond, torch's two dispatched operators ten or more
    finite_ = np.isfinite(t.numpy()).all() if t.device.type == "cpu" else bool(torch.isfinite(t).all())
    if not finite_:
        raise DcmikError(f"{what} has NaN or infinite values")
    return t


def as_rows(x: np.ndarray, width: int, rows: int | None, what: str) -> np.ndarray:
    """:func:`as_batch` on numpy: ``x`` as a float64 ``(rows or 1, width)`` array, the same refusals."""
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 1:
        a = a[None, :]
    _check_rows(a.shape, width, rows, what)
    if not np.isfinite(a).all():
        raise DcmikError(f"{what} has NaN or infinite values")
    return a


def _check_rows(shape: tuple[int, ...], width: int, rows: int | None, what: str) -> None:
    if len(shape) != 2 or shape[1] != width:
        raise DcmikError(f"{what} must have {width} values per row, got shape {tuple(shape)}")
    if shape[0] == 0:
        raise DcmikError(f"{what} has no rows")
    if rows is not None and shape[0] not in (1, rows):
        raise DcmikError(f"{what} has {shape[0]} rows; give one per target ({rows}) or a single row")
