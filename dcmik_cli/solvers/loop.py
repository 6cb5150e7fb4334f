"""The batched solve loop, written once for every method (docs/design.md §6.1).

**Rows.** All targets and all their starts are one batch: row ``k·N + i`` is start ``k`` of target ``i``.
Row ``i`` starts where asked (the middle of the limits by default) and runs the method as it is; the
``restarts`` extra rows of each target start from uniform random joints (locked joints at the base
start), and each of them begins again from new random joints when it stalls: its measured weighted
error falls by less than 10 % in ``patience`` iterations.

**Freezing.** A row freezes when it succeeds (within ``pos_tol`` and ``rot_tol`` of its target, judged
on the measured pose); the restart rows of a target also freeze once any of its rows has succeeded,
while its base row runs on exactly as it would alone. The loop stops when every row is frozen or after
``iterations``.

**Answers.** Each row returns the best pose it visited (the closest pose found: for an unreachable
target, or a method without a descent guarantee), and the best row of each target wins (success
first, then the smallest ``pos_err + rot_err``), so restarts never return a worse answer than the first
start alone.

**Measuring.** Every pose the loop judges comes from the pose source: the arm's own kinematics, or a
plant (a simulator or a real arm) that the caller passes; each row counts the joint rows it passed to
the source (``SolveResult.plant_queries``).

**Storage.** Per-iteration curves and traces grow with the iterations actually run, not with the
``iterations`` asked for; when the loop ends early they are padded with their final values up to
``iterations + 1`` entries where that is at most ``PAD_LIMIT`` long.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from dcmik_cli.arms import Arm
from dcmik_cli.errors import DcmikError
from dcmik_cli.kinematics import POSE_DIM
from dcmik_cli.solvers.base import SOLVERS, Measured, PoseSource, Problem
from dcmik_cli.solvers.config import SolveConfig, SolveResult, check_lock
from dcmik_cli.solvers.ops import Model, as_batch, feedback_gains, model_dtype, pose_weights

STALL_GAIN = 0.9  # a restart row stalls when its error stays above this fraction for `patience` iterations
PAD_LIMIT = 100_000  # curves of solves that stop early are padded to `iterations + 1` up to this length

# random restarts draw from their own stream of the seed, so that they never repeat the joint vectors
# of targets drawn with ``default_rng(seed)`` (which would hand the solver the answers)
RESTART_STREAM = 0x5EED


@dataclass
class Best:
    """Each row's best pose so far (what it returns), ``(B, ...)``."""

    q: Tensor
    pose: Tensor  # the measured pose of q
    pos_err: Tensor
    rot_err: Tensor
    sq: Tensor
    converged: Tensor
    score: Tensor


def score_of(pos_err: Tensor, rot_err: Tensor, converged: Tensor) -> Tensor:
    """Success first, then the smallest ``pos_err + rot_err``: lower is better."""
    return torch.where(converged, 0.0, 1e6) + torch.nan_to_num(pos_err + rot_err, nan=1e5, posinf=1e5)


@dataclass
class LoopState:
    """The loop's per-row state; every tensor ``(B, ...)``, rows as in the module docstring."""

    q: Tensor  # (B, dof) current joints
    now: Measured  # their measured pose and errors
    reference: Tensor  # (B,) the weighted error at the last progress (stall detection)
    since: Tensor  # (B,) iterations since that progress
    iterations: Tensor  # (B,) the last iteration each row ran
    done: Tensor  # (B,) bool: frozen
    best: Best

    def store(self, rows: Tensor, q: Tensor, measured: Measured) -> None:
        """Rows ``rows`` are now at ``q`` with pose ``measured``."""
        self.q[rows] = q
        for name in ("pose", "pos_err", "rot_err", "converged", "sq", "objective"):
            getattr(self.now, name)[rows] = getattr(measured, name)

    def keep_best(self, rows: Tensor) -> None:
        """Remember the current pose of ``rows`` where it is their best so far."""
        now, best = self.now, self.best
        s = score_of(now.pos_err[rows], now.rot_err[rows], now.converged[rows])
        better = s < best.score[rows]
        r = rows[better]
        best.q[r], best.pose[r], best.sq[r] = self.q[r], now.pose[r], now.sq[r]
        best.pos_err[r], best.rot_err[r], best.converged[r], best.score[r] = (
            now.pos_err[r], now.rot_err[r], now.converged[r], s[better]
        )


