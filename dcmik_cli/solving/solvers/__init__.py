"""Batched inverse kinematics (docs/design.md §6): one loop, one small class per method.

:data:`SOLVERS` maps a method's name to its :class:`Solver` class; every module of this package is
imported here, so adding a method is adding one module with one class decorated by
:func:`register_solver` (a test or a user may also register one from outside). The built-in methods
come first (their ``rank``), in the order the tables show them: ``gradient`` (the paper's method), ``lm`` and ``exact``.
"""

from __future__ import annotations

import importlib
import pkgutil

from dcmik_cli.solving.solvers.base import Measured, PoseSource, Problem, Solver, eval_methods
from dcmik_cli.solving.solvers.config import SolveConfig, SolveResult, check_lock, parse_lock
from dcmik_cli.solving.solvers.loop import RESTART_STREAM, largest_joint_step, solve, solve_sequence
from dcmik_cli.solving.solvers.ops import (
    Model,
    damped_step,
    feedback_gains,
    gradient_metric,
    input_gradient,
    jacobian,
    model_dtype,
    pose_weights,
)
from dcmik_cli.solving.solvers.registry import SOLVERS, register_solver

for _module in pkgutil.iter_modules(__path__):
    importlib.import_module(f"{__name__}.{_module.name}")

__all__ = [
    "RESTART_STREAM",
    "SOLVERS",
    "Measured",
    "Model",
    "PoseSource",
    "Problem",
    "SolveConfig",
    "SolveResult",
    "Solver",
    "check_lock",
    "damped_step",
    "eval_methods",
    "feedback_gains",
    "gradient_metric",
    "input_gradient",
    "jacobian",
    "largest_joint_step",
    "model_dtype",
    "parse_lock",
    "pose_weights",
    "register_solver",
    "solve",
    "solve_sequence",
]
