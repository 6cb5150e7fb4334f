"""The compiled exact, lm and gradient solves without torch (start-up): what
:func:`dcmik_cli.solving.solvers.loop.solve` does, where it would hand an exact solve, or an lm solve with its
model, to its kernel (:func:`~dcmik_cli.solving.solvers.fast_exact.eligible`), and a gradient solve with feedback
(the loop's to rounding), on numpy arrays and the plain compiled library
(:func:`~dcmik_cli.solving.solvers.fast_exact.plain_kernel`); the model is an exported one read without torch
(:class:`~dcmik_cli.learning.exported_net.ExportedNet`, :func:`~dcmik_cli.solving.solvers.fast_exact.plain_net`).

:func:`solve_plain` makes the loop's checks first, in the loop's order and with its words (the method,
the kinematics, the lock, the targets' and the start's shapes and values, the memory), then the kernel's
solve; the application layer (:func:`dcmik_cli.application.service.solve_sharded`) calls it before the loop, which
runs wherever it answers ``None``. tests/test_startup.py holds its files to the torch path's, byte for byte.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from dcmik_cli.limits import check_memory
from dcmik_cli.solving.solvers import exact_start, fast_exact
from dcmik_cli.solving.solvers.config import SolveConfig, SolveResult
from dcmik_cli.solving.solvers.engines import choose
from dcmik_cli.solving.solvers.loop import check_request, solve_bytes, solve_size
from dcmik_cli.solving.solvers.ops import as_rows
from dcmik_cli.solving.starts import default_start


def check_solve(arm: Any, config: SolveConfig, model: Any, pose_source: Any, targets: int | None, device: Any) -> None:
    """What a solve of ``targets`` targets refuses before it reads them (``None``: the memory left to each
    solve of a sequence): :func:`~dcmik_cli.solving.solvers.loop.check_request`, then the memory. The application
    layer asks it before its progress bar is drawn, so that a refusal leaves stdout empty."""
    check_request(arm, config, model, pose_source)
    if targets is not None:
        rows = targets * (config.restarts + 1)
        check_memory(solve_bytes(arm, rows, config, model), solve_size(targets, config), device)


def solve_plain(
    arm: Any,
    targets: np.ndarray,
    config: SolveConfig,
    model: Any = None,
    start: np.ndarray | None = None,
    device: Any = "cpu",
    on_iteration: Callable[[int, int], None] | None = None,
    pose_source: Any = None,
    first_target: int = 0,
    target_keys: np.ndarray | None = None,
) -> SolveResult | None:
    """:func:`~dcmik_cli.solving.solvers.loop.solve`'s answer (its arguments, numpy ``targets (N, 9)``
    and ``start``) through the plain library, or ``None`` where the loop must run it: not the ``plain``
    engine of :func:`~dcmik_cli.solving.solvers.engines.choose` (``model``, which exact does not use,
    counts in the memory estimate), or curves longer than it pads. ``target_keys``: the loop's (each target's
    own stream key). ``on_iteration`` is called once at the end, as the loop calls it after its compiled solve."""
    rows = len(targets) if np.ndim(targets) == 2 else 1
    keyed = target_keys is not None
    if choose(arm, config, device, pose_source, model, rows, keyed=keyed) != "plain":  # the one choice (engines.py)
        return None
    t0 = time.perf_counter()
    check_request(arm, config, model, pose_source)
    if exact_start.wanted(config):  # as the loop: this library's exact solve first, the learned one from its answer
        args = (arm, targets, config, model, start, device, on_iteration, pose_source, first_target, target_keys)
        return exact_start.seeded(solve_plain, t0, *args)
    z = np.ascontiguousarray(as_rows(targets, 9, None, "targets"))
    N = len(z)
    check_memory(solve_bytes(arm, N * (config.restarts + 1), config, model), solve_size(N, config), "cpu")
    base = default_start(arm)[None] if start is None else as_rows(start, arm.dof, N, "start")
    keys = None if target_keys is None else np.ascontiguousarray(target_keys, dtype=np.uint64)
    if keys is not None and keys.shape != (N,):
        raise ValueError(f"target_keys: {keys.shape} for {N} targets")
    result = fast_exact.plain_kernel(arm, config, z, np.ascontiguousarray(base), first_target, t0, model, keys)
    if result is not None and on_iteration is not None:
        on_iteration(config.iterations, 0)
    return result


class PlainMetresSolve(fast_exact.MetresSolve):
    """:class:`~dcmik_cli.solving.solvers.fast_exact.MetresSolve` through the plain library, for the API's per-call
    path with an exported model (:func:`dcmik_cli.application.percall.fast_solver`): the same fixed fields from numpy
    arrays (the same numbers as the torch ones: ``_settings_arrays``, the limits, the exported model's 13
    arrays), the plain library's ``dcmik_lm_solve_metres`` (or ``dcmik_exact_solve_metres``); a call is the
    parent's, torch never imported."""

    def _model_arrays(self, model: Any, config: SolveConfig) -> tuple[list[np.ndarray], np.ndarray]:
        """The exported model's 13 arrays and dims, as the parent passes the torch model's."""
        return list(model.net), model.dims

    @classmethod
    def c_function(cls, name: str) -> Any:
        """The plain library's build of the C function ``name`` (``None`` where it lacks it): the parent's
        ``make`` then declines, as for every setting it declines."""
        from dcmik_cli.kernels import fastkin

        lib = fastkin.plain_library()
        return getattr(lib, name, None) if lib is not None else None
