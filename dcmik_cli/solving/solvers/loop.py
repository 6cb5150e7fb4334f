"""The batched solve loop, written once for every method (docs/design.md §6.1).

**Rows.** All targets and all their starts are one batch: row ``k·N + i`` is start ``k`` of target ``i``.
Row ``i`` starts where asked (by default :func:`~dcmik_cli.solving.starts.default_start`: the middle of the
limits, unless a URDF arm is singular there) and runs the method as it is; the
``restarts`` extra rows of each target start from uniform random joints (locked joints at the base
start), and each of them begins again from new random joints when it stalls: its measured weighted
error falls by less than 10 % in ``patience`` iterations.

**Freezing.** A row freezes when it succeeds (within ``pos_tol`` and ``rot_tol`` of its target, judged
on the measured pose), and so do all other rows of its target: their work could not change the answer
from a failure to a success. The loop stops when every row is frozen or after ``iterations``.

**Answers.** Each row returns the best pose it visited (the closest pose found: for an unreachable
target, or a method without a descent guarantee), and the best row of each target wins (success
first, then the smallest ``pos_err + rot_err``): a target that any start solves comes back solved, and
one that none solves comes back at the closest pose of all its starts. A joint whose range spans a
full turn or more comes back as the equivalent angle within its limits nearest the target's start
(:func:`~dcmik_cli.geometry.kinematics.nearest_equivalent`; the same pose).

**Measuring.** Every pose the loop judges comes from the pose source: the arm's own kinematics, or a
plant (a simulator or a real arm) that the caller passes; each row counts the joint rows it passed to
the source (``SolveResult.plant_queries``).

**Storage.** Per-iteration curves and traces grow with the iterations actually run, not with the
``iterations`` asked for; when the loop ends early they are padded with their final values up to
``iterations + 1`` entries where that is at most ``PAD_LIMIT`` long.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, fields, replace
from typing import TYPE_CHECKING, cast

import numpy as np

from dcmik_cli.errors import DcmikError, FieldError
from dcmik_cli.geometry.arms import Arm
from dcmik_cli.geometry.kinematics import POSE_DIM, nearest_equivalent
from dcmik_cli.kernels import fastcell, fastkin
from dcmik_cli.lazytorch import torch
from dcmik_cli.limits import check_memory
from dcmik_cli.solving.solvers import exact_start, fast_exact
from dcmik_cli.solving.solvers.base import Measured, PoseSource, Problem, RowRecord
from dcmik_cli.solving.solvers.config import (  # the loop's constants live with the config: fast_exact reads them too
    PAD_LIMIT,
    POOL_STREAM,
    RESTART_STREAM,
    STALL_GAIN,
    STALL_REL,
    SolveConfig,
    SolveResult,
    check_lock,
)
from dcmik_cli.solving.solvers.engines import choose
from dcmik_cli.solving.solvers.ops import Model, as_batch, feedback_gains, model_dtype, pose_weights
from dcmik_cli.solving.solvers.registry import SOLVERS
from dcmik_cli.solving.starts import default_start, pool_starts

POOL_DRAWS = 3  # start_pool: each restart row begins from the ranked pool this many times, then at random

if TYPE_CHECKING:
    from torch import Tensor

FIRST_RESTARTS = 7  # the first point of a sequence: random restarts at least (8 starts)
_MASK = np.uint64(0xFFFFFFFFFFFFFFFF)


def _mix(x: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser on uint64 arrays (wrapping arithmetic)."""
    x = (x + np.uint64(0x9E3779B97F4A7C15)) & _MASK
    x = ((x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)) & _MASK
    x = ((x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)) & _MASK
    return x ^ (x >> np.uint64(31))


def counter_uniform(keys: list[np.ndarray], width: int) -> np.ndarray:
    """``(R, width)`` uniform floats in [0, 1), a pure function of each row's integer ``keys`` (each
    ``(R,)``): the random starts of a row depend on its seed, target, start and attempt only, not on
    which other rows share its batch, so a solve split over processes draws what one process draws."""
    with np.errstate(over="ignore"):
        h = np.zeros(len(keys[0]), dtype=np.uint64)
        for k in keys:
            h = _mix(h ^ np.asarray(k).astype(np.uint64))
        cols = np.arange(width, dtype=np.uint64)
        u = _mix(h[:, None] ^ _mix(cols)[None, :])
    return (u >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)


