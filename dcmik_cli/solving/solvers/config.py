"""What one inverse solve is asked (:class:`SolveConfig`) and what it returns (:class:`SolveResult`).

The configuration validates itself on construction and names the field it refuses
(:class:`~dcmik_cli.errors.FieldError`); the command line maps fields to flags. One flat record for
every method, so a solution file's ``solver`` metadata reads the same whatever the method; each solver
reads only the fields it uses (docs/design.md §6).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from dcmik_cli.errors import DcmikError, FieldError
from dcmik_cli.settings import at_least, non_negative, one_of, positive, setting, validate, within
from dcmik_cli.solving.solvers.registry import SOLVERS

# What a user of the command line and the API gets without asking: 3 restart rows per target
# that sleep until its first start stalls, so a target its first start solves costs what it did without
# them (1,000 random targets, exact, 500 iterations: Panda 79.9 % -> 100 %, UR5 86.5 % -> 100 %).
# SolveConfig's own defaults stay one start, the loop's plain contract (tests and `dcmik eval` rely on it).
USER_RESTARTS = 3
USER_LAZY_RESTARTS = True


def _check_lock(name: str, lock: Any) -> None:
    if any(isinstance(j, bool) or not isinstance(j, (int, np.integer)) for j in lock):
        raise FieldError(name, f"must list joint indices, got {lock!r}")
    if len(set(lock)) != len(lock):
        raise FieldError(name, f"lists a joint twice: {','.join(map(str, lock))}")


def _method_help() -> str:  # from the registry when the help is shown: a method registered later shows too
    return "the solver — " + SOLVERS.choices(lambda cls: cls.summary, "; ", "{name}: {text}")


DAMPED = ("lm", "exact", "fd")
PLANT_POLICIES = ("model-first", "per-step")  # SolveConfig.plant_policy (solvers/model_first.py)
GRADIENT = ("gradient",)


@dataclass(frozen=True)
class SolveConfig:
    """Settings of one inverse solve (docs/design.md §6); validated on construction.

    Every field is a :func:`~dcmik_cli.settings.setting`: its default, bound, help, flag and the methods
    that read it are said here once, and ``dcmik solve``'s options are made from them (a field with
    ``flag=None`` is set from something else: ``--trace FILE``, ``--lock J,...``, the targets)."""

    method: str = setting("gradient", _method_help, check=one_of(lambda: SOLVERS))
    iterations: int = setting(500, "iterations per target", check=at_least(1))
    eta: float = setting(0.2, "step size η", check=positive, methods=GRADIENT)
    momentum: float = setting(0.5, "momentum μ", check=within(0, 1, low_open=False, high_open=True), methods=GRADIENT)
    feedback: bool = setting(True, "correct the desired output with the true pose", negatable=True)
    gamma_pos: float = setting(1.0, "feedback weight γ of the position", check=non_negative)
    gamma_rot: float = setting(1.0, "feedback weight γ of the orientation", check=non_negative)
    # lm / exact / fd: the initial λ, adaptive per target; gradient: the metric's ε
    damping: float = setting(1e-2, "initial damping λ; gradient: the metric's ε", check=positive, methods=DAMPED)
    # gradient: no joint moves by more than this fraction of its range per iteration
    step_cap: float = setting(
        0.05,
        "largest move of a joint per iteration, share of its range",
        check=within(0, 1, low_open=True, high_open=False),
        methods=GRADIENT,
    )
    lock: tuple[int, ...] = setting((), "joint indices that keep their start value", check=_check_lock, flag=None)
    restarts: int = setting(
        0, "extra random starts per target; the best is kept", check=at_least(0), user_default=USER_RESTARTS
    )
    pos_tol: float = setting(1e-3, "success: position error in arm lengths", check=positive, flag=None)
    rot_tol: float = setting(0.01, "success: orientation error (rad)", check=positive)
    seed: int = setting(0, "random seed (targets, restarts)", check=at_least(0))
    trace: bool = setting(False, "keep every iteration's errors of every target", flag=None)
    trace_q: bool = setting(False, "also trace the joint values")
    # the weight of the six orientation rows against the three position rows
    rot_weight: float = setting(0.5, "weight of the orientation rows against the position rows", check=positive)
    # gradient: the refresh period of the loss metric; 0 = the paper's plain loss
    metric_every: int = setting(
        10, "refresh the loss metric every K iterations; 0 = plain loss", check=at_least(0), methods=GRADIENT
    )
    patience: int = setting(
        10, "restart rows begin anew after K iterations without progress; 0: never", check=at_least(0)
    )
    # orientation ignored in the solve and in success (targets of 3 numbers): set from the targets
    position_only: bool = setting(False, "ignore orientation in the solve and in success", flag=None)
    # lm: the model's Jacobian is taken every K accepted steps, Broyden-updated between
    jacobian_every: int = setting(
        1, "fresh model Jacobian every K accepted steps (Broyden between)", check=at_least(1), methods=("lm",)
    )
    lazy_restarts: bool = setting(
        False,
        "restart rows wait until the first start stalls (fewer plant rows), or run from the start",
        negatable="eager_restarts",  # --lazy-restarts/--eager-restarts
        user_default=USER_LAZY_RESTARTS,
    )
    # lm, gradient with feedback: model-only steps per measured pose (z̃ held fixed)
    inner_steps: int = setting(
        1, "with feedback: model-only steps per measured pose", check=at_least(1), methods=("lm", "gradient")
    )
    # lm: the starts ranked by the learned model (starts.pool_starts): start 0 (where none is given) and the
    # restarts from the nearest of this many fixed uniform joint vectors by the model's pose
    start_pool: int = setting(
        0,
        "start from the nearest of this many joint vectors by the model's pose, restarts from the next; 0: off",
        check=at_least(0),
        methods=("lm",),
    )
    # lm, gradient: begin where the exact solve on the arm's own kinematics ends (solvers/exact_start.py)
    exact_start: bool = setting(
        False,
        "begin at the exact solve's answer on the arm's own kinematics (its URDF or chain; from the start, with "
        "the restarts), then solve on the model from there",
        methods=("lm", "gradient"),
    )
    stall_iterations: int = setting(
        100, "a row whose best error gains < 0.1 % in K iterations stops, stalled; 0: never", check=at_least(0)
    )
    # with a plant (docs/design.md §6.6): model-first searches on the model and moves the plant only to its
    # answers, re-aimed by the measured error; per-step measures the plant at every search step (eq. 4)
    plant_policy: str = setting(
        "model-first",
        "with a plant: search on the model and move the plant to its answers (model-first), "
        "or measure the plant at every search step, the paper's eq. 4 (per-step)",
        check=one_of(lambda: PLANT_POLICIES),
    )
    max_moves: int = setting(
        10,
        "model-first: plant moves per target at most; a target still off then is reported as out of moves",
        check=at_least(1),
    )

    def __post_init__(self) -> None:
        validate(self)
        if self.trace_q and not self.trace:
            object.__setattr__(self, "trace", True)

    def to_json(self) -> dict[str, Any]:
        """The settings as a plain JSON object (solution metadata)."""
        # every field is a scalar or the lock tuple: no deep copy (asdict's cost a tenth of a solve's call)
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["lock"] = [int(j) for j in self.lock]
        return d


# The loop's constants (solvers/loop.py; solvers/fast_exact.py, the same loop compiled, reads them too)
STALL_GAIN = 0.9  # a restart row stalls when its error stays above this fraction for `patience` iterations
STALL_REL = 1e-3  # the stall stop: a row whose best error gains less than this fraction in `stall_iterations`
PAD_LIMIT = 100_000  # curves of solves that stop early are padded to `iterations + 1` up to this length
# random restarts draw from their own stream of the seed, so that they never repeat the joint vectors
# of targets drawn with ``default_rng(seed)`` (which would hand the solver the answers)
RESTART_STREAM = 0x5EED
POOL_STREAM = 0x9001  # the start pool's joint vectors (`start_pool`): a stream of their own

# How :meth:`SolveResult.concat` joins a field of several results (``dataclasses.field`` metadata "join"):
ROWS = {"join": "rows"}  # one row per target, axis 0
TRACE = {"join": "trace"}  # (iterations + 1, N, ...): targets on axis 1, time on axis 0
CURVE = {"join": "curve"}  # (iterations + 1,): the mean over targets
SLOWEST = {"join": "max"}  # the seconds of parts that ran side by side: the slowest part's


@dataclass
class SolveResult:
    """The solutions of one call, one row per target (the best start of each).

    Every field says in its metadata how the results of several parts of one call (target shards of
    processes, the targets of a sequence) join: :meth:`concat` and :meth:`select` are written from
    those, so a new field is joined wherever results are joined.
    """

    q: np.ndarray = field(metadata=ROWS)  # (N, dof) float64, within the limits
    pose: np.ndarray = field(metadata=ROWS)  # (N, 9) true forward kinematics of q (or the plant's measured pose)
    pos_err: np.ndarray = field(metadata=ROWS)  # (N,) arm lengths
    rot_err: np.ndarray = field(metadata=ROWS)  # (N,) radians
    iterations: np.ndarray = field(metadata=ROWS)  # (N,) int64: iterations the returned row ran until it froze
    converged: np.ndarray = field(metadata=ROWS)  # (N,) bool: pos_err <= pos_tol and rot_err <= rot_tol
    # (iterations + 1,) pose MSE (docs/design.md §4) per iteration, [0] = the starts; like the traces it
    # follows each returned row's best pose so far (what the solve would return if stopped then), and a
    # row that froze keeps its final value
    mse_curve: np.ndarray = field(metadata=CURVE)
    # (iterations + 1, N): each target's pose MSE, mse_curve = its mean
    trace_mse: np.ndarray | None = field(default=None, metadata=TRACE)
    trace_pos_err: np.ndarray | None = field(default=None, metadata=TRACE)  # (iterations + 1, N)
    trace_rot_err: np.ndarray | None = field(default=None, metadata=TRACE)  # (iterations + 1, N)
    trace_q: np.ndarray | None = field(default=None, metadata=TRACE)  # (iterations + 1, N, dof)
    seconds: float = field(default=0.0, metadata=SLOWEST)
    # (N,) the start each returned row came from (0: the base start)
    restart: np.ndarray | None = field(default=None, metadata=ROWS)
    # (N,) int64: rows of joint values this target's solve passed to the pose source (all its starts)
    plant_queries: np.ndarray | None = field(default=None, metadata=ROWS)
    # (N,) bool: the target's search stopped because no start's best error improved any more (the stall
    # stop, ``stall_iterations``), not because it succeeded or ran out of iterations
    stalled: np.ndarray | None = field(default=None, metadata=ROWS)
    # (N,) bool: under the model-first policy (solvers/model_first.py), the target was still off after
    # ``max_moves`` moves of the plant; None without it
    out_of_moves: np.ndarray | None = field(default=None, metadata=ROWS)

    @property
    def success_rate(self) -> float:
        return float(np.mean(self.converged)) if len(self.converged) else 0.0

    @property
    def targets_per_s(self) -> float:
        return len(self.q) / max(self.seconds, 1e-9)

    def __len__(self) -> int:
        return len(self.q)

    @classmethod
    def concat(cls, parts: Sequence[SolveResult]) -> SolveResult:
        """One result of the targets of ``parts`` in their order (parts of one call: the same settings).

        Per-target fields and traces are concatenated along their target axis; the MSE curve is the
        target-weighted mean of the parts' curves; the seconds are the slowest part's (parts that ran
        side by side; a caller that ran them one after the other sets its own). Curves and traces of
        different lengths (a solve that stopped early past ``PAD_LIMIT``) are padded with their final
        values to the longest, as the loop pads its own.
        """
        if not parts:
            raise ValueError("SolveResult.concat needs at least one part")
        n = np.array([len(p) for p in parts], dtype=np.float64)
        length = max(len(p.mse_curve) for p in parts)
        out: dict[str, Any] = {}
        for f in fields(cls):
            values = [getattr(p, f.name) for p in parts]
            join = f.metadata["join"]
            if join == "max":
                out[f.name] = max(values)
                continue
            if all(v is None for v in values):
                out[f.name] = None
                continue
            if any(v is None for v in values):
                raise ValueError(f"SolveResult.concat: {f.name} is missing in some parts")
            if join == "rows":
                out[f.name] = np.concatenate(values, axis=0)
            elif join == "trace":
                out[f.name] = np.concatenate([_pad(v, length) for v in values], axis=1)
            else:  # "curve"; a part without targets (a rank with no share) has a NaN mean and no weight
                kept = [(v, k) for v, k in zip(values, n, strict=True) if k > 0] or [(values[0], 1.0)]
                weighted = np.stack([_pad(v, length) * k for v, k in kept])
                out[f.name] = weighted.sum(0) / sum(k for _, k in kept)
        return cls(**out)

    def select(self, rows: Any) -> SolveResult:
        """The result of the targets ``rows`` (an index array, a mask or a slice) alone; the MSE curve
        is their mean (from ``trace_mse``, which every solve keeps), the seconds the whole call's."""
        out: dict[str, Any] = {}
        for f in fields(self):
            value, join = getattr(self, f.name), f.metadata["join"]
            if value is None or join == "max":
                out[f.name] = value
            elif join == "rows":
                out[f.name] = value[rows]
            elif join == "trace":
                out[f.name] = value[:, rows]
        if self.trace_mse is None:
            raise ValueError("SolveResult.select needs trace_mse for the curve of the selected targets")
        out["mse_curve"] = out["trace_mse"].mean(axis=1)
        return type(self)(**out)


def _pad(x: np.ndarray, length: int) -> np.ndarray:
    """``x (T, ...)`` with its last entry repeated up to ``length`` entries."""
    if len(x) >= length:
        return x
    return np.concatenate([x, np.repeat(x[-1:], length - len(x), axis=0)])


def parse_lock(text: str | None, dof: int) -> tuple[int, ...]:
    """``"0,3,5"`` as joint indices, checked against ``dof``; raises :class:`FieldError`."""
    if text is None or text.strip() == "":
        return ()
    items = [s.strip() for s in text.split(",")]
    try:
        lock = tuple(int(s) for s in items)
    except ValueError:
        raise FieldError("lock", f"must be comma-separated joint indices, got {text!r}") from None
    check_lock(lock, dof)
    return lock


def check_lock(lock: tuple[int, ...], dof: int) -> None:
    bad = [j for j in lock if not 0 <= j < dof]
    if bad:
        raise FieldError("lock", f"index {bad[0]} is out of range: the arm has joint values 0..{dof - 1}")
    if len(set(lock)) != len(lock):
        raise FieldError("lock", "lists a joint twice")


__all__ = ["DcmikError", "SolveConfig", "SolveResult", "check_lock", "parse_lock"]