class History:
    """Per-iteration records of every row's best so far, grown as the loop runs."""

    def __init__(self, config: SolveConfig) -> None:
        self.sq: list[Tensor] = []
        self.pos_err: list[Tensor] | None = [] if config.trace else None
        self.rot_err: list[Tensor] | None = [] if config.trace else None
        self.q: list[Tensor] | None = [] if config.trace_q else None

    def record(self, best: Best) -> None:
        self.sq.append(best.sq.clone())
        if self.pos_err is not None and self.rot_err is not None:
            self.pos_err.append(best.pos_err.clone())
            self.rot_err.append(best.rot_err.clone())
        if self.q is not None:
            self.q.append(best.q.clone())

    @staticmethod
    def stacked(records: list[Tensor], rows: Tensor, length: int) -> Tensor:
        """``(length, R, ...)``: the records of ``rows``, the last one repeated up to ``length``."""
        x = torch.stack([r[rows] for r in records])
        if length > len(records):
            x = torch.cat([x, x[-1:].expand(length - len(records), *x.shape[1:])])
        return x


def solve(
    arm: Arm,
    targets: Tensor | np.ndarray,
    config: SolveConfig,
    model: Model | None = None,
    start: Tensor | np.ndarray | None = None,
    device: str | torch.device = "cpu",
    on_iteration: Callable[[int, int], None] | None = None,
    pose_source: PoseSource | None = None,
) -> SolveResult:
    """Solve the inverse kinematics of every target pose in one batch (docs/design.md §6).

    ``targets (N, 9)``; ``model``: any differentiable callable ``q (B, dof) -> pose (B, 9)`` (needed by
    the methods that step through it; a :class:`~dcmik_cli.model.PoseModel` on ``device``); ``start
    (N, dof)`` or ``(dof,)``, default the middle of the limits, projected onto the limits;
    ``pose_source``: where measured poses come from (default: the arm's own kinematics).
    ``on_iteration(τ, active_rows)`` is called after every iteration (progress bars). Raises
    :class:`DcmikError` on bad input.
    """
    t0 = time.perf_counter()
    dev = torch.device(device)
    f64 = torch.float64
    method = SOLVERS[config.method]
    method.check(arm, model)
    if pose_source is None and not arm.has_kinematics:
        raise DcmikError(
            f"{arm.name} is known only by measurement: give a plant for the feedback, or solve without feedback"
        )
    check_lock(tuple(config.lock), arm.dof)
    z = as_batch(targets, POSE_DIM, None, "targets").to(dev)
    N, dof, starts, T = z.shape[0], arm.dof, config.restarts + 1, config.iterations
    lower = torch.tensor(arm.lower, dtype=f64, device=dev)
    upper = torch.tensor(arm.upper, dtype=f64, device=dev)

    base = torch.as_tensor(arm.middle(), dtype=f64) if start is None else as_batch(start, dof, N, "start")
    base = torch.minimum(torch.maximum(base.to(dev).expand(N, dof).clone(), lower), upper)
    free = torch.ones(dof, dtype=torch.bool, device=dev)
    free[list(config.lock)] = False
    rng = np.random.default_rng([config.seed, RESTART_STREAM])

    def random_starts(rows: Tensor) -> Tensor:
        """Uniform random joints for ``rows``; locked joints keep their base start."""
        qs = torch.as_tensor(arm.sample_joints(int(rows.numel()), rng), dtype=f64, device=dev)
        qs[:, ~free] = base[rows % N][:, ~free]
        return qs

    B = N * starts
    all_rows = torch.arange(B, device=dev)
    q = torch.cat([base, random_starts(all_rows[N:])]) if starts > 1 else base.clone()
    target_of = all_rows % N
    is_restart = all_rows >= N

    problem = Problem(
        arm=arm,
        config=config,
        model=model,
        model_dtype=model_dtype(model) if model is not None else f64,
        targets=z.repeat(starts, 1),
        lower=lower,
        upper=upper,
        free=free,
        locked_values=q[:, ~free].clone(),  # (B, locked): equal to the base start in every row
        weights=pose_weights(config.rot_weight, f64, dev),
        gains=feedback_gains(config.gamma_pos, config.gamma_rot, f64, dev),
        queries=torch.zeros(B, dtype=torch.long, device=dev),
        pose_source=pose_source,
    )
    solver = method(problem)

    now = problem.measure(q, all_rows)
    state = LoopState(
        q=q,
        now=now,
        reference=now.objective.clone(),
        since=torch.zeros(B, dtype=torch.long, device=dev),
        iterations=torch.zeros(B, dtype=torch.long, device=dev),
        done=torch.zeros(B, dtype=torch.bool, device=dev),
        best=Best(
            q=q.clone(),
            pose=now.pose.clone(),
            pos_err=now.pos_err.clone(),
            rot_err=now.rot_err.clone(),
            sq=now.sq.clone(),
            converged=now.converged.clone(),
            score=score_of(now.pos_err, now.rot_err, now.converged),
        ),
    )
    solver.reset(all_rows, q.clone(), now)
    history = History(config)

    def freeze() -> None:
        solved = torch.zeros(N, dtype=torch.bool, device=dev)
        solved[target_of[state.now.converged]] = True
        # a solved target stops its restart rows; its base row runs on exactly as it would alone, so
        # that the best of all rows is never worse than the base start's answer
        state.done = state.done | state.now.converged | (solved[target_of] & is_restart)

    def begin_again(rows: Tensor) -> None:
        """Stalled restart rows begin again from new random joints."""
        state.keep_best(rows)
        fresh = random_starts(rows)
        measured = problem.measure(fresh, rows)
        state.store(rows, fresh, measured)
        state.reference[rows], state.since[rows] = measured.objective, 0
        solver.reset(rows, fresh, measured)

    freeze()
    history.record(state.best)
    for tau in range(1, T + 1):
        rows = (~state.done).nonzero()[:, 0]
        if rows.numel() == 0:
            break
        q_new, measured = solver.step(rows, state.q[rows], _select(state.now, rows))
        state.store(rows, q_new, measured)
        state.iterations[rows] = tau
        state.keep_best(rows)
        freeze()
        if config.restarts and config.patience and tau < T:
            active = rows[~state.done[rows]]
            gained = state.now.objective[active] < STALL_GAIN * state.reference[active]
            state.reference[active[gained]] = state.now.objective[active[gained]]
            state.since[active] = torch.where(gained, 0, state.since[active] + 1)
            stalled = active[is_restart[active] & (state.since[active] >= config.patience)]
            if stalled.numel():
                begin_again(stalled)
                freeze()
        active = rows[~state.done[rows]]
        solver.after_iteration(tau, active, state.q[active])
        history.record(state.best)
        if on_iteration is not None:
            on_iteration(tau, int((~state.done).sum()))
    if len(history.sq) < T + 1 and on_iteration is not None:  # every target froze early
        on_iteration(T, 0)

    state.keep_best(all_rows)
    best = state.best
    winner = best.score.view(starts, N).argmin(dim=0)  # (N,): success first, then pos_err + rot_err
    sel = winner * N + torch.arange(N, device=dev)
    q_out = best.q[sel]
    length = T + 1 if T + 1 <= PAD_LIMIT else len(history.sq)

    def trace(records: list[Tensor] | None) -> np.ndarray | None:
        return None if records is None else History.stacked(records, sel, length).cpu().numpy()

    if pose_source is None:
        with torch.no_grad():
            pose_out = arm.forward_kinematics(q_out)
    else:  # the pose the plant measured there: asking it again would move a real arm once more
        pose_out = best.pose[sel]
    return SolveResult(
        q=q_out.cpu().numpy(),
        pose=pose_out.cpu().numpy(),
        pos_err=best.pos_err[sel].cpu().numpy(),
        rot_err=best.rot_err[sel].cpu().numpy(),
        iterations=state.iterations[sel].cpu().numpy().astype(np.int64),
        converged=best.converged[sel].cpu().numpy().astype(bool),
        mse_curve=History.stacked(history.sq, sel, length).mean(dim=1).cpu().numpy(),
        trace_mse=trace(history.sq),
        trace_pos_err=trace(history.pos_err),
        trace_rot_err=trace(history.rot_err),
        trace_q=trace(history.q),
        seconds=time.perf_counter() - t0,
        restart=winner.cpu().numpy().astype(np.int64),
        plant_queries=problem.queries.view(starts, N).sum(0).cpu().numpy().astype(np.int64),
    )


def _select(measured: Measured, rows: Tensor) -> Measured:
    return Measured(**{name: getattr(measured, name)[rows] for name in measured.__dataclass_fields__})