@dataclass
class Best(RowRecord):
    """Each row's best pose so far (what it returns), ``(B, ...)``: a :class:`Measured`'s fields but
    the objective, its joints and its score."""

    q: Tensor
    pose: Tensor  # the measured pose of q
    pos_err: Tensor
    rot_err: Tensor
    sq: Tensor
    converged: Tensor
    score: Tensor

    @classmethod
    def of(cls, q: Tensor, measured: Measured, score: Tensor) -> Best:
        """The best record of rows at ``q`` with pose ``measured`` and ``score`` (not copies)."""
        shared = {f.name: getattr(measured, f.name) for f in fields(cls) if hasattr(measured, f.name)}
        return cls(q=q, score=score, **shared)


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
    stall_ref: Tensor  # (B,) the best error at the row's last gain of STALL_REL (the stall stop)
    stall_since: Tensor  # (B,) iterations since that gain
    stalled: Tensor  # (B,) bool: frozen by the stall stop

    def store(self, rows: Tensor, q: Tensor, measured: Measured) -> None:
        """Rows ``rows`` are now at ``q`` with pose ``measured``."""
        self.q[rows] = q
        self.now.assign(rows, measured)

    def keep_best(self, rows: Tensor, problem: Problem) -> None:
        """Remember the current pose of ``rows`` where it is their best so far."""
        s = problem.score(self.now.select(rows))
        better = s < self.best.score[rows]
        r = rows[better]
        self.best.assign(r, Best.of(self.q[r], self.now.select(r), s[better]))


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


def solve_size(targets: int, config: SolveConfig) -> str:
    """How a refused solve size reads: what the user asked for."""
    return f"{targets:,} targets × {config.restarts + 1} starts"


def solve_bytes(arm: Arm, rows: int, config: SolveConfig, model: Model | None) -> float:
    """A generous estimate of a solve's memory in bytes before anything is allocated: the rows' state
    and Jacobians and the model's saved activations. The per-iteration curves and traces are not in
    it: they grow with the iterations actually run (8 bytes per row and iteration, more with traces),
    so a large ``iterations`` costs nothing when the rows converge early."""
    dof, f = arm.dof, 8.0
    per_row = f * (40 * dof + 9 * 9 + 9 * dof * 3 + 64)
    if model is not None:
        weights = getattr(model, "weights", None)  # an exported model's count (learning/exported_net.py)
        if not isinstance(weights, int):
            weights = sum(p.numel() for p in getattr(model, "parameters", lambda: [])())
        hidden = weights**0.5  # ~ layer width
        per_row += 4.0 * 40 * arm.steps * max(hidden, 64) * 2
    return rows * per_row


def check_request(arm: Arm, config: SolveConfig, model: Model | None, pose_source: PoseSource | None) -> None:
    """A solve's first checks, before its targets are read: the method's needs, kinematics or a plant for
    the feedback, the lock. Raises :class:`DcmikError`; shared with :func:`dcmik_cli.solving.solvers.plain.solve_plain`,
    so both refuse alike and in the same order."""
    SOLVERS[config.method].check(arm, model)
    if pose_source is None and not arm.has_kinematics:
        raise DcmikError(
            f"{arm.name} is known only by measurement: give a plant for the feedback, or solve without feedback"
        )
    check_lock(tuple(config.lock), arm.dof)
    if not len(config.lock) < arm.dof:
        raise FieldError("lock", f"locks all {arm.dof} joint values: nothing would move")
    exact_start.check(arm, config)


