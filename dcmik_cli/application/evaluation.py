"""The paper's evaluation (``dcmik eval``): every solver on the same reachable targets and starts,
pose-MSE convergence curves, success rates, and the paper's difficult conditions (docs/design.md §4).

The solvers compared are every registered method's ``eval_rows`` (:func:`dcmik_cli.solving.solvers.eval_methods`):
the paper's method with and without the feedback of eq. 4, the damped Gauss-Newton step on the learned
Jacobian, the exact-kinematics baseline, and any method registered beside them.

This module computes; :mod:`dcmik_cli.application.figures` draws and :mod:`dcmik_cli.application.report` writes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch

from dcmik_cli.application.service import Rig, solve_sharded
from dcmik_cli.errors import DcmikError, FieldError, ref
from dcmik_cli.geometry.arms import Arm
from dcmik_cli.geometry.kinematics import pose_errors
from dcmik_cli.learning import distributed
from dcmik_cli.learning.checkpoint import Checkpoint
from dcmik_cli.settings import at_least, setting, validate
from dcmik_cli.solving.solvers import SOLVERS, SolveConfig, SolveResult, eval_methods, solve

# The built-in rows of every table, side by side (a method registered later adds its own rows).
METHODS: dict[str, SolveConfig] = eval_methods()

FIGURE_TARGETS = 3


def _methods_help() -> str:  # from the registry when the help is shown: a method registered later shows too
    return f"comma-separated rows, default all: {', '.join(eval_methods())}"


def _check_methods(name: str, value: Any) -> None:
    known = eval_methods()
    unknown = [m for m in value if m not in known]
    if unknown or not value:
        raise FieldError(name, f"{', '.join(unknown) or '(none)'} unknown; choose from {', '.join(known)}")


@dataclass(frozen=True)
class EvalConfig:
    """Settings of one evaluation; validated on construction (fields, not flags).

    Every field is a :func:`~dcmik_cli.settings.setting` (default, bound, help, flag), and ``dcmik
    eval``'s options are made from them (docs/design.md §9.3). ``methods`` is the rows' names, or a text
    ``all`` / ``a,b`` (the flag's), parsed on construction."""

    targets: int = setting(100, "random reachable targets", check=at_least(1))
    iterations: int = setting(500, "solver iterations", check=at_least(1))
    seed: int = setting(0, "random seed", check=at_least(0))
    forward_samples: int = setting(2000, "fresh samples of the model's forward error", check=at_least(1), flag=None)
    methods: tuple[str, ...] = setting("all", _methods_help, check=_check_methods, option_type=str)
    conditions: bool = setting(True, "the paper's difficult cases", negatable=True)
    # the paper's protocol: one start per target
    restarts: int = setting(0, "extra random starts per target (paper: 0)", check=at_least(0))

    def __post_init__(self) -> None:
        if isinstance(self.methods, str):  # the flag's text: all, or comma-separated rows
            text = self.methods.strip()
            rows = tuple(eval_methods()) if text == "all" else tuple(m.strip() for m in text.split(",") if m.strip())
            object.__setattr__(self, "methods", rows)
        validate(self)


@dataclass
class Scenario:
    """One solved set of targets, kept with what its figures need."""

    name: str
    description: str
    targets: np.ndarray  # (N, 9)
    start: np.ndarray  # (N, dof)
    result: SolveResult
    locked: tuple[int, ...] = ()


@dataclass
class EvalOutcome:
    arm: Arm
    metrics: dict[str, Any]
    results: dict[str, SolveResult]
    targets: np.ndarray
    start: np.ndarray
    q_true: np.ndarray
    reach: Scenario | None = None  # a few of the targets again, with q traced, for the Fig. 4 figure
    conditions: list[Scenario] = field(default_factory=list)


def forward_errors(
    checkpoint: Checkpoint, samples: int, seed: int, device: torch.device | str = "cpu", plant: Any = None
) -> dict[str, float]:
    """The model's error on fresh uniform samples of its arm: ``forward_mse`` (the pose MSE, mean over
    the 9 components) and the position (arm lengths) and orientation (radians) error, median and p95
    (``forward_pos_median``, ``forward_pos_p95``, ``forward_rot_median``, ``forward_rot_p95``). The
    truth is the plant's measured pose where a plant is given."""
    arm = checkpoint.arm
    q = torch.from_numpy(arm.sample_joints(samples, np.random.default_rng(seed)))
    with torch.no_grad():
        truth = arm.forward_kinematics(q) if plant is None else plant(q)
        estimate = checkpoint.model(q.to(device=device, dtype=torch.float32)).double().cpu()
        pos, rot = (e.numpy() for e in pose_errors(estimate, truth.double()))
    return {
        "forward_mse": float(((estimate - truth) ** 2).mean()),
        "forward_pos_median": float(np.median(pos)),
        "forward_pos_p95": float(np.percentile(pos, 95)),
        "forward_rot_median": float(np.median(rot)),
        "forward_rot_p95": float(np.percentile(rot, 95)),
    }


def forward_mse(
    checkpoint: Checkpoint, samples: int, seed: int, device: torch.device | str = "cpu", plant: Any = None
) -> float:
    """The model's pose MSE (mean over the 9 components) on fresh uniform samples (:func:`forward_errors`)."""
    return forward_errors(checkpoint, samples, seed, device, plant)["forward_mse"]


def summarise(result: SolveResult) -> dict[str, Any]:
    """One row of the metrics table (docs/design.md §4)."""
    queries = result.plant_queries
    return {
        "success": float(np.mean(result.converged)),
        "mse": [float(v) for v in result.mse_curve],  # the mean over targets
        # the typical target beside the mean, which a few missed targets rule
        "mse_median": None if result.trace_mse is None else [float(v) for v in np.median(result.trace_mse, axis=1)],
        "targets": len(result.converged),
        "pos_err_median": float(np.median(result.pos_err)),
        "pos_err_p95": float(np.percentile(result.pos_err, 95)),
        "rot_err_median": float(np.median(result.rot_err)),
        "rot_err_p95": float(np.percentile(result.rot_err, 95)),
        "iterations_median": float(np.median(result.iterations)),
        "seconds": float(result.seconds),
        # pose-source rows per target (all starts), the yardstick of a real arm
        "plant_queries_median": None if queries is None else float(np.median(queries)),
        "plant_queries_p95": None if queries is None else float(np.percentile(queries, 95)),
    }


def _solve(
    checkpoint: Checkpoint, targets: np.ndarray, config: SolveConfig, start: np.ndarray, device: Any, plant: Any = None
) -> SolveResult:
    return solve(
        checkpoint.arm,
        torch.from_numpy(targets),
        config,
        model=checkpoint.model,
        start=torch.from_numpy(start),
        device=device,
        pose_source=plant,
    )


def difficult_conditions(
    checkpoint: Checkpoint, config: EvalConfig, device: Any, rng: np.random.Generator
) -> list[Scenario]:
    """The paper's Fig. 4, bottom row: an unreachable target, a heavily twisted start, locked joints.

    Each is solved with the paper's method (gradient with feedback), tracing q for the figures.
    """
    arm = checkpoint.arm
    lo, hi = arm.limits()
    iterations = config.iterations
    method = replace(eval_methods()["gradient"], iterations=iterations, trace=True, trace_q=True, seed=config.seed)
    q_goal, reachable = arm.random_targets(3, rng)
    middle = np.broadcast_to(arm.middle(), q_goal.shape).copy()

    # Unreachable: the reachable target's position pushed out to 1.5 arm lengths from the base.
    unreachable = reachable.copy()
    direction = unreachable[:, :3] / np.linalg.norm(unreachable[:, :3], axis=1, keepdims=True)
    unreachable[:, :3] = 1.5 * direction
    # Heavily twisted: start at 90 % of the way to alternating ends of every joint range.
    sign = np.where(np.arange(arm.dof) % 2 == 0, 1.0, -1.0)
    twisted = np.broadcast_to(0.5 * (lo + hi) + 0.45 * (hi - lo) * sign, q_goal.shape).copy()
    # Locked: the first third of the joint values frozen (at the goal's values, so the target stays
    # reachable however few joints the arm has); the others start at the middle and must compensate.
    locked = tuple(range(max(1, arm.dof // 3)))
    locked_start = middle.copy()
    locked_start[:, list(locked)] = q_goal[:, list(locked)]

    scenarios = [
        ("unreachable", "target 1.5 arm lengths from the base", unreachable, middle, method),
        ("twisted", "start twisted to 90 % of alternating joint limits", reachable, twisted, method),
        (
            "locked",
            f"joint values {locked[0]}..{locked[-1]} locked",
            reachable,
            locked_start,
            replace(method, lock=locked),
        ),
    ]
    out = []
    for name, description, targets, start, cfg in scenarios:
        result = _solve(checkpoint, targets, cfg, start, device)
        out.append(Scenario(name, description, targets, start, result, cfg.lock))
    return out


def evaluate(
    checkpoint: Checkpoint, config: EvalConfig, device: Any = "cpu", model_path: str = "", plant: Any = None
) -> EvalOutcome | None:
    """Solve ``config.targets`` reachable targets with every method from the same starts (split over
    the processes of a torchrun job; then only rank 0 gets the outcome, the others ``None``).

    ``plant``: targets, feedback, success and the forward MSE come from its measured pose;
    an arm known only by measurement needs one, and skips the methods that need its kinematics.
    """
    arm = checkpoint.arm
    rng = np.random.default_rng(config.seed)
    if plant is None and not arm.has_kinematics:
        raise DcmikError(f"{arm.name} is known only by measurement: evaluating it needs a plant ({ref('plant')})")
    if plant is None:
        q_true, targets = arm.random_targets(config.targets, rng)
    else:
        q_true = arm.sample_joints(config.targets, rng)
        targets = plant.poses(q_true)
        config = replace(
            config,
            methods=tuple(
                m
                for m in config.methods
                if arm.has_kinematics or not SOLVERS[eval_methods()[m].method].needs_kinematics
            ),
        )
    start = np.broadcast_to(arm.middle(), q_true.shape).copy()

    methods = eval_methods()
    results: dict[str, SolveResult] = {}
    # under torchrun every rank solves its share of the targets and rank 0 gathers them; the rest is rank 0's
    rig = Rig(arm, checkpoint.model, model_path, plant, getattr(plant, "spec", None))
    for name in config.methods:
        cfg = replace(methods[name], iterations=config.iterations, seed=config.seed, restarts=config.restarts)
        results[name] = solve_sharded(rig, targets, cfg, start=start, source=plant, device=device)  # type: ignore[assignment]
    if not distributed.is_main():
        return None

    t0 = time.perf_counter()
    fwd = forward_errors(checkpoint, config.forward_samples, config.seed + 1, device, plant)
    metrics: dict[str, Any] = {
        "arm": arm.name,
        "arm_kind": arm.kind,
        "dof": arm.dof,
        "arm_length_m": arm.scale if arm.unit == "m" else None,
        "model": model_path,
        "cell": checkpoint.config.cell,
        **fwd,  # forward_mse and the position / orientation error (arm lengths, radians)
        "forward_samples": config.forward_samples,
        "forward_mse_seconds": time.perf_counter() - t0,
        "targets": config.targets,
        "iterations": config.iterations,
        "seed": config.seed,
        "restarts": config.restarts,
        "success_thresholds": {"pos": 1e-3, "rot": 0.01},
        "judged_on": "plant" if plant is not None else "kinematics",
        "plant": getattr(plant, "spec", None),
        "methods": {name: summarise(r) for name, r in results.items()},
    }
    # The figure's targets solved again with q traced: each target's solve is independent of the
    # batch, so this is the same run as above, without keeping every q of every target in memory.
    shown = "gradient" if "gradient" in results else config.methods[0]
    k = min(FIGURE_TARGETS, config.targets)
    cfg = replace(
        methods[shown],
        iterations=config.iterations,
        seed=config.seed,
        restarts=config.restarts,
        trace=True,
        trace_q=True,
    )
    reach = None
    if arm.has_kinematics:  # the figures draw the arm with its own kinematics
        reach = Scenario(
            shown,
            f"{shown} from the middle of the limits",
            targets[:k],
            start[:k],
            _solve(checkpoint, targets[:k], cfg, start[:k], device, plant),
        )
    conditions = difficult_conditions(checkpoint, config, device, rng) if config.conditions and plant is None else []
    if conditions:
        metrics["conditions"] = {
            s.name: {
                "description": s.description,
                "pos_err": [float(v) for v in s.result.pos_err],
                "rot_err": [float(v) for v in s.result.rot_err],
                "converged": [bool(v) for v in s.result.converged],
                "locked": list(s.locked),
            }
            for s in conditions
        }
    return EvalOutcome(arm, metrics, results, targets, start, q_true, reach, conditions)
