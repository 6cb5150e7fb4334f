"""The solver contract (docs/design.md §6.1): one small class per method behind :data:`SOLVERS`.

A solver is a step rule. The batched loop (:mod:`dcmik_cli.solving.solvers.loop`), written once, owns
everything else: the rows (targets × starts), restarts, freezing, the best pose of each row, traces and
curves, and measuring poses. It hands a solver a :class:`Problem` (what is being solved, shared and
read-only) and calls, for the rows still searching:

- :meth:`Solver.reset` when rows begin (at the start, and when a stalled restart row begins again);
- :meth:`Solver.step` once per iteration: the rows' new joint values and their :class:`Measured` pose;
- :meth:`Solver.after_iteration` after the loop's own bookkeeping (a method's periodic refresh).

Adding a method is one module with one class decorated by
:func:`~dcmik_cli.solving.solvers.registry.register_solver`; the CLI's
``--method`` help, ``dcmik eval``'s table and the bench read this registry.
"""

from __future__ import annotations

import functools
import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any, ClassVar, TypeVar

from dcmik_cli.errors import FieldError
from dcmik_cli.geometry.arms import Arm
from dcmik_cli.geometry.kinematics import pose_errors, pose_to_rotation
from dcmik_cli.lazytorch import torch
from dcmik_cli.solving.solvers.config import SolveConfig
from dcmik_cli.solving.solvers.ops import Model, jacobian
from dcmik_cli.solving.solvers.registry import SOLVERS

if TYPE_CHECKING:
    from torch import Tensor

R = TypeVar("R", bound="RowRecord")

# A pose source: joint values ``(R, dof)`` float64 → measured 9-vector poses ``(R, 9)`` float64 in arm
# lengths (docs/design.md §1.3). ``None`` in a :class:`Problem` means the arm's own kinematics.
PoseSource = Callable[["Tensor"], "Tensor"]


class RowRecord:
    """A dataclass whose every field is a tensor ``(R, ...)`` with one entry per row: selecting,
    assigning and blending rows are written once, from its fields."""

    def select(self: R, rows: Tensor) -> R:
        """The records of ``rows`` (an index tensor or a mask)."""
        return type(self)(**{f.name: getattr(self, f.name)[rows] for f in fields(self)})  # type: ignore[arg-type]

    def clone(self: R) -> R:
        """A copy of every field."""
        return type(self)(**{f.name: getattr(self, f.name).clone() for f in fields(self)})  # type: ignore[arg-type]

    def assign(self, rows: Tensor, other: RowRecord) -> None:
        """Rows ``rows`` take ``other``'s records (in place); every field of ``other`` must be one of
        this record's (a :class:`Best` takes a :class:`Measured`'s shared fields this way)."""
        for f in fields(other):  # type: ignore[arg-type]
            getattr(self, f.name)[rows] = getattr(other, f.name)

    def where(self: R, mask: Tensor, other: R) -> R:
        """Row-wise ``self`` where ``mask``, else ``other``."""
        out = {}
        for f in fields(self):  # type: ignore[arg-type]
            a, b = getattr(self, f.name), getattr(other, f.name)
            out[f.name] = torch.where(mask.reshape(-1, *([1] * (a.ndim - 1))), a, b)
        return type(self)(**out)


@dataclass
class Measured(RowRecord):
    """The measured pose of some rows and how far it is from their targets; every field ``(R, ...)``."""

    pose: Tensor  # (R, 9) the pose source's 9-vector
    pos_err: Tensor  # (R,) arm lengths; inf where the pose is not finite
    rot_err: Tensor  # (R,) radians; inf where the pose is not finite
    converged: Tensor  # (R,) bool: within both tolerances
    sq: Tensor  # (R,) mean squared error of the 9-vector (the MSE curve, docs/design.md §4)
    objective: Tensor  # (R,) Σ w (z − u)²: the weighted error a restart row's progress is judged by