def solve(
    arm: Arm,
    targets: Tensor | np.ndarray,
    config: SolveConfig,
    model: Model | None = None,
    start: Tensor | np.ndarray | None = None,
    device: str | torch.device = "cpu",
    on_iteration: Callable[[int, int], None] | None = None,
    pose_source: PoseSource | None = None,
    first_target: int = 0,
    target_keys: np.ndarray | None = None,
) -> SolveResult:
    """Solve the inverse kinematics of every target pose in one batch (docs/design.md §6).

    ``targets (N, 9)``; ``model``: any differentiable callable ``q (B, dof) -> pose (B, 9)`` (needed by
    the methods that step through it; a :class:`~dcmik_cli.learning.model.PoseModel` on ``device``); ``start
    (N, dof)`` or ``(dof,)``, default :func:`~dcmik_cli.solving.starts.default_start`, projected onto the limits;
    ``pose_source``: where measured poses come from (default: the arm's own kinematics);
    ``first_target``: the index of ``targets[0]`` in a larger set split over processes (the random
    starts of target ``i`` are drawn for ``first_target + i``, so a split solve equals the whole);
    ``target_keys (N,)``: the keys of the targets' random streams in place of their indices (a target
    keyed by itself draws the same starts in any batch: :func:`~dcmik_cli.solving.solvers.model_first.target_keys`).
    ``on_iteration(τ, active_rows)`` is called after every iteration (progress bars). Raises
    :class:`DcmikError` on bad input.
    """
    t0 = time.perf_counter()
    dev = torch.device(device)
    check_request(arm, config, model, pose_source)
    if exact_start.wanted(config):  # the exact solve on the arm's kinematics first, the learned one from its answer
        args = (arm, targets, config, model, start, dev, on_iteration, pose_source, first_target, target_keys)
        return cast(SolveResult, exact_start.seeded(solve, t0, *args))  # the loop answers every solve
    z = as_batch(targets, POSE_DIM, None, "targets").to(dev)
    N, T = z.shape[0], config.iterations
    check_memory(solve_bytes(arm, N * (config.restarts + 1), config, model), solve_size(N, config), dev)
    keyed = target_keys is not None
    engine = choose(arm, config, dev, pose_source, model, N, keyed=keyed, plain=False)
    if engine == "compiled" and keyed:  # this loop, compiled, each target's streams keyed by its own key
        base = z.new_tensor(default_start(arm))[None] if start is None else as_batch(start, arm.dof, N, "start")
        keyed_result = keyed_kernel(arm, config, z, base, np.asarray(target_keys), t0, model)
        if keyed_result is not None:
            if on_iteration is not None:
                on_iteration(T, 0)
            return keyed_result
    elif engine == "compiled":
        # this loop, compiled (fast_exact.py), whose streams are keyed by the targets' indices
        base = z.new_tensor(default_start(arm))[None] if start is None else as_batch(start, arm.dof, N, "start")
        ranked = start_pool(arm, config, model, z, base, start is not None)
        if ranked is not None and start is None:
            base = ranked[:, 0].clone()
        offset = 0 if start is None else 1
        result = fast_exact.exact_solve(arm, config, z, base, first_target, t0, model, ranked, offset)
        if on_iteration is not None:
            on_iteration(T, 0)
        return result
    keys = first_target + np.arange(N) if target_keys is None else np.asarray(target_keys).astype(np.uint64)
    run = _Run(arm, config, model, z, start, pose_source, keys)
    for tau in range(1, T + 1):
        if not run.iterate(tau):
            break
        if on_iteration is not None:
            on_iteration(tau, int((~run.state.done & run.awake).sum()))
    if len(run.history.sq) < T + 1 and on_iteration is not None:  # every target froze early
        on_iteration(T, 0)
    return run.result(t0)


