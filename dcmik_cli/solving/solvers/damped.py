"""``lm`` and ``exact``: one damped Gauss–Newton step, two linearisations (docs/design.md §6.3).

The step ``Δ = (JᵀWJ + λ I)⁻¹ JᵀW e`` (Levenberg) in joint units: thanks to the arm-length
normalisation ``JᵀWJ`` is of order one on every arm, so one absolute ``λ`` means the same on chains and
URDF arms, and unlike Marquardt's ``diag(JᵀJ)`` it stays positive definite when a joint has no effect
(a singular configuration, a locked joint). Arms with more than nine joint values solve the identical
9 × 9 system ``Δ = Jᵀ (J Jᵀ + λ I)⁻¹ e``. A joint at a limit that the step pushes outwards sits that
step out (the step is solved again without it): a merely clamped step crawls along the limits.

A step is kept only if it lowers the weighted error ``eᵀWe`` (or reaches the target); ``λ`` starts at
``damping``, is divided by 3 after an accepted step and multiplied by 10 after a rejected one, within
``[1e-9, 1e6]``, per row; a rejected row retries from the same joints.

- ``lm`` linearises the learned model, ``(y, J)`` at the joints; the error is the feedback form
  ``e = z̃ − y = γ (z − u)`` with the measured pose ``u`` (``z − y`` without feedback).
- ``exact`` linearises the arm's own kinematics: no network, the baseline; its error is always
  ``γ (z − u)``.
- ``fd`` (:mod:`dcmik_cli.solving.solvers.fd`) measures its Jacobian from the pose source (``measure_first``):
  the candidate is measured first and only an accepted one that goes on is differentiated.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, ClassVar

from dcmik_cli.lazytorch import torch
from dcmik_cli.solving.solvers.base import Measured, Solver, take_due
from dcmik_cli.solving.solvers.ops import damped_step, finite
from dcmik_cli.solving.solvers.registry import register_solver

if TYPE_CHECKING:
    from torch import Tensor

LAMBDA_MIN, LAMBDA_MAX = 1e-9, 1e6
LAMBDA_DOWN, LAMBDA_UP = 1.0 / 3.0, 10.0


def next_damping(damping: Tensor, accept: Tensor) -> Tensor:
    """``λ (R,)`` after a step: divided by 3 where ``accept``, multiplied by 10 elsewhere, within
    ``[LAMBDA_MIN, LAMBDA_MAX]`` (the one damping rule of every damped step, inner steps included)."""
    return torch.where(
        accept,
        torch.clamp(damping * LAMBDA_DOWN, min=LAMBDA_MIN),
        torch.clamp(damping * LAMBDA_UP, max=LAMBDA_MAX),
    )


class DampedSolver(Solver):
    """The damped step on some linearisation ``(y, J)``; subclasses say which."""

    true_linearisation: ClassVar[bool] = False  # True: y is the arm's own pose
    # True: the Jacobian is measured from the pose source at a measured pose (:meth:`measured_jacobian`),
    # so a candidate is measured first and only an accepted one that goes on is differentiated
    measure_first: ClassVar[bool] = False

    def __init__(self, problem: Any) -> None:
        super().__init__(problem)
        B, dof = problem.targets.shape[0], problem.arm.dof
        f64, dev = torch.float64, problem.targets.device
        self.damping = torch.full((B,), float(problem.config.damping), dtype=f64, device=dev)  # λ per row
        self.jac = torch.zeros(B, 9, dof, dtype=f64, device=dev)  # J: its Jacobian
        self.error = torch.zeros(B, 9, dtype=f64, device=dev)  # e = z̃ − y
        self.objective = torch.zeros(B, dtype=f64, device=dev)  # eᵀ W e
        self.steps_since = torch.zeros(B, dtype=torch.long, device=dev)  # accepted steps since J was taken
        # J to be taken at the row's joints when it next steps (:meth:`settle`): the Jacobians of rows
        # that restarted and of rows that moved become one call per iteration instead of two
        self.pending = torch.zeros(B, dtype=torch.bool, device=dev)

    def linearise(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """``(y (R, 9), J (R, 9, dof))`` at ``q (R, dof)``, float64."""
        raise NotImplementedError

    def measured_jacobian(self, rows: Tensor, q: Tensor, u: Tensor) -> Tensor:
        """``J (R, 9, dof)`` at ``q (R, dof)`` whose measured pose is ``u (R, 9)`` (``measure_first``)."""
        raise NotImplementedError

    def error_of(self, y: Tensor | None, u: Tensor, targets: Tensor) -> Tensor:
        """``e = z̃ − y``: ``γ (z − u)`` with feedback (always for ``exact``), ``z − y`` without."""
        p = self.problem
        if p.config.feedback or self.true_linearisation:
            return p.gains * (targets - u)
        assert y is not None
        return targets - y

    def defers(self) -> bool:
        """Whether Jacobians wait for the row's next step: a learned linearisation whose error is the
        measured one (with feedback the error needs no model pose at the restart)."""
        return not self.true_linearisation and self.problem.config.feedback

    def reset(self, rows: Tensor, q: Tensor, measured: Measured) -> None:
        p = self.problem
        self.damping[rows] = p.config.damping
        self.steps_since[rows] = 0
        if self.measure_first:
            error = self.error_of(None, measured.pose, p.targets[rows])
            self.jac[rows] = self.measured_jacobian(rows, q, measured.pose)
        elif self.defers():
            self.pending[rows] = True
            error = self.error_of(None, measured.pose, p.targets[rows])
        else:
            y, J = self.linearise(q)
            error = self.error_of(y, measured.pose, p.targets[rows])
            self.jac[rows] = J
        self.error[rows] = error
        self.objective[rows] = (p.weights * error**2).sum(-1)

    def settle(self, rows: Tensor, q: Tensor) -> None:
        """Take the pending Jacobians of ``rows`` at their joints ``q``, all in one call."""
        i = take_due(self.pending, rows)
        if i is not None:
            _, self.jac[rows[i]] = self.linearise(q[i])

    def proposal(self, rows: Tensor, q: Tensor, J: Tensor, error: Tensor, damping: Tensor) -> Tensor:
        """The damped step from ``q``, within the limits, locked joints held."""
        p = self.problem
        delta = damped_step(J, error, p.weights, damping, p.free)
        # a joint at a limit that the step pushes outwards sits this step out
        blocked = ((q <= p.lower) & (delta < 0)) | ((q >= p.upper) & (delta > 0))
        if bool(blocked.any()):
            delta = damped_step(J, error, p.weights, damping, p.free & ~blocked)
        return p.hold_locked(p.project(q + delta), rows)

    def inner_solve(self, rows: Tensor, q: Tensor, measured: Measured) -> tuple[Tensor, Tensor]:
        """``inner_steps`` damped steps on the learned model alone towards eq. 4's desired output
        ``z̃ = y(q) + γ (z − u)``, held fixed: the model, corrected by the one measured pose, stands in for
        the arm, so a plant is asked once per iteration however many model steps it takes.
        Returns the joints reached and the model's Jacobian there."""
        p = self.problem
        y, J = p.model_jacobian(q)
        desired = y + p.gains * (p.targets[rows] - measured.pose)
        damping = self.damping[rows].clone()
        objective = (p.weights * (desired - y) ** 2).sum(-1)
        for _ in range(p.config.inner_steps):
            candidate = self.proposal(rows, q, J, desired - y, damping)
            y_c, J_c = p.model_jacobian(candidate)
            objective_c = (p.weights * (desired - y_c) ** 2).sum(-1)
            better = torch.isfinite(objective_c) & (objective_c < objective)
            q = torch.where(better[:, None], candidate, q)
            y, J = torch.where(better[:, None], y_c, y), torch.where(better[:, None, None], J_c, J)
            objective = torch.where(better, objective_c, objective)
            damping = next_damping(damping, better)
        return q, J

    def step(self, rows: Tensor, q: Tensor, measured: Measured) -> tuple[Tensor, Measured]:
        p = self.problem
        self.settle(rows, q)
        J, error, damping = self.jac[rows], self.error[rows], self.damping[rows]
        inner = p.config.inner_steps > 1 and not self.true_linearisation and p.config.feedback
        if inner:
            candidate, J_inner = self.inner_solve(rows, q, measured)
        else:
            candidate = self.proposal(rows, q, J, error, damping)
        # the true linearisation gives the pose with its Jacobian; the learned one is only asked for
        # what the error needs (its pose, without feedback) and for Jacobians of accepted steps
        computes = self.true_linearisation and not self.measure_first
        y_c, J_c = self.linearise(candidate) if computes else (None, None)
        if inner:
            J_c = J_inner
        measured_c = p.measure(candidate, rows, kinematic_pose=y_c)
        if y_c is None and not (p.config.feedback or self.true_linearisation):
            y_c = p.model_pose(candidate)
        error_c = self.error_of(y_c, measured_c.pose, p.targets[rows])
        objective_c = (p.weights * error_c**2).sum(-1)
        accept = (torch.isfinite(objective_c) & (objective_c < self.objective[rows])) | measured_c.converged
        kept = rows[accept]
        if J_c is not None:
            self.jac[kept] = J_c[accept]
        elif self.measure_first:
            # a converged row freezes: its Jacobian is never used again, so it is not measured
            goes_on = accept & ~measured_c.converged
            if bool(goes_on.any()):
                self.jac[rows[goes_on]] = self.measured_jacobian(
                    rows[goes_on], candidate[goes_on], measured_c.pose[goes_on]
                )
        elif kept.numel():
            self.update_jacobian(
                kept, candidate[accept] - q[accept], measured_c.pose[accept] - measured.pose[accept], candidate[accept]
            )
        self.error[kept], self.objective[kept] = error_c[accept], objective_c[accept]
        self.damping[rows] = next_damping(damping, accept)
        return torch.where(accept[:, None], candidate, q), measured_c.where(accept, measured)

    def update_jacobian(self, rows: Tensor, dq: Tensor, du: Tensor, q: Tensor) -> None:
        """The Jacobian of ``rows`` after accepted steps ``dq (R, dof)`` that moved the measured pose by
        ``du (R, 9)``: taken afresh at ``q`` every ``jacobian_every`` steps, and in between updated by
        Broyden's rank-one secant ``J += (du − J dq) dqᵀ / dqᵀdq`` from the measured change."""
        every = self.problem.config.jacobian_every
        self.steps_since[rows] += 1
        fresh = self.steps_since[rows] >= every
        if bool(fresh.any()):
            if self.defers():  # taken at these joints when the rows next step, with the restarts'
                self.pending[rows[fresh]] = True
            else:
                _, self.jac[rows[fresh]] = self.linearise(q[fresh])
            self.steps_since[rows[fresh]] = 0
        old = ~fresh
        if bool(old.any()):
            r, step, moved = rows[old], dq[old], du[old]
            J = self.jac[r]
            norm = torch.clamp((step * step).sum(-1), min=1e-300)[:, None, None]
            self.jac[r] = finite(J + ((moved - (J @ step[..., None])[..., 0])[..., None] * step[:, None, :]) / norm)


@register_solver
class LearnedDampedSolver(DampedSolver):
    """Levenberg–Marquardt on the learned model's Jacobian, with feedback."""

    name = "lm"
    rank = 1
    summary = "damped Gauss-Newton on the learned model's Jacobian, with the same feedback"
    eval_rows: ClassVar[dict[str, dict[str, Any]]] = {"lm": {"feedback": True}}

    def linearise(self, q: Tensor) -> tuple[Tensor, Tensor]:
        return self.problem.model_jacobian(q)


@register_solver
class ExactDampedSolver(DampedSolver):
    """The same damped step on the arm's own kinematics: the baseline, no network."""

    name = "exact"
    rank = 2
    summary = "the same damped step on the true kinematics' Jacobian (baseline, no network)"
    needs_model = False
    needs_kinematics = True
    uses_feedback = False  # its error is always the measured one
    true_linearisation = True

    def linearise(self, q: Tensor) -> tuple[Tensor, Tensor]:
        with torch.no_grad():
            return self.problem.arm.jacobian(q)