@dataclass
class Problem:
    """What one call solves, shared by the loop and its solver (rows = starts × targets)."""

    arm: Arm
    config: SolveConfig
    model: Model | None
    model_dtype: torch.dtype
    targets: Tensor  # (B, 9): the target of every row
    lower: Tensor  # (dof,)
    upper: Tensor  # (dof,)
    free: Tensor  # (dof,) bool: joints that are not locked
    locked_values: Tensor  # (B, locked): the locked joints' values in every row
    weights: Tensor  # (9,) row weights w of the pose error
    gains: Tensor  # (9,) feedback gains γ of eq. 4
    queries: Tensor  # (B,) int64: joint rows each row has passed to the pose source
    pose_source: PoseSource | None = None  # None: the arm's own kinematics

    @functools.cached_property
    def target_rotations(self) -> Tensor:
        """``(B, 3, 3)`` the rotation of every row's target (:func:`pose_errors` of each measurement)."""
        return pose_to_rotation(self.targets)

    @property
    def pose_dof(self) -> int:
        """Degrees of freedom of the targets: 6, or 3 for position-only targets."""
        return 3 if self.config.position_only else 6

    def score(self, measured: Measured) -> Tensor:
        """``(R,)`` how good a pose is, lower better: success first, then the error that counts."""
        rot = torch.zeros_like(measured.rot_err) if self.config.position_only else measured.rot_err
        return torch.where(measured.converged, 0.0, 1e6) + torch.nan_to_num(measured.pos_err + rot, nan=1e5, posinf=1e5)

    @property
    def span(self) -> Tensor:
        """``(dof,)`` joint ranges (at least 1e-9)."""
        return torch.clamp(self.upper - self.lower, min=1e-9)

    def project(self, q: Tensor) -> Tensor:
        """``q (R, dof)`` projected onto the joint limits."""
        return torch.minimum(torch.maximum(q, self.lower), self.upper)

    def hold_locked(self, q: Tensor, rows: Tensor) -> Tensor:
        """``q (R, dof)`` with the locked joints of ``rows`` put back at their values (in place)."""
        q[:, ~self.free] = self.locked_values[rows]
        return q

    def measure(self, q: Tensor, rows: Tensor, kinematic_pose: Tensor | None = None) -> Measured:
        """The pose source's pose of ``q (R, dof)`` for ``rows`` and its errors; counts the queries.

        ``kinematic_pose``: the arm's own pose of ``q`` where the caller has it already (the exact
        solver's linearisation); used instead of a second evaluation when the source is the arm itself.
        """
        self.queries[rows] += 1
        if self.pose_source is not None:
            u = self.pose_source(q)
        elif kinematic_pose is not None:
            u = kinematic_pose
        else:
            with torch.no_grad():
                u = self.arm.forward_kinematics(q)
        z = self.targets[rows]
        pe, re = pose_errors(u, z, self.target_rotations[rows])
        pe, re = torch.nan_to_num(pe, nan=math.inf), torch.nan_to_num(re, nan=math.inf)
        rot_ok = re <= self.config.rot_tol
        if self.config.position_only:
            rot_ok = torch.ones_like(rot_ok)
        return Measured(
            pose=u,
            pos_err=pe,
            rot_err=re,
            converged=(pe <= self.config.pos_tol) & rot_ok,
            sq=((u - z) ** 2).mean(-1),
            objective=(self.weights * (z - u) ** 2).sum(-1),
        )

    def model_pose(self, q: Tensor) -> Tensor:
        """``(R, 9)`` the learned model's pose estimate at ``q``, float64 (one forward pass)."""
        assert self.model is not None
        with torch.no_grad():
            return self.model(q.to(self.model_dtype)).to(torch.float64)

    def model_jacobian(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """``(y (R, 9), J (R, 9, dof))`` of the learned model at ``q``, float64."""
        assert self.model is not None
        return jacobian(self.model, q, self.model_dtype)


def take_due(flags: Tensor, rows: Tensor) -> Tensor | None:
    """Positions within ``rows`` whose ``flags`` are set, the flags cleared; ``None`` if there are none.
    (A solver's work that waits for a row's next step, so that rows due it are served in one call.)"""
    due = flags[rows]
    if not bool(due.any()):
        return None
    i = due.nonzero()[:, 0]
    flags[rows[i]] = False
    return i


class Solver(ABC):
    """One method's step rule and its per-row state (see the module docstring)."""

    name: ClassVar[str]
    summary: ClassVar[str]  # one line for ``dcmik solve --help``
    rank: ClassVar[int] = 100  # position in tables and help (the built-ins first)
    needs_model: ClassVar[bool] = True  # steps through the learned model
    needs_kinematics: ClassVar[bool] = False  # steps through the arm's own kinematics
    uses_feedback: ClassVar[bool] = True  # ``feedback=False`` changes what it does
    # the rows of ``dcmik eval``'s table this method contributes: row name → SolveConfig overrides
    eval_rows: ClassVar[dict[str, dict[str, Any]]] = {}

    def __init__(self, problem: Problem) -> None:
        self.problem = problem

    @classmethod
    def check(cls, arm: Arm, model: Model | None) -> None:
        """Refuse what this method cannot solve, before any work."""
        if cls.needs_model and model is None:
            raise FieldError("method", f"{cls.name} needs a model")
        if cls.needs_kinematics and not arm.has_kinematics:
            raise FieldError(
                "method", f"{cls.name} needs the arm's kinematics, but {arm.name} is known only by measurement"
            )

    @classmethod
    def label(cls, config: SolveConfig) -> str:
        """How a summary names this method with these settings."""
        return cls.name + ("" if config.feedback or not cls.uses_feedback else " (no feedback)")

    @abstractmethod
    def reset(self, rows: Tensor, q: Tensor, measured: Measured) -> None:
        """Rows ``rows`` begin at ``q (R, dof)`` with pose ``measured``: (re)initialise their state."""

    @abstractmethod
    def step(self, rows: Tensor, q: Tensor, measured: Measured) -> tuple[Tensor, Measured]:
        """One iteration of the searching ``rows`` at ``q (R, dof)``: their next joints and pose."""

    def after_iteration(self, tau: int, rows: Tensor, q: Tensor) -> None:  # noqa: B027 - optional hook
        """Called after iteration ``tau`` with the rows still searching and their joints."""


def eval_methods() -> dict[str, SolveConfig]:
    """Every registered method's rows of ``dcmik eval``'s table, in registry order."""
    out: dict[str, SolveConfig] = {}
    for name, cls in SOLVERS.items():
        for row, overrides in (cls.eval_rows or {name: {}}).items():
            out[row] = SolveConfig(method=name, **overrides)
    return out
