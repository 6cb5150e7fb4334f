"""``exact_start``: a learned solve (``lm``, ``gradient``) that begins where the exact solve on the arm's
own kinematics ends (docs/design.md §6.2).

A learned model of an arm that also has kinematics (a URDF, a chain: the nominal arm of a real one, the
data's arm of a residual trained on a URDF's poses) is close to them: the exact solve — the closed-form
chain's damped least squares, compiled, from the given start with the restarts — lands within the model's
error of the model's answer, and the learned solve then has millimetres to go instead of the whole way
from a far start. The seed is exact's answer whether or not it met its tolerances (an unreachable pose's
best try is still a start). A model of measured data (a residual's too: its prior is the model's, not the
arm's kinematics) is refused.

:func:`exact_config` is the seed's settings: every field the exact method reads as the learned solve
has it (iterations, restarts, tolerances, damping, lock, seed), the learned methods' own fields at
their defaults; :func:`joined` is the answer of the two: the learned solve's, its ``iterations`` the sum
of both, its ``seconds`` the whole. Every front door runs it alike (the loop,
:func:`~dcmik_cli.solving.solvers.loop.solve`; the plain library, :func:`~dcmik_cli.solving.solvers.plain.solve_plain`;
the API's per-call :class:`~dcmik_cli.application.percall.SeededSolve`), each seeding with its own engine's
exact solve (the same kernel source), so a ``.pt`` and its ``.safetensors`` agree as without it.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable
from typing import Any

from dcmik_cli.errors import FieldError
from dcmik_cli.solving.solvers.config import SolveConfig, SolveResult


@functools.cache
def _methods() -> tuple[str, ...]:
    return next(f.metadata["methods"] for f in dataclasses.fields(SolveConfig) if f.name == "exact_start")


def wanted(config: SolveConfig) -> bool:
    """Whether ``config`` asks for the seed: ``exact_start`` with a method that reads it (the field's
    ``methods``; another method ignores it, as every method ignores the others' settings)."""
    return config.exact_start and config.method in _methods()


def check(arm: object, config: SolveConfig) -> None:
    """Refuse ``exact_start`` where there is no exact solve to begin at: an arm known only by measurement."""
    if wanted(config) and not getattr(arm, "has_kinematics", False):
        raise FieldError(
            "exact_start",
            f"needs the arm's own kinematics (a URDF or a chain); {getattr(arm, 'name', 'the arm')} is known only "
            "by measurement",
        )


def exact_config(config: SolveConfig) -> SolveConfig:
    """The seed's settings: ``config``'s fields that ``exact`` reads (no ``methods`` of their own, or
    ``exact`` among them), the rest at their defaults; no trace (the learned solve's is the answer's)."""
    keep = {
        f.name: getattr(config, f.name)
        for f in dataclasses.fields(config)
        if not f.metadata.get("methods") or "exact" in f.metadata["methods"]
    }
    return dataclasses.replace(
        type(config)(), **{**keep, "method": "exact", "exact_start": False, "trace": False, "trace_q": False}
    )


def learned_config(config: SolveConfig) -> SolveConfig:
    """The learned solve's own settings once the seed is found."""
    return dataclasses.replace(config, exact_start=False)


def joined(seed: SolveResult, result: SolveResult, t0: float) -> SolveResult:
    """The learned ``result`` with the seed's iterations added and the seconds since ``t0``."""
    return dataclasses.replace(result, iterations=seed.iterations + result.iterations, seconds=time.perf_counter() - t0)


def seeded(solve: Callable[..., SolveResult | None], t0: float, *args: Any) -> SolveResult | None:
    """The two solves through a front door's ``solve`` (the loop's :func:`~dcmik_cli.solving.solvers.loop.solve`,
    the plain library's ``solve_plain``: one signature), ``args`` its arguments from the arm on (``arm, targets,
    config, model, start, device, on_iteration, pose_source, first_target, target_keys``): the exact solve
    on the arm's kinematics (no model, progress or pose source), then the learned one from its answer;
    ``None`` where either answers ``None`` (the plain library declined). ``t0``: the call's start."""
    arm, targets, config, model, start, device, on_iteration, pose_source, first_target, keys = args
    seed = solve(arm, targets, exact_config(config), None, start, device, None, None, first_target, keys)
    if seed is None:
        return None
    learned = learned_config(config)
    result = solve(arm, targets, learned, model, seed.q, device, on_iteration, pose_source, first_target, keys)
    return None if result is None else joined(seed, result, t0)