class _Run:
    """One solve of the loop in progress (:func:`solve` drives it): the rows (each target's first start,
    then its restarts), their random streams, the solver and its :class:`LoopState`, the history."""

    def __init__(
        self, arm: Arm, config: SolveConfig, model: Model | None, z: Tensor, start: Tensor | np.ndarray | None,
        pose_source: PoseSource | None, keys: np.ndarray,
    ) -> None:  # fmt: skip
        dev, f64 = z.device, torch.float64
        N, dof, starts = z.shape[0], arm.dof, config.restarts + 1
        self.arm, self.config, self.pose_source, self.keys = arm, config, pose_source, keys
        self.N, self.dof, self.starts, self.dev, self.has_start = N, dof, starts, dev, start is not None
        lower = torch.tensor(arm.lower, dtype=f64, device=dev)
        upper = torch.tensor(arm.upper, dtype=f64, device=dev)
        base = torch.as_tensor(default_start(arm), dtype=f64) if start is None else as_batch(start, dof, N, "start")
        self.base = torch.minimum(torch.maximum(base.to(dev).expand(N, dof).clone(), lower), upper)
        self.free = torch.ones(dof, dtype=torch.bool, device=dev)
        self.free[list(config.lock)] = False
        B = N * starts
        self.attempts = np.zeros(B, dtype=np.int64)  # how often each row has begun (its random stream's counter)
        self.lo_np, self.hi_np = arm.limits()
        self.ranked = start_pool(arm, config, model, z, self.base, start is not None)  # each target's ranked pool
        self.pooled = np.zeros(B, dtype=np.int64)  # the beginnings each row took from it
        if self.ranked is not None and start is None:
            self.base = self.ranked[:, 0].clone()
        self.all_rows = torch.arange(B, device=dev)
        restarts = self.random_starts(self.all_rows[N:], not config.lazy_restarts) if starts > 1 else None
        q = torch.cat([self.base, restarts]) if restarts is not None else self.base.clone()
        self.target_of = self.all_rows % N
        self.is_restart = self.all_rows >= N
        self.problem = Problem(
            arm=arm,
            config=config,
            model=model,
            model_dtype=model_dtype(model) if model is not None else f64,
            targets=z.repeat(starts, 1),
            lower=lower,
            upper=upper,
            free=self.free,
            locked_values=q[:, ~self.free].clone(),  # (B, locked): equal to the base start in every row
            weights=pose_weights(config.rot_weight, f64, dev, config.position_only),
            gains=feedback_gains(config.gamma_pos, config.gamma_rot, f64, dev),
            queries=torch.zeros(B, dtype=torch.long, device=dev),
            pose_source=pose_source,
        )
        self.solver = SOLVERS[config.method](self.problem)
        # lazy restarts: a target's restart rows sleep until its first start stalls (a plant is asked
        # nothing for targets the first start solves); asleep rows are neither measured nor stepped
        self.awake = ~self.is_restart if config.lazy_restarts else torch.ones(B, dtype=torch.bool, device=dev)
        now = _asleep(B, dof, dev)
        woke = self.all_rows[self.awake]
        first = self.problem.measure(q[woke], woke)
        now.assign(woke, first)
        zeros = torch.zeros(B, dtype=torch.long, device=dev)
        self.state = LoopState(
            q=q,
            now=now,
            reference=now.objective.clone(),
            since=zeros.clone(),
            iterations=zeros.clone(),
            done=torch.zeros(B, dtype=torch.bool, device=dev),
            best=Best.of(q, now, self.problem.score(now)).clone(),
            stall_ref=torch.zeros(B, dtype=f64, device=dev),
            stall_since=zeros.clone(),
            stalled=torch.zeros(B, dtype=torch.bool, device=dev),
        )
        self.state.stall_ref = best_error(self.state.best, config)
        self.solver.reset(woke, q[woke].clone(), first)
        self.history = History(config)
        self.freeze()
        self.history.record(self.state.best)

    def random_starts(self, rows: Tensor, begins: bool = True) -> Tensor:
        """Uniform random joints for ``rows`` (or their next members of the ranked pool); locked joints
        keep their base start. ``begins``: the rows begin there (a lazy row's first draw does not)."""
        config, N = self.config, self.N
        r = rows.cpu().numpy()
        self.attempts[r] += 1
        seed = np.full(len(r), config.seed)
        u = counter_uniform([seed, seed * 0 + RESTART_STREAM, self.keys[r % N], r // N, self.attempts[r]], self.dof)
        qs = torch.as_tensor(self.lo_np + u * (self.hi_np - self.lo_np), dtype=torch.float64, device=self.dev)
        qs[:, ~self.free] = self.base[rows % N][:, ~self.free]
        if self.ranked is not None and begins:
            k = r // N - (1 if self.has_start else 0) + config.restarts * self.pooled[r]
            take = k < self.ranked.shape[1]
            if take.any():
                qs[torch.as_tensor(take)] = self.ranked[torch.as_tensor(r[take] % N), torch.as_tensor(k[take])]
            self.pooled[r] += 1
        return qs

    def freeze(self) -> None:
        state = self.state
        solved = torch.zeros(self.N, dtype=torch.bool, device=self.dev)
        solved[self.target_of[state.now.converged]] = True
        # a solved target stops all its rows: the answer is a success whichever row found it
        state.done = state.done | state.now.converged | solved[self.target_of]

    def begin_again(self, rows: Tensor) -> None:
        """Stalled restart rows begin again from new random joints."""
        state = self.state
        state.keep_best(rows, self.problem)
        fresh = self.random_starts(rows)
        measured = self.problem.measure(fresh, rows)
        state.store(rows, fresh, measured)
        state.reference[rows], state.since[rows] = measured.objective, 0
        self.solver.reset(rows, fresh, measured)

    def iterate(self, tau: int) -> bool:
        """Iteration ``tau`` of every searching row; ``False`` where none was left to search."""
        state, config = self.state, self.config
        rows = (~state.done & self.awake).nonzero()[:, 0]
        if rows.numel() == 0:
            return False
        q_new, measured = self.solver.step(rows, state.q[rows], state.now.select(rows))
        state.store(rows, q_new, measured)
        state.iterations[rows] = tau
        state.keep_best(rows, self.problem)
        self.freeze()
        if config.restarts and config.patience and tau < config.iterations:
            self.restart_stalled(rows)
        if config.stall_iterations:
            stall_stop(state, config, self.awake, self.target_of, self.N)
        active = rows[~state.done[rows]]
        self.solver.after_iteration(tau, active, state.q[active])
        self.history.record(state.best)
        return True

    def restart_stalled(self, rows: Tensor) -> None:
        """Restart rows that gained too little for ``patience`` iterations begin again; with lazy
        restarts, a first start that stalls wakes its target's restart rows."""
        state, config, N, is_restart = self.state, self.config, self.N, self.is_restart
        active = rows[~state.done[rows]]
        gained = state.now.objective[active] < STALL_GAIN * state.reference[active]
        state.reference[active[gained]] = state.now.objective[active[gained]]
        state.since[active] = torch.where(gained, 0, state.since[active] + 1)
        stalled = active[is_restart[active] & (state.since[active] >= config.patience)]
        if config.lazy_restarts:  # a stalled first start wakes its target's restart rows
            first_stalled = active[~is_restart[active] & (state.since[active] >= config.patience)]
            sleepers = torch.zeros(N, dtype=torch.bool, device=self.dev)
            sleepers[self.target_of[first_stalled]] = True
            waking = self.all_rows[sleepers[self.target_of] & ~self.awake & ~state.done]
            self.awake[waking] = True
            stalled = torch.cat([stalled, waking])
        if stalled.numel():
            self.begin_again(stalled)
            self.freeze()

    def result(self, t0: float) -> SolveResult:
        """Each target's best row: its joints (the equivalent angles nearest the start), pose and records."""
        state, config, N, starts, dev = self.state, self.config, self.N, self.starts, self.dev
        state.keep_best(self.all_rows, self.problem)
        best, history = state.best, self.history
        winner = best.score.view(starts, N).argmin(dim=0)  # (N,): success first, then the error that counts
        sel = winner * N + torch.arange(N, device=dev)
        # a joint of a full turn or more answers with the equivalent angle nearest the start (one pose)
        q_out = nearest_equivalent(self.arm, best.q[sel], self.base)
        T = config.iterations
        length = T + 1 if T + 1 <= PAD_LIMIT else len(history.sq)
        # a lazy restart row that wins has no record before it woke: it shows its target's first start there
        asleep_then = torch.isinf(History.stacked(history.sq, sel, length))  # (length, N)
        first_rows = torch.arange(N, device=dev)

        def records_of(records: list[Tensor]) -> Tensor:
            x = History.stacked(records, sel, length)
            if not config.lazy_restarts:
                return x
            mask = asleep_then.reshape(*asleep_then.shape, *([1] * (x.ndim - 2)))
            return torch.where(mask, History.stacked(records, first_rows, length), x)

        def trace(records: list[Tensor] | None) -> np.ndarray | None:
            return None if records is None else records_of(records).cpu().numpy()

        if self.pose_source is None:
            with torch.no_grad():
                pose_out = self.arm.forward_kinematics(q_out)
        else:  # the pose the plant measured there: asking it again would move a real arm once more
            pose_out = best.pose[sel]
        return SolveResult(
            q=q_out.cpu().numpy(),
            pose=pose_out.cpu().numpy(),
            pos_err=best.pos_err[sel].cpu().numpy(),
            rot_err=best.rot_err[sel].cpu().numpy(),
            iterations=state.iterations[sel].cpu().numpy().astype(np.int64),
            converged=best.converged[sel].cpu().numpy().astype(bool),
            mse_curve=records_of(history.sq).mean(dim=1).cpu().numpy(),
            trace_mse=trace(history.sq),
            trace_pos_err=trace(history.pos_err),
            trace_rot_err=trace(history.rot_err),
            trace_q=trace(history.q),
            seconds=time.perf_counter() - t0,
            restart=winner.cpu().numpy().astype(np.int64),
            plant_queries=self.problem.queries.view(starts, N).sum(0).cpu().numpy().astype(np.int64),
            stalled=(state.stalled[sel] & ~best.converged[sel]).cpu().numpy(),
        )


NINE = {"exact": "dcmik_exact_solve_nine", "lm": "dcmik_lm_solve_nine", "gradient": "dcmik_gradient_solve_nine"}


def keyed_kernel(
    arm: Arm, config: SolveConfig, targets: Tensor, base: Tensor, keys: np.ndarray, t0: float, model: Model | None
) -> SolveResult | None:
    """The compiled solve of :func:`solve` (no start pool) with target ``i``'s restarts drawn from ``keys[i]``
    (``target_keys``): the extension's build of the plain library's C functions
    (:func:`~dcmik_cli.solving.solvers.fast_exact.nine_call`, the model's 13 arrays as numpy), so that an
    exported model's keyed solve is the same; ``None`` where this loop must run it (curves it does not pad)."""
    z, b = (np.ascontiguousarray(t.detach().cpu().numpy(), dtype=np.float64) for t in (targets, base))
    kernel = fastkin.bind_solve(fastkin.c_function(NINE[config.method]))
    net, dims = (None, None) if config.method == "exact" else fast_exact.model_arrays(model, arm.dof, config)
    return fast_exact.nine_call(kernel, arm, config, z, b, 0, t0, net, dims, np.ascontiguousarray(keys, np.uint64))


def start_pool(
    arm: Arm, config: SolveConfig, model: Model | None, z: Tensor, base: Tensor, given: bool
) -> Tensor | None:
    """lm's ranked start pool ``(N, keep, dof)`` (``config.start_pool``), or ``None``: the pool's joint
    vectors (a fixed draw of the seed's pool stream, locked joints at ``base``'s) nearest to each of the
    targets ``z (N, 9)`` by the model's pose (:func:`~dcmik_cli.solving.starts.pool_starts`), enough for start 0
    (unless ``given``) and ``POOL_DRAWS`` beginnings of every restart row."""
    if not (config.start_pool and config.method == "lm" and model is not None):
        return None
    f64, dev, N = torch.float64, z.device, z.shape[0]
    lo, hi = arm.limits()
    free = np.ones(arm.dof, dtype=bool)
    free[list(config.lock)] = False
    lower, upper = torch.as_tensor(lo, dtype=f64, device=dev), torch.as_tensor(hi, dtype=f64, device=dev)
    base = torch.minimum(torch.maximum(base.to(device=dev, dtype=f64).expand(N, arm.dof), lower), upper)
    m = np.arange(config.start_pool)
    u = counter_uniform([np.full(len(m), config.seed), np.full(len(m), POOL_STREAM), m], arm.dof)
    pool_q = torch.as_tensor(lo + u * (hi - lo), dtype=f64, device=dev)
    pool_q[:, ~free] = base[0, ~free]
    weights = pose_weights(config.rot_weight, f64, dev, config.position_only)
    compiled = fast_exact.pool_forward(model, arm.dof) if dev.type == "cpu" else None
    # fastcell's ranking (pool_rank: pool_starts' rank, CPU tensors); without it the distance matrix and topk
    ops = fastcell.ops() if dev.type == "cpu" else None
    rank = None if ops is None else ops.pool_rank
    keep = (0 if given else 1) + POOL_DRAWS * config.restarts
    ranked = pool_starts(pool_q, compiled or model, z, weights, keep, rank)
    ranked[:, :, ~free] = base[:, None, ~free]
    return ranked.contiguous()


def best_error(best: Best, config: SolveConfig) -> Tensor:
    """``(B,)`` each row's best error so far (the score's error part; 0 once it succeeded)."""
    e = best.pos_err + (0.0 if config.position_only else best.rot_err)
    return torch.where(best.converged, 0.0, torch.nan_to_num(e, nan=1e5, posinf=1e5))


def stall_stop(state: LoopState, config: SolveConfig, awake: Tensor, target_of: Tensor, targets: int) -> None:
    """Freeze the searching rows whose best error has not gained ``STALL_REL`` (relatively) in
    ``stall_iterations`` iterations, as stalled: an unreachable target stops at its closest pose instead
    of running every iteration. A target's asleep rows freeze with its last searching row."""
    searching = ~state.done & awake
    e = best_error(state.best, config)
    gained = e < (1.0 - STALL_REL) * state.stall_ref
    state.stall_ref = torch.where(searching & gained, e, state.stall_ref)
    state.stall_since = torch.where(searching, torch.where(gained, 0, state.stall_since + 1), state.stall_since)
    newly = searching & (state.stall_since >= config.stall_iterations)
    state.stalled |= newly
    state.done |= newly
    alive = torch.zeros(targets, dtype=torch.bool, device=state.done.device)
    alive[target_of[~state.done & awake]] = True
    state.done |= ~alive[target_of]


def _asleep(rows: int, dof: int, device: torch.device) -> Measured:
    """The measurement of rows not measured yet: no pose, infinitely far from their targets."""
    inf = torch.full((rows,), math.inf, dtype=torch.float64, device=device)
    return Measured(
        pose=torch.zeros(rows, POSE_DIM, dtype=torch.float64, device=device),
        pos_err=inf.clone(),
        rot_err=inf.clone(),
        converged=torch.zeros(rows, dtype=torch.bool, device=device),
        sq=inf.clone(),
        objective=inf.clone(),
    )


def solve_sequence(
    arm: Arm,
    targets: Tensor | np.ndarray,
    config: SolveConfig,
    model: Model | None = None,
    start: Tensor | np.ndarray | None = None,
    device: str | torch.device = "cpu",
    on_target: Callable[[int], None] | None = None,
    pose_source: PoseSource | None = None,
) -> SolveResult:
    """Solve ``targets (N, 9)`` in order, each from the previous target's solution (a trajectory).

    The first starts at ``start`` (one row, or :func:`~dcmik_cli.solving.starts.default_start`) and has at
    least ``FIRST_RESTARTS`` random restarts besides: a path whose first point fails starts every later
    point from a miss (a UR5's 40-point line from its stretched-out start: 0 %). Every later point starts
    at the answer before it, with ``config.restarts``, so consecutive solutions stay on one branch of the
    inverse kinematics. One :func:`solve` per target: the order is the point. ``on_target(i)`` after
    each. The result has one row per target, as from :func:`solve`; its curve is the mean of the
    targets' curves.
    """
    t0 = time.perf_counter()
    z = as_batch(targets, POSE_DIM, None, "targets")
    first = None if start is None else as_batch(start, arm.dof, 1, "start")
    opening = replace(config, restarts=max(config.restarts, FIRST_RESTARTS))
    results: list[SolveResult] = []
    for i in range(z.shape[0]):
        begin = first if not results else torch.from_numpy(results[-1].q)
        cfg = opening if not results else config
        results.append(solve(arm, z[i : i + 1], cfg, model, begin, device, pose_source=pose_source))
        if on_target is not None:
            on_target(i + 1)

    return replace(SolveResult.concat(results), seconds=time.perf_counter() - t0)


def largest_joint_step(q: np.ndarray) -> float:
    """The largest change of any joint value between consecutive rows of ``q (N, dof)`` (0 for N < 2)."""
    return float(np.abs(np.diff(q, axis=0)).max()) if len(q) > 1 else 0.0
