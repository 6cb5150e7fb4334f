"""``gradient``: the paper's method (eqs. 2–4, docs/design.md §6.2).

A forward pass of the model on ``Φ(τ)``, the pose loss back-propagated through time to the joint
values, and the update ``Φ(τ+1) = Φ(τ) − η ∇L + μ (Φ(τ) − Φ(τ−1))`` projected onto the joint limits.
With feedback the desired output is ``z̃ = y + γ (z − u)``, ``u`` the measured pose of ``Φ(τ)`` and ``y``
the model's; without it, ``z̃ = z``.

**The loss.** Per row ``L = ½ (y − z̃)ᵀ M (y − z̃)``. Its metric ``M`` (9 × 9) makes ``η`` mean the same
on every arm:

- ``metric_every = K > 0`` (default 10): ``M = W½ V (Λ + ε s I)⁻¹ Vᵀ W½``, where ``V Λ Vᵀ`` holds the
  six leading eigenpairs of ``J_w J_wᵀ`` (``J_w = W½ J``, the model's weighted Jacobian), ``s =
  tr(J_w J_wᵀ) / 6`` and ``ε = damping`` (default 0.01); refreshed every ``K`` iterations. At the refresh point the
  gradient ``Jᵀ M e`` is the damped Gauss–Newton step, so ``η`` is the fraction of that step taken,
  whatever the arm's units, joints or conditioning. Only the six leading directions are kept (fewer
  with fewer free joints): the pose has six degrees of freedom, and the other three directions are
  the axes' unit-length and orthogonality constraints, which no joint moves and which a stale metric
  would amplify by ``1/ε``. Between refreshes an iteration is one forward and one backward pass.
- ``metric_every = 0``: the paper's plain squared loss, ``M = W / s`` with ``s`` taken at the start.
- In both, the gradient term of one iteration moves no joint by more than ``step_cap`` (default 5 %) of
  its range (the whole step scaled, its direction kept), so a metric taken near a singular
  configuration cannot throw the arm about. A metric refreshed every iteration is never stale: it
  bears a larger cap and a smaller ``ε`` (the bench's Panda row, chosen on validation targets).

**No pass twice.** A metric refresh takes the model's pose ``y`` and Jacobian ``J`` at the rows' joints;
the next step's gradient at those same joints is then ``Jᵀ M (y − z̃)``, read off them instead of a
second forward and backward pass (the same gradient: tested against back-propagation). With
``metric_every = 1`` every iteration costs one Jacobian, as ``lm``'s does.

Why the metric (measured, reports/paper): with the plain loss the Jacobian's two to three decades of
conditioning leave most targets short of 1e-3 within a few hundred iterations.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, ClassVar

from dcmik_cli.lazytorch import torch
from dcmik_cli.solving.solvers.base import Measured, Solver, take_due
from dcmik_cli.solving.solvers.ops import gradient_metric, input_gradient
from dcmik_cli.solving.solvers.registry import register_solver

if TYPE_CHECKING:
    from torch import Tensor


@register_solver
class GradientSolver(Solver):
    """Back-propagation through time to the joints, a momentum step, feedback (eqs. 2–4)."""

    name = "gradient"
    rank = 0
    summary = "the paper's method: BPTT to the joints, momentum step, measured-pose feedback (eq. 4)"
    eval_rows: ClassVar[dict[str, dict[str, Any]]] = {
        "gradient": {"feedback": True},
        "gradient-no-feedback": {"feedback": False},
    }

    def __init__(self, problem: Any) -> None:
        super().__init__(problem)
        B, dof = problem.targets.shape[0], problem.arm.dof
        dev = problem.targets.device
        self.q_prev = torch.zeros(B, dof, dtype=torch.float64, device=dev)  # Φ(τ−1), for the momentum
        self.metric = torch.zeros(B, 9, 9, dtype=torch.float64, device=dev)  # M of every row
        # the model's (y, J) of the last refresh, valid while the row has not moved since (``fresh``)
        self.y = torch.zeros(B, 9, dtype=torch.float64, device=dev)
        self.jac = torch.zeros(B, 9, dof, dtype=torch.float64, device=dev)
        self.fresh = torch.zeros(B, dtype=torch.bool, device=dev)
        # a refresh due at the row's joints, taken when it next steps: restarted rows and rows due for
        # their periodic refresh share one Jacobian call per iteration (and none is taken twice)
        self.pending = torch.zeros(B, dtype=torch.bool, device=dev)

    def refresh_metric(self, rows: Tensor, q: Tensor) -> None:
        p = self.problem
        y, J = p.model_jacobian(q)
        cfg = p.config
        self.metric[rows] = gradient_metric(J, p.weights, p.free, cfg.metric_every > 0, p.pose_dof, cfg.damping)
        self.y[rows], self.jac[rows], self.fresh[rows] = y, J, True

    def gradient(self, rows: Tensor, q: Tensor, output_gradient: Callable[[Tensor, Tensor], Tensor]) -> Tensor:
        """``∂L/∂q (R, dof)`` at ``q`` of ``rows``: ``Jᵀ ∂L/∂y`` for rows whose refresh was taken at
        ``q``, one forward and one backward pass through the model for the others.
        ``output_gradient(y (R', 9), index (R',))`` gives ``∂L/∂y`` of the rows ``index`` of ``rows``."""
        p = self.problem
        assert p.model is not None
        fresh = self.fresh[rows]
        grad = torch.empty_like(q)
        if bool(fresh.any()):
            i = fresh.nonzero()[:, 0]
            r = rows[i]
            grad[i] = (self.jac[r].transpose(1, 2) @ output_gradient(self.y[r], i)[..., None])[..., 0]
        if not bool(fresh.all()):
            i = (~fresh).nonzero()[:, 0]
            _, grad[i] = input_gradient(p.model, q[i], lambda y: output_gradient(y, i), p.model_dtype)
        return grad

    def reset(self, rows: Tensor, q: Tensor, measured: Measured) -> None:
        self.q_prev[rows] = q
        self.fresh[rows], self.pending[rows] = False, True

    def settle(self, rows: Tensor, q: Tensor) -> None:
        """Take the pending metric refreshes of ``rows`` at their joints ``q``, all in one call."""
        i = take_due(self.pending, rows)
        if i is not None:
            self.refresh_metric(rows[i], q[i])

    def step(self, rows: Tensor, q: Tensor, measured: Measured) -> tuple[Tensor, Measured]:
        p, cfg = self.problem, self.problem.config
        self.settle(rows, q)
        targets, u, metric = p.targets[rows], measured.pose, self.metric[rows]
        # with inner steps: eq. 4's desired output, taken at the measured joints (first inner step)
        held = torch.zeros_like(targets)

        def output_gradient(y: Tensor, i: Tensor, first: bool) -> Tensor:
            if not cfg.feedback:
                desired = targets[i]
            elif not first:
                desired = held[i]
            else:
                desired = held[i] = y + p.gains * (targets[i] - u[i])
            return (metric[i] @ (y - desired)[..., None])[..., 0]

        previous = self.q_prev[rows]
        # one measured pose per iteration; with ``inner_steps`` K > 1 the model alone takes K momentum
        # steps towards the held z̃ in between (the paper's feedback, asked of the arm once per K steps)
        for k in range(cfg.inner_steps if cfg.feedback else 1):
            grad = self.gradient(rows, q, lambda y, i, first=k == 0: output_gradient(y, i, first))
            self.fresh[rows] = False  # the rows move now: the refresh's (y, J) no longer describe them
            step = cfg.eta * (grad * p.free)
            # no joint moves by more than step_cap of its range in one gradient step (the direction is
            # kept): a stale metric near a singular start would otherwise throw the arm about
            largest = (step.abs() / p.span).amax(-1, keepdim=True)
            step = step * torch.clamp(cfg.step_cap / torch.clamp(largest, min=1e-300), max=1.0)
            q, previous = p.hold_locked(p.project(q - step + cfg.momentum * (q - previous)), rows), q
        self.q_prev[rows] = previous
        return q, p.measure(q, rows)

    def after_iteration(self, tau: int, rows: Tensor, q: Tensor) -> None:
        every = self.problem.config.metric_every
        if every and tau % every == 0 and tau < self.problem.config.iterations and rows.numel():
            self.pending[rows] = True  # taken at q when the rows next step (settle)
