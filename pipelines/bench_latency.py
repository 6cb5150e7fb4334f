"""Single-call latency for `make bench`: one target per call through each library's Python
API, as code that calls IK in a control loop does, timed in CPU time (``time.process_time``) over
``calls`` calls after a warm-up; the solvers take turns call by call, so each meets the same spells of
a shared host.

Two kinds of start: ``near`` (a known solution moved by a small random offset, about what the previous
cycle of a control loop hands over: a few iterations) and ``random`` (uniform within the limits).
dcmik goes through :class:`dcmik_cli.application.api.IK` (``exact``, and ``lm`` with a learned model), with the
bench's settings and its tolerances (``exact`` takes IK.solve's per-call path: one compiled call, the
settings' fixed work done once per IK); roboticstoolbox and pinocchio as in :mod:`pipelines.bench_anchors`.
Success is judged by the bench's one check (:func:`pipelines.bench_ik.evaluate`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from dcmik_cli.geometry.arms import Arm
from dcmik_cli.geometry.units import pose9_to_metres
from dcmik_cli.solving.solvers import SolveConfig
from pipelines.bench_ik import POS_TOL, ROT_TOL, evaluate, make_targets

NEAR_OFFSET = 0.05  # rad (or m): the standard deviation of the near start's offset from a solution
LATENCY_SEED = 2121

OneCall = Callable[[int], np.ndarray]  # call i -> q (dof,)


def _starts(arm: Arm, q_true: np.ndarray, kind: str, rng: np.random.Generator) -> np.ndarray:
    lo, hi = arm.limits()
    if kind == "near":
        return np.clip(q_true + rng.normal(0.0, NEAR_OFFSET, q_true.shape), lo, hi)
    return arm.sample_joints(len(q_true), rng)


def dcmik_calls(arm: Arm, config: SolveConfig, model: Any, targets: torch.Tensor, starts: np.ndarray) -> OneCall:
    """``IK.solve`` of one pose per call, the bench's settings and tolerances."""
    from dcmik_cli.application.api import IK

    ik = IK(arm, model)
    xyz, quat = pose9_to_metres(arm, targets.numpy())
    poses = np.concatenate([xyz, quat], axis=1)
    options = {
        k: v
        for k, v in config.to_json().items()
        if k not in ("method", "restarts", "seed", "iterations", "trace", "trace_q", "lock", "pos_tol")
    }

    def call(i: int) -> np.ndarray:
        sol = ik.solve(
            poses[i],
            method=config.method,
            restarts=config.restarts,
            iterations=config.iterations,
            seed=config.seed,
            start=starts[i],
            pos_tol_m=POS_TOL * arm.scale,
            **{**options, "rot_tol": ROT_TOL},
        )
        return sol.q[0]

    return call


def rtb_calls(arm: Arm, targets: torch.Tensor, starts: np.ndarray) -> OneCall:
    from pipelines.bench_anchors import Rtb, _frames, rtb_tol

    r, T, tol = Rtb(arm), _frames(arm, targets), rtb_tol(arm, POS_TOL, ROT_TOL)
    return lambda i: r.solve(T[i], starts[i], tol)


def pinocchio_calls(arm: Arm, targets: torch.Tensor, starts: np.ndarray) -> OneCall:
    from pipelines.bench_anchors import Pin, _frames

    p, T, rng = Pin(arm), _frames(arm, targets), np.random.default_rng(0)
    return lambda i: p.solve(T[i], starts[i], POS_TOL * arm.scale, ROT_TOL, rng)


def latency_rows(
    arm_label: str,
    arm: Arm,
    dcmik: dict[str, tuple[SolveConfig, Any]],
    anchors: bool,
    calls: int = 100,
    warmup: int = 5,
    log: Callable[[str], None] | None = None,
) -> list[dict[str, Any]]:
    """``{arm, solver, start, cpu_ms_per_call, success, calls}`` for every solver and start kind.
    ``dcmik``: bench row name -> (settings, model or None); ``anchors``: add roboticstoolbox and pinocchio."""
    q_true, targets = make_targets(arm, calls + warmup, LATENCY_SEED)
    rows = []
    for kind in ("near", "random"):
        starts = _starts(arm, q_true, kind, np.random.default_rng(LATENCY_SEED + 1))
        fns = {name: dcmik_calls(arm, config, model, targets, starts) for name, (config, model) in dcmik.items()}
        if anchors:
            fns["roboticstoolbox"] = rtb_calls(arm, targets, starts)
            fns["pinocchio"] = pinocchio_calls(arm, targets, starts)
        for fn in fns.values():
            for i in range(warmup):
                fn(calls + i)
        cpu = dict.fromkeys(fns, 0.0)
        qs: dict[str, list[np.ndarray]] = {name: [] for name in fns}
        for i in range(calls):  # in turns, call by call
            for name, fn in fns.items():
                t0 = time.process_time()
                q = fn(i)
                cpu[name] += time.process_time() - t0
                qs[name].append(q)
        for name in fns:
            check = evaluate(arm, np.array(qs[name]), targets[:calls])
            row = {
                "arm": arm_label,
                "solver": name,
                "start": kind,
                "cpu_ms_per_call": round(1e3 * cpu[name] / calls, 4),
                "success": round(check.success_rate, 4),
                "calls": calls,
            }
            rows.append(row)
            if log is not None:
                ms = row["cpu_ms_per_call"]
                log(f"  latency {arm_label} {name} {kind}: {ms:.3f} ms/call, success {row['success']}")
    return rows
