"""``fd``: the model-free baseline for a black-box arm — damped Gauss–Newton on a
finite-difference Jacobian of the measured pose.

The step, damping schedule, limit handling and acceptance rule are :mod:`dcmik_cli.solving.solvers.damped`'s
(``exact`` with a Jacobian it measures instead of computing: ``measure_first``). The Jacobian at ``q`` is forward
differences of the pose source (the plant, or the arm's own kinematics where no plant is given):
``J[:, j] = (u(q + h e_j) − u(q)) / h`` with ``h = FD_STEP`` in joint units (backwards at an upper
limit), one perturbed row per free joint, all rows of all searching targets in one batched call.

**Cost, counted.** An iteration measures its candidate (1 row); only an *accepted* candidate is
differentiated (``n_free`` more rows), a rejected one retries from the same Jacobian. So an iteration
costs at most ``n_free + 1`` plant rows (``dof + 1`` without locked joints), and each (re)start
``n_free`` rows beside the loop's own measurement. Every row goes into ``problem.queries``, so the
solution's ``plant_queries`` is what a real arm would have been moved through. The network is never
used (``needs_model = False``): the arm (joint names, limits, arm length) may come from a model or a
measured dataset.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, ClassVar

from dcmik_cli.lazytorch import torch
from dcmik_cli.solving.solvers.damped import DampedSolver
from dcmik_cli.solving.solvers.registry import register_solver

if TYPE_CHECKING:
    from torch import Tensor

FD_STEP = 1e-4  # joint units (rad; metres for prismatic joints): PyBullet reports float32 poses (~1e-7 m)


@register_solver
class FiniteDifferenceSolver(DampedSolver):
    """Damped Gauss–Newton on a finite-difference Jacobian of the plant: no model, no kinematics."""

    name = "fd"
    rank = 3
    summary = "model-free baseline: damped Gauss-Newton on a finite-difference Jacobian of the plant"
    needs_model = False
    uses_feedback = False  # its error is always the measured one
    true_linearisation = True  # e = γ (z − u) with the measured pose u
    measure_first = True  # measure the candidate (1 row), pay for its Jacobian only if it is accepted
    eval_rows: ClassVar[dict[str, dict[str, Any]]] = {"fd": {}}

    def _poses(self, q: Tensor) -> Tensor:
        """The pose source's poses of ``q (R, dof)`` (not counted here)."""
        p = self.problem
        if p.pose_source is not None:
            return p.pose_source(q)
        with torch.no_grad():
            return p.arm.forward_kinematics(q)

    def measured_jacobian(self, rows: Tensor, q: Tensor, u: Tensor) -> Tensor:
        """``J (R, 9, dof)`` at ``q (R, dof)`` whose measured pose is ``u (R, 9)``; counts ``n_free`` rows each."""
        p = self.problem
        free = p.free.nonzero()[:, 0]
        R, k = q.shape[0], int(free.numel())
        J = torch.zeros(R, 9, p.arm.dof, dtype=torch.float64, device=q.device)
        if R == 0 or k == 0:
            return J
        h = torch.where(q[:, free] + FD_STEP > p.upper[free], -FD_STEP, FD_STEP)  # (R, k): stay inside
        moved = q[:, None, :].repeat(1, k, 1)  # (R, k, dof): row r, joint free[i] moved by h[r, i]
        moved[:, torch.arange(k), free] += h
        p.queries[rows] += k
        u_moved = self._poses(moved.reshape(R * k, -1)).reshape(R, k, 9)
        J[:, :, free] = ((u_moved - u[:, None, :]) / h[..., None]).transpose(1, 2)
        return J
