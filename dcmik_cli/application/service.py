"""The application layer (docs/design.md §6.6): what every front door does between its arguments and
the solver loop, written once.

``dcmik solve`` (:mod:`dcmik_cli.cli.solve`), ``dcmik eval`` (:mod:`dcmik_cli.application.evaluation`) and the
Python API (:mod:`dcmik_cli.application.api`) all go through here:

- :class:`ArmChoice` → :func:`open_rig`: the arm (a model's, a chain, a URDF or a dataset's), the model
  and the plant, as one :class:`Rig`; :func:`pose_source` says what a method measures with and refuses
  what a measured arm cannot do, before any work;
- :class:`TargetChoice` → :func:`resolve_targets`: the target poses (a file, pose strings, random joints);
- :func:`finish_config`: the settings that depend on the arm and the targets (locked joints, position-only
  targets, a tolerance in metres);
- :func:`solve_sharded`: the batched (or sequential) solve, split over the processes of a torchrun job
  and gathered on rank 0;
- :func:`solution_metadata`: what a solution file says about itself;
- :func:`run_solve`: all of these for one :class:`SolveRequest`.

Errors name the fields they refuse (:func:`~dcmik_cli.errors.ref`, :class:`~dcmik_cli.errors.FieldError`),
never flags: the command line renders fields as its flags, the API leaves them as keyword names.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from dcmik_cli.data.targets import Targets
from dcmik_cli.errors import DcmikError, FieldError, ref
from dcmik_cli.geometry.arms import Arm, build_arm
from dcmik_cli.geometry.units import DEFAULT_POS_TOL_M
from dcmik_cli.lazytorch import torch
from dcmik_cli.learning import distributed
from dcmik_cli.learning.exported_net import ExportedNet
from dcmik_cli.learning.loading import load_model, torch_model
from dcmik_cli.settings import optional_positive
from dcmik_cli.solving.solvers import (
    SOLVERS,
    PoseSource,
    SolveConfig,
    SolveResult,
    exact_start,
    parse_lock,
    solve,
    solve_sequence,
)
from dcmik_cli.solving.solvers.model_first import (
    ModelPoses,
    model_first_sequence,
    policy,
    solve_model_first,
    target_keys,
)
from dcmik_cli.solving.solvers.plain import check_solve, solve_plain

PathLike = str | os.PathLike[str]
TARGET_STREAM = 0x7A5  # random targets use their own random stream, apart from the solver's restarts
UNITS = {
    "q": "rad (m for prismatic joints, N for a soft arm's tendons)",
    "target, pose": "9-vector: position / arm length, z axis, x axis (docs/design.md §1.3)",
    "target_m, pose_m": "m (arm lengths for chains)",
    "target_quat, quat": "x, y, z, w",
    "pos_err": "arm lengths",
    "pos_err_m": "m",
    "rot_err": "rad",
}


# --- the arm, its model and its plant ------------------------------------------------------------
@dataclass(frozen=True)
class ArmChoice:
    """Where a solve's arm comes from: a ``model`` checkpoint (its arm and network), or, for a method
    without a model, a ``chain`` of N joints, a ``urdf`` (with ``ee_link`` / ``base_link``) or the arm of a
    dataset (``data``)."""

    model: PathLike | None = None
    chain: int | None = None
    urdf: str | None = None
    ee_link: str | None = None
    base_link: str | None = None
    data: PathLike | None = None

    @property
    def explicit(self) -> bool:
        """Whether the arm is named without a model."""
        return self.chain is not None or self.urdf is not None or self.data is not None

    def check(self, method: str) -> None:
        """Refuse a combination that names no arm, or two, for ``method``; before anything is loaded."""
        if self.explicit:
            if method in SOLVERS and SOLVERS[method].needs_model:
                raise DcmikError(
                    f"{ref('chain')} / {ref('urdf')} name the arm of a solver without a model; "
                    f"{ref('method')} {method} uses {ref('model')}'s"
                )
            if self.model is not None:
                raise DcmikError(f"give either {ref('model')} or {ref('chain')} / {ref('urdf')}, not both")
        elif self.model is None:
            raise DcmikError(
                f"{ref('model')} is required (or {ref('chain')} N / {ref('urdf')} PATH with {ref('method')} exact)"
            )
        if (self.ee_link is not None or self.base_link is not None) and self.urdf is None:
            raise DcmikError(f"{ref('ee_link')} and {ref('base_link')} apply to {ref('urdf')} only")


@dataclass
class Rig:
    """What a solve runs on: the ``arm``, its learned ``model`` (if any, with the file it came from)
    and the ``plant`` that measures poses (if any, with its spec)."""

    arm: Arm
    model: Any = None
    model_path: str | None = None
    plant: Any = None
    plant_spec: str | None = None
    history: list[dict[str, Any]] = field(default_factory=list)  # the model's training record (its error)
    tool: Any = None  # a tool frame fixed to the end link (dcmik_cli.solving.tool): every pose is the tool's


def open_plant(spec: str | None, ee_link: str | None, arm: Arm, timeout: float | None = None) -> Any:
    """The plant of ``spec`` for ``arm``, or ``None``; its ``ee_link`` needs a spec (``timeout``: PlantConfig's)."""
    if spec is None:
        if ee_link is not None:
            raise DcmikError(f"{ref('plant_ee_link')} applies to {ref('plant')} PATH.urdf only")
        return None
    from dcmik_cli.solving.plants import plant_from_spec

    return plant_from_spec(spec, arm, ee_link, timeout)


def dataset_arm(path: PathLike) -> Arm:
    """The arm of a dataset (a measured one, say) or of a plant's spec (a soft arm's), for fd and the like."""
    from dcmik_cli.data.datasets import read_arm, read_meta
    from dcmik_cli.solving.plants import plant_arm

    arm = plant_arm(str(path))
    return arm if arm is not None else read_arm(read_meta(path) or {}, path)


def open_rig(choice: ArmChoice, device: Any = "cpu") -> Rig:
    """Load what ``choice`` names (a checkpoint with ``weights_only=True``); its plant is :func:`open_plant`'s."""
    model = None
    if choice.explicit:
        if choice.data is not None:
            arm = dataset_arm(choice.data)
        else:
            arm = build_arm(choice.chain, choice.urdf, choice.ee_link, choice.base_link)
    else:  # an exported gated model without torch (learning/exported_net.py), else the checkpoint's
        assert choice.model is not None
        arm, model, history = load_model(choice.model, device=device)
    path = None if choice.model is None else str(choice.model)
    rig = Rig(arm, model, path)
    if model is not None:
        rig.history = history
    return rig


def with_tool_rig(rig: Rig, tool: Any) -> Rig:
    """``rig`` whose every pose is the tool frame's (:mod:`dcmik_cli.solving.tool`): the arm with the tool folded
    into its tail, the model's and the plant's end-link poses mapped; ``None``: the rig itself."""
    from dcmik_cli.solving import tool as tools  # tools.ToolModel, a torch module, is made where it is used

    frame = tools.as_tool(tool)
    if frame is None:
        return rig
    scale = rig.arm.scale
    return replace(
        rig,
        arm=tools.with_tool(rig.arm, frame),
        model=None if rig.model is None else tools.ToolModel(torch_model(rig.model), frame, scale),
        plant=None if rig.plant is None else tools.ToolSource(rig.plant, frame, scale),
        tool=frame,
    )


def pose_source(rig: Rig, config: SolveConfig) -> tuple[PoseSource | None, str]:
    """``(pose source, judged on)`` of a solve with ``config`` on ``rig``; refuses what its method cannot
    do there (no model, an arm known only by measurement without a plant), before any work.

    ``judged on`` is ``"plant"``, ``"kinematics"`` (the arm's own; the source is then ``None``, and a
    model-free method such as ``fd`` measures the arm's own kinematics as its plant) or ``"model"`` (the
    open loop of a measured arm).
    """
    cls = SOLVERS[config.method]
    cls.check(rig.arm, rig.model)
    exact_start.check(rig.arm, config)  # before the guidance: a refused solve says one line, no warning first
    if rig.plant is not None:
        runs = policy(rig.arm, config, rig.plant)
        if config.trace and runs == "model-first":  # refused before the plant moves, not after the solve
            raise DcmikError(
                f"{ref('trace')} records every search step on the plant; {ref('plant_policy')} model-first "
                f"searches on the model and moves the plant once a round: trace with {ref('plant_policy')} "
                "per-step, or drop it"
            )
        exported = rig.model_path if isinstance(rig.model, ExportedNet) else None
        # a method that never steps through the model (fd on an arm known only by measurement) needs no .pt
        if exported is not None and runs == "per-step" and cls.needs_model:
            raise DcmikError(
                f"{ref('plant_policy')} per-step measures the plant at every step of the torch loop, which the "
                f"exported model {exported} does not run: solve with the .pt it was exported from, or model-first"
            )
        return rig.plant, "plant"
    if rig.arm.has_kinematics:
        return None, "kinematics"
    arm = rig.arm.name
    if not cls.needs_model:
        raise DcmikError(
            f"{ref('method')} {cls.name} on {arm}, an arm known only by measurement, needs {ref('plant')} for its poses"
        )
    if config.feedback and cls.uses_feedback:
        raise DcmikError(
            f"{arm} is known only by measurement: give {ref('plant')} for the feedback, or "
            f"{ref('feedback=False')} to solve on the model alone"
        )
    return ModelPoses(torch_model(rig.model)), "model"


# --- targets -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TargetChoice:
    """Where the targets come from: exactly one of a ``targets`` file, ``pose`` strings
    (``X,Y,Z[,QX,QY,QZ,QW]`` in metres; arm lengths for chains) and ``random`` N joint vectors' poses
    (drawn from ``seed``)."""

    targets: PathLike | None = None
    pose: Sequence[str] | None = None
    random: int | None = None
    seed: int = 0

    def check(self) -> None:
        given = [v for v in (self.targets, self.pose, self.random) if v]
        if len(given) != 1:
            raise DcmikError(
                f"give exactly one of {ref('targets')} FILE, {ref('pose')} X,Y,Z[,QX,QY,QZ,QW] (repeatable) "
                f"and {ref('random')} N"
            )
        if self.random is not None and self.random < 1:
            raise FieldError("random", f"must be at least 1, got {self.random}")


def random_targets(arm: Arm, n: int, rng: np.random.Generator, plant: Any) -> tuple[np.ndarray, np.ndarray]:
    """``(q, pose)`` of ``n`` uniform random joint vectors, their poses measured by the plant if given."""
    if plant is None:
        if not arm.has_kinematics:
            raise DcmikError(
                f"{ref('random')} needs {ref('plant')} on {arm.name}, an arm known only by measurement "
                f"(or give {ref('targets')})"
            )
        return arm.random_targets(n, rng)
    q = arm.sample_joints(n, rng)
    return q, plant.poses(q)


def resolve_targets(rig: Rig, choice: TargetChoice) -> tuple[Targets, int]:
    """The targets of ``choice`` on ``rig``'s arm and the plant rows drawing them took."""
    from dcmik_cli.data.targets import read_targets, targets_from_poses

    choice.check()
    if choice.targets is not None:
        return read_targets(choice.targets, rig.arm), 0
    if choice.pose:
        return targets_from_poses(rig.arm, choice.pose), 0
    n = int(choice.random or 0)
    # drawn on the plant where there is one, else the arm's kinematics: never the model's own guess
    _, poses = random_targets(rig.arm, n, np.random.default_rng([choice.seed, TARGET_STREAM]), rig.plant)
    queries = int(getattr(rig.plant, "queries", 0))
    return Targets(pose=poses, position_only=np.zeros(n, dtype=bool), source=f"{n} random poses"), queries


def finish_config(
    config: SolveConfig,
    arm: Arm,
    position_only: np.ndarray,
    lock: str | Sequence[int] | None = None,
    pos_tol_m: float | None = None,
    pos_tol: float | None = None,
) -> SolveConfig:
    """``config`` completed by what depends on the arm and the targets: ``lock`` (``"0,3"`` or indices,
    checked against the arm; ``None`` keeps ``config.lock``), ``position_only`` (per target: all or
    none) and the success tolerance (:func:`success_pos_tol`)."""
    only = np.asarray(position_only, dtype=bool)
    if only.any() and not only.all():
        raise DcmikError(
            "the targets mix positions with full poses; give every target an orientation, "
            f"or use {ref('position_only')}"
        )
    if lock is None:
        locked = tuple(config.lock)
    elif isinstance(lock, str):
        locked = parse_lock(lock, arm.dof)
    else:
        locked = tuple(lock)
    return replace(
        config,
        lock=locked,
        position_only=bool(only.all()),
        pos_tol=success_pos_tol(arm.scale, pos_tol, pos_tol_m),
    )


def success_pos_tol(scale: float, pos_tol: float | None = None, pos_tol_m: float | None = None) -> float:
    """The success tolerance in arm lengths (arm length ``scale``): ``pos_tol`` or ``pos_tol_m`` (metres),
    at most one, or else 1 mm (1e-3 arm lengths of a chain): this default's one place, for every front door."""
    if pos_tol is not None and pos_tol_m is not None:
        raise DcmikError(f"give {ref('pos_tol')} (arm lengths) or {ref('pos_tol_m')} (metres), not both")
    optional_positive("pos_tol", pos_tol)
    optional_positive("pos_tol_m", pos_tol_m)
    if pos_tol is not None:
        return float(pos_tol)
    return float(DEFAULT_POS_TOL_M if pos_tol_m is None else pos_tol_m) / scale


# --- the solve -----------------------------------------------------------------------------------
class Progress:
    """What a front door shows while a solve runs (the command line's bar); the default shows nothing."""

    def begin(self, description: str, total: int) -> None:
        """A task of ``total`` steps (iterations, or targets in order) begins."""

    def update(self, done: int, status: str) -> None:
        """``done`` steps are done; ``status`` says what is going on."""

    def warn(self, message: str, category: type[Warning]) -> None:
        """Guidance before the solve (a target out of reach, an uncorrected model): a Python warning by
        default; the command line prints it as one line on stderr."""
        import warnings

        warnings.warn(message, category, stacklevel=4)


class SolveWarning(UserWarning):
    """A solve runs, but its answer may not be what was asked for (:func:`guidance`)."""


class ReachWarning(SolveWarning):
    """A target lies beyond the arm's reach: it is solved to its closest pose."""


class ModelWarning(SolveWarning):
    """The model's own error is far above the tolerance and nothing measured corrects it."""


MODEL_WARN_RATIO = 10.0  # a model whose validation error is this many tolerances is no answer on its own


def model_warning(rig: Rig, config: SolveConfig, judged_on: str) -> str | None:
    """One line when the model's validation position error (median, its last epoch) is over ten times
    the success tolerance and nothing measured corrects it: the solve is judged on the model itself (an
    arm known only by measurement, no plant), or a method that feeds the measured pose back runs without
    it. ``None`` otherwise, or for a model trained before the error was recorded."""
    from dcmik_cli.geometry.units import length_text

    method = SOLVERS[config.method]
    if not method.needs_model or not rig.history:
        return None
    if not (judged_on == "model" or (method.uses_feedback and not config.feedback)):
        return None
    error = rig.history[-1].get("val_pos_median")
    if not isinstance(error, (int, float)) or error <= MODEL_WARN_RATIO * config.pos_tol:
        return None
    why = "the solve is judged on the model" if judged_on == "model" else ref("feedback=False")
    return (
        f"the model's validation position error, {length_text(rig.arm, error)} (median), is "
        f"{error / config.pos_tol:.0f} times the tolerance of {length_text(rig.arm, config.pos_tol)} and nothing "
        f"measured corrects it ({why}): its answers are no better than the model"
    )


def guidance(
    rig: Rig, targets: Targets, config: SolveConfig, judged_on: str, drawn: bool
) -> list[tuple[str, type[Warning]]]:
    """The warnings of a solve before it runs (``drawn``: random targets, reachable by construction);
    a target ten reaches away is bad input (:func:`~dcmik_cli.data.targets.check_reach`)."""
    from dcmik_cli.data.targets import check_reach

    out: list[tuple[str, type[Warning]]] = []
    far = None if drawn else check_reach(rig.arm, targets.pose, "the targets")
    if far is not None:
        out.append((far, ReachWarning))
    weak = model_warning(rig, config, judged_on)
    if weak is not None:
        out.append((weak, ModelWarning))
    return out


def check_processes(targets: int, sequential: bool) -> None:
    """Refuse a solve that cannot be split over this torchrun job's processes."""
    world = distributed.world_size()
    if world > 1:
        if sequential:
            raise DcmikError(
                f"{ref('sequential')} solves one target after the other: run it in one process, without torchrun"
            )
        if targets < world:
            raise DcmikError(f"{targets} targets for {world} processes: give at least one per process")


def solve_sharded(
    rig: Rig,
    targets: np.ndarray,
    config: SolveConfig,
    *,
    start: np.ndarray | None = None,
    source: PoseSource | None = None,
    sequential: bool = False,
    device: Any = "cpu",
    progress: Progress | None = None,
) -> SolveResult | None:
    """Solve ``targets (N, 9)`` from ``start`` (``(N, dof)``, one row, or ``None``: the default start,
    :func:`~dcmik_cli.solving.starts.default_start`): this process's share of the targets under torchrun,
    gathered on rank 0 (the answers of one process: a target's starts do not depend on its batch),
    ``None`` on the other ranks; fewer targets than processes are solved whole by every process.
    ``sequential``: in order, each target from the previous answer (one process: :func:`check_processes`)."""
    bar = progress if progress is not None and distributed.is_main() else Progress()
    label = SOLVERS[config.method].label(config)
    first = source is not None and policy(rig.arm, config, rig.plant) == "model-first"  # §6.6
    if sequential and first:
        bar.begin(f"solve {rig.arm.name} {label} model-first in order", len(targets))
        done = lambda i: bar.update(i, f"target {i:,} of {len(targets):,}")  # noqa: E731
        return model_first_sequence(rig.arm, targets, config, source, rig.model, start, device, done)
    if sequential:
        check_solve(rig.arm, config, rig.model, source, None, device)  # a refusal before the bar: stdout empty
        bar.begin(f"solve {rig.arm.name} {label} in order", len(targets))
        return solve_sequence(
            rig.arm,
            torch.from_numpy(targets),
            config,
            model=torch_model(rig.model),
            start=None if start is None else torch.from_numpy(start),
            device=device,
            on_target=lambda i: bar.update(i, f"target {i:,} of {len(targets):,}"),
            pose_source=source,
        )
    part = distributed.shard(len(targets)) if len(targets) >= distributed.world_size() else slice(0, len(targets))
    mine = None if start is None else start if start.ndim == 1 or len(start) == 1 else start[part]  # one row: all
    check_solve(rig.arm, config, rig.model, source, part.stop - part.start, device)
    if first:  # the search on the model, the plant moved to its answers (solvers/model_first.py)
        bar.begin(f"solve {rig.arm.name} {label} model-first", config.max_moves)
        moved = lambda m, left: bar.update(m, f"move {m} of {config.max_moves}: {left:,} targets off")  # noqa: E731
        # the model as loaded: an exported one's search runs without torch where the plain library takes it
        result = solve_model_first(rig.arm, targets[part], config, source, rig.model, mine, device, moved)
        return distributed.gather_result(result) if part != slice(0, len(targets)) else result
    bar.begin(f"solve {rig.arm.name} {label}", config.iterations)
    kw: dict[str, Any] = {"model": rig.model, "device": device, "first_target": part.start, "pose_source": source}
    kw["on_iteration"] = lambda tau, active: bar.update(tau, f"{active:,} rows searching")
    result = solve_plain(rig.arm, targets[part], config, start=mine, **kw)  # compiled, no torch, where it can
    if result is None:  # the loop, where solve_plain answers None (solvers/plain.py), with the torch model
        kw["model"] = torch_model(rig.model)
        keys = None if rig.plant is None else target_keys(targets[part], config.seed)  # a plant: batch-free streams
        begin = None if mine is None else torch.from_numpy(mine)
        result = solve(rig.arm, torch.from_numpy(targets[part]), config, start=begin, target_keys=keys, **kw)
    return distributed.gather_result(result) if part != slice(0, len(targets)) else result


def solution_metadata(
    rig: Rig,
    config: SolveConfig,
    result: SolveResult,
    targets: Targets,
    judged_on: str,
    extra: dict[str, Any],
) -> dict[str, Any]:
    """The ``dcmik`` metadata of a solution file: the arm, the settings, the model, where the targets
    came from, the units, the plant (``extra``: ``device``, ``processes``, ``sequential`` and the like)."""
    from dcmik_cli.solving.solutions import solution_meta

    extra = dict(extra)
    plant: dict[str, Any] = {"judged_on": judged_on}
    target_queries = int(extra.pop("plant_target_queries", 0))
    if rig.plant_spec is not None:
        plant.update(plant=rig.plant_spec, plant_target_queries=target_queries)
        plant["plant_policy"] = policy(rig.arm, config, rig.plant)  # what ran: fd without kinematics, per-step
        plant["plant_rows"] = int(getattr(rig.plant, "queries", -1))  # the plant's own count, its targets' included
    return solution_meta(
        rig.arm,
        config,
        result,
        rig.model_path,
        {
            "targets_source": targets.source,
            **extra,
            "arm_length_m": rig.arm.scale,
            "tool": None if rig.tool is None else rig.tool.to_json(),
            "units": UNITS,
            **plant,
        },
    )


@dataclass(frozen=True)
class SolveRequest:
    """One solve, in fields: the ``config`` as given, the ``targets`` (a choice, or resolved
    :class:`Targets`), the ``start`` (a solution or dataset file, joints ``(dof,)`` / ``(N, dof)``, or
    ``None``), ``position_only`` (all targets, whatever their orientation), ``lock``, ``pos_tol`` or
    ``pos_tol_m`` (:func:`success_pos_tol`, which replaces ``config.pos_tol``) and ``sequential``."""

    config: SolveConfig
    targets: TargetChoice | Targets
    start: PathLike | np.ndarray | None = None
    position_only: bool = False
    lock: str | Sequence[int] | None = None
    pos_tol_m: float | None = None
    sequential: bool = False
    pos_tol: float | None = None

    def __post_init__(self) -> None:
        success_pos_tol(1.0, self.pos_tol, self.pos_tol_m)  # a bad tolerance is refused before any work


@dataclass
class SolveOutcome:
    """What one solve gives its front door (rank 0): the finished ``config``, the ``targets``, the
    ``result``, what success was ``judged_on``, the per-target ``position_only`` flags and the ``meta``."""

    rig: Rig
    config: SolveConfig
    targets: Targets
    result: SolveResult
    judged_on: str
    position_only: np.ndarray
    meta: dict[str, Any]


def read_start_joints(start: PathLike | np.ndarray | None, arm: Arm, rows: int) -> np.ndarray | None:
    """A start of ``rows`` targets: a file (:func:`~dcmik_cli.solving.solutions.read_start`), joints, or ``None``."""
    if start is None:
        return None
    if isinstance(start, (str, os.PathLike)):
        from dcmik_cli.solving.solutions import read_start

        return read_start(start, arm, rows)
    from dcmik_cli.solving.solutions import check_start

    q = np.asarray(start, dtype=np.float64)
    if q.ndim == 2 and len(q) not in (1, rows):  # as a start file's rows: never a row silently dropped
        raise DcmikError(f"{ref('start')} has {len(q)} rows; give one per target ({rows}) or a single row")
    check_start(arm, q[None] if q.ndim == 1 else q)  # a start in degrees: refused, not clamped
    return q


def run_solve(
    rig: Rig, request: SolveRequest, device: Any = "cpu", progress: Progress | None = None
) -> SolveOutcome | None:
    """Resolve ``request`` on ``rig`` and solve it (split over a torchrun job's processes): rank 0 gets
    the outcome, the other ranks ``None``. Everything is checked before any work."""
    config = request.config
    source, judged_on = pose_source(rig, config)
    if isinstance(request.targets, Targets):
        goal, target_queries = request.targets, 0
    else:
        goal, target_queries = resolve_targets(rig, request.targets)
    only = np.ones(len(goal), dtype=bool) if request.position_only else goal.position_only
    config = finish_config(config, rig.arm, only, request.lock, request.pos_tol_m, request.pos_tol)
    start = read_start_joints(request.start, rig.arm, 1 if request.sequential else len(goal))
    check_processes(len(goal), request.sequential)
    drawn = isinstance(request.targets, TargetChoice) and bool(request.targets.random)
    for message, category in guidance(rig, goal, config, judged_on, drawn):  # one line each, before the work
        if distributed.is_main():
            (progress or Progress()).warn(message, category)
    result = solve_sharded(
        rig,
        goal.pose,
        config,
        start=start,
        source=source,
        sequential=request.sequential,
        device=device,
        progress=progress,
    )
    if result is None:  # not rank 0: rank 0 has the answer of every process
        return None
    extra = {
        "device": str(device),
        "processes": distributed.world_size(),
        "sequential": request.sequential,
        "plant_target_queries": target_queries,
    }
    meta = solution_metadata(rig, config, result, goal, judged_on, extra)
    return SolveOutcome(rig, config, goal, result, judged_on, only, meta)


# --- the API's per-call path ---------------------------------------------------------------------
