"""The API's per-call path: the fixed work of a solve done once per set of settings, so that one call
near a seed is one compiled call (:class:`~dcmik_cli.solving.solvers.fast_exact.MetresSolve`), with
every check :func:`~dcmik_cli.application.service.run_solve` makes, where the engine is the compiled one
(:func:`~dcmik_cli.solving.solvers.engines.choose`), or, for an exported model read without torch, the plain one
(:class:`~dcmik_cli.solving.solvers.plain.PlainMetresSolve`)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from dcmik_cli.application.service import Rig, finish_config, model_warning, pose_source
from dcmik_cli.errors import DcmikError
from dcmik_cli.lazytorch import torch
from dcmik_cli.learning.exported_net import ExportedNet
from dcmik_cli.solving.solvers import SolveConfig


def kernel_checks(arm: Any) -> tuple[float, ...]:
    """The metres kernels' ``checks`` of ``arm`` (:class:`~dcmik_cli.solving.solvers.fast_exact.MetresSolve`):
    ``[scale, max coordinate, reach (arm lengths), start slack, half-turn w]``, the reference path's refusals."""
    from dcmik_cli.geometry.units import HALF_TURN_W
    from dcmik_cli.limits import MAX_COORDINATE
    from dcmik_cli.solving.solutions import START_SLACK

    tool = getattr(arm, "tool", None)  # as check_reach: a tool frame reaches its offset farther
    reach = 1.0 + (float(np.linalg.norm(tool.xyz)) / arm.scale if tool is not None else 0.0)
    return (float(arm.scale), MAX_COORDINATE, reach, START_SLACK, HALF_TURN_W)


def fast_solver(
    rig: Rig,
    config: SolveConfig,
    position_only: bool,
    lock: str | Sequence[int] | None,
    tolerance: tuple[float | None, float | None],
    device: Any,
    max_rows: int,
) -> Any:
    """The fixed work of :func:`run_solve` for one set of settings, done once: a
    :class:`~dcmik_cli.solving.solvers.fast_exact.MetresSolve` of ``config`` finished as :func:`run_solve`
    finishes it, for up to ``max_rows`` targets at a time, where its engine is the compiled one
    (:func:`~dcmik_cli.solving.solvers.engines.choose`) on the arm's own kinematics with no guidance to
    give but the reach (which the kernel tests); ``None`` otherwise, and where :func:`run_solve` would
    refuse the settings (it then says why); ``tolerance`` is ``(pos_tol, pos_tol_m)`` as a
    :class:`SolveRequest` takes them. Its callers check per call that they run in one process."""
    from dcmik_cli.limits import check_memory
    from dcmik_cli.solving.solvers import exact_start, fast_exact
    from dcmik_cli.solving.solvers.config import check_lock
    from dcmik_cli.solving.solvers.engines import choose
    from dcmik_cli.solving.solvers.loop import solve_bytes, solve_size
    from dcmik_cli.solving.starts import default_start

    if exact_start.wanted(config):  # the exact solve's plan, then the learned one's from its answers
        first = fast_solver(rig, exact_start.exact_config(config), position_only, lock, tolerance, device, max_rows)
        second = fast_solver(rig, exact_start.learned_config(config), position_only, lock, tolerance, device, max_rows)
        return None if first is None or second is None else SeededSolve(first, second)
    arm = rig.arm
    try:
        source, judged_on = pose_source(rig, config)
        pos_tol, pos_tol_m = tolerance
        config = finish_config(config, arm, np.array([bool(position_only)]), lock, pos_tol_m, pos_tol)
        check_lock(tuple(config.lock), arm.dof)
        rows = max_rows * (config.restarts + 1)
        check_memory(solve_bytes(arm, rows, config, rig.model), solve_size(max_rows, config))
    except DcmikError:
        return None
    if source is not None or judged_on != "kinematics" or not len(config.lock) < arm.dof:
        return None
    exported = isinstance(rig.model, ExportedNet)  # its solve in the plain library, torch never imported
    if exported and choose(arm, config, device, None, rig.model, max_rows) != "plain":
        return None
    if not exported and choose(arm, config, torch.device(device), None, rig.model, max_rows, plain=False) != "compiled":
        return None
    if model_warning(rig, config, judged_on):
        return None
    checks = kernel_checks(arm)
    if exported:
        from dcmik_cli.solving.solvers.plain import PlainMetresSolve

        return PlainMetresSolve.make(arm, config, default_start(arm), checks, rig.model)
    return fast_exact.MetresSolve.make(arm, config, default_start(arm), checks, rig.model)


class SeededSolve:
    """The per-call solve of ``exact_start`` (:mod:`~dcmik_cli.solving.solvers.exact_start`): the exact
    solve's plan on the arm's kinematics, then the learned solve's from its answers; called as one
    :class:`~dcmik_cli.solving.solvers.fast_exact.MetresSolve` (its ``config`` the learned one's, with
    ``exact_start``), the answer :func:`~dcmik_cli.solving.solvers.exact_start.joined`'s."""

    def __init__(self, first: Any, second: Any) -> None:
        import dataclasses

        self.first, self.second = first, second
        self.config = dataclasses.replace(second.config, exact_start=True)

    def __call__(self, poses: np.ndarray, start: np.ndarray | None) -> Any:
        import time

        from dcmik_cli.solving.solvers.exact_start import joined

        t0 = time.perf_counter()
        seed = self.first(poses, start)
        if seed is None:
            return None
        done = self.second(poses, seed[0].q)
        if done is None:
            return None
        result, xyzquat, pose9 = done
        return joined(seed[0], result, t0), xyzquat, pose9
