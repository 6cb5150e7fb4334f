"""The model-first policy with a plant (docs/design.md §6.6): search on the model, move the arm only to answers.

On a real arm every plant query is a move and a measurement. Under ``plant_policy = "model-first"`` (the
default with a plant) the whole search — restarts, the start pool, line search, stall handling — runs on
the *model* (below: the arm's own kinematics, nominal or calibrated, stepped by the method; a residual's
or a measured arm's network). The plant is asked only for the model's best answer of each target, once
per *round*:

1. search every unsolved target's *aim* on the model (:func:`model_search`, the plant not asked; eager
   restarts, since a model query costs no move; tolerances ``SEARCH_SHARE`` of the success tolerances, so
   that the plant's error is the model's, not the search's);
2. move the plant to each answer once and measure it (one query per target and round); success is judged
   on that measurement against the *original* target;
3. re-aim: the model's error at the answer, ``d = u − y`` (plant minus model, position added, orientation
   composed on SO(3) as ``R_y R_uᵀ``), moves the aim to ``z − d``: where the model is off by a smooth
   error, the next answer lands on the target. Where a move made the measured error grow (the model is
   wrong there), the target's gain halves and the aim goes back towards the best move's, ``aim = best +
   g (z − d_best − best)`` (orientation: the same fraction of the geodesic) — a line search on the
   re-aim instead of moving blindly;
4. the next round's search warm-starts from the best move's joints.

A target stops at its first measured success or after ``max_moves`` moves; one still off then is *out of
moves* (:attr:`~dcmik_cli.solving.solvers.config.SolveResult.out_of_moves`). Rounds run batched over the targets
still unsolved, no loop over targets. A target's random streams are keyed by its own pose
(:func:`target_keys`), not by its place in the batch, so its answer is the same alone or among others.
``plant_queries`` per target equals its moves, and their sum the rows the plant was called with.

**The search** (:func:`search_source`) is the open-loop solve — what ``dcmik solve`` answers without a plant —
wherever the model describes the arm's own kinematics: ``exact`` and ``fd`` on them, and ``lm`` and
``gradient`` with a network trained on them (a :class:`~dcmik_cli.learning.model.PoseModel` or an exported one
of an arm with kinematics): the network's steps, the kinematics' measurement, feedback as set. So it runs
where that solve runs, in the compiled kernels where they take it (each target's streams keyed by its own
key: ``DcmikSolveArgs.keys``), without torch for an exported model (:mod:`~dcmik_cli.solving.solvers.plain`),
and a ``.pt`` and its ``.safetensors`` move the plant to the same joints, bit for bit. A model that knows
more than the kinematics — a residual's correction, an arm known only by measurement, any other callable —
is its own measurement (:class:`ModelPoses`, the loop, no feedback). The rounds around the search are
numpy (the plant is asked with numpy joints where it has ``poses``), so that the policy imports no torch of
its own.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np

from dcmik_cli import lazytorch
from dcmik_cli.errors import DcmikError, ref
from dcmik_cli.geometry.arms import Arm
from dcmik_cli.geometry.units import axes_to_rotation, geodesic_angle, matrix_to_quat, quat_to_matrix, rotation_to_axes
from dcmik_cli.lazytorch import torch
from dcmik_cli.solving.solvers.base import PoseSource
from dcmik_cli.solving.solvers.config import SolveConfig, SolveResult
from dcmik_cli.solving.solvers.ops import Model, as_rows, model_dtype
from dcmik_cli.solving.solvers.registry import SOLVERS

if TYPE_CHECKING:
    from torch import Tensor

SEARCH_SHARE = 0.1  # the model search's tolerances, as a share of the success tolerances
KEY_STREAM = 0x3A11  # the targets' own keys (target_keys) mix this in, apart from every other stream
_MASK = np.uint64(0xFFFFFFFFFFFFFFFF)
# one round's search: (aims (R, 9), settings, starts (R, dof), keys (R,)) -> the model's answers
Search = Callable[[np.ndarray, SolveConfig, np.ndarray, np.ndarray], SolveResult]


class ModelPoses:
    """The model's own prediction as a pose source (float64 9-vectors of joint rows): the search's
    measurement under the model-first policy, and the open loop of a measured arm without a plant."""

    def __init__(self, model: Any) -> None:
        self.model = model

    def __call__(self, q: Tensor) -> Tensor:
        with torch.no_grad():
            return self.model(q.to(model_dtype(self.model))).to(torch.float64)


def target_keys(targets: np.ndarray, seed: int) -> np.ndarray:
    """``(N,)`` uint64 keys of the targets' random streams, a pure function of each target's 9 numbers
    (their float64 bits) and ``seed``: the same target draws the same restarts in any batch."""
    from dcmik_cli.solving.solvers.loop import _mix

    bits = np.ascontiguousarray(targets, dtype=np.float64).view(np.uint64).reshape(len(targets), -1)
    with np.errstate(over="ignore"):
        h = _mix(np.full(len(targets), np.uint64(KEY_STREAM)) ^ np.uint64(seed))
        for j in range(bits.shape[1]):  # the pose's 9 columns, not the targets: no loop over samples
            h = _mix(h ^ bits[:, j])
    return h


def policy(arm: Arm, config: SolveConfig, plant: Any) -> str:
    """The policy a solve with ``plant`` (or none) runs: ``config.plant_policy``, except that a method with
    nothing to search on but the plant (``fd`` on an arm known only by measurement) runs ``per-step``;
    ``""`` without a plant."""
    if plant is None:
        return ""
    if SOLVERS[config.method].needs_model or arm.has_kinematics:
        return config.plant_policy
    return "per-step"


def of_kinematics(arm: Arm, model: Any) -> bool:
    """Whether ``model`` is a network trained on ``arm``'s own kinematics (an exported model's, a
    :class:`~dcmik_cli.learning.model.PoseModel`, either under a tool frame), so that its search is the open-loop
    solve; a residual's correction, a measured arm's model or another callable knows more than them."""
    from dcmik_cli.learning.exported_net import ExportedNet

    if not arm.has_kinematics:
        return False
    if isinstance(model, ExportedNet):
        return True
    if not lazytorch.loaded():  # no torch: no torch model either
        return False
    from dcmik_cli.learning.model import PoseModel

    inner = getattr(model, "model", None) if type(model).__name__ == "ToolModel" else model
    return isinstance(inner, PoseModel)


def search_source(arm: Arm, config: SolveConfig, model: Model | None) -> PoseSource | None:
    """What the search measures on instead of the plant: ``None`` for the arm's kinematics (the open-loop
    solve: ``exact``, ``fd``, a network of the kinematics, :func:`of_kinematics`), else the model."""
    from dcmik_cli.learning.loading import torch_model

    method = SOLVERS[config.method]
    if method.needs_model:
        return None if of_kinematics(arm, model) else ModelPoses(torch_model(model))
    if not arm.has_kinematics:
        raise DcmikError(f"{ref('method')} {config.method} on {arm.name} has no model to search on")
    return None


def search_config(config: SolveConfig, model_search: bool) -> SolveConfig:
    """The settings of one round's search on the model (see the module docstring)."""
    return replace(
        config,
        pos_tol=config.pos_tol * SEARCH_SHARE,
        rot_tol=config.rot_tol * SEARCH_SHARE,
        lazy_restarts=False,  # a restart on the model costs no move
        feedback=config.feedback and not model_search,  # the model is its own measurement: nothing to feed back
        trace=False,
        trace_q=False,
    )


def model_search(arm: Arm, model: Model | None, source: PoseSource | None, device: Any) -> Search:
    """One round's search (:data:`Search`): the open-loop solve as the application layer runs it (the plain
    library where it takes it, no torch; else the loop, whose compiled kernels take keyed targets too), or
    the loop on ``source`` (the model as its own measurement); each target's streams keyed by ``keys``."""
    from dcmik_cli.learning.loading import torch_model
    from dcmik_cli.solving.solvers.loop import solve
    from dcmik_cli.solving.solvers.plain import solve_plain

    def run(aim: np.ndarray, config: SolveConfig, start: np.ndarray, keys: np.ndarray) -> SolveResult:
        if source is None:
            found = solve_plain(arm, aim, config, model, start, device, target_keys=keys)
            if found is not None:
                return found
        begin = torch.from_numpy(np.ascontiguousarray(start))
        return solve(arm, torch.from_numpy(aim), config, torch_model(model), begin, device, None, source, 0, keys)

    return run


def measure(plant: PoseSource, q: np.ndarray) -> np.ndarray:
    """The plant's poses ``(R, 9)`` of ``q (R, dof)``: numpy through its ``poses`` where it has one (a
    :class:`~dcmik_cli.solving.plants.base.Plant`: no torch), else its call on a tensor (any pose source)."""
    poses = getattr(plant, "poses", None)
    if callable(poses):
        return np.asarray(poses(q), dtype=np.float64).reshape(len(q), 9)
    return plant(torch.from_numpy(q)).detach().cpu().numpy().astype(np.float64)


def pose_errors(pose: np.ndarray, target: np.ndarray, target_rotation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`~dcmik_cli.geometry.kinematics.pose_errors` on numpy ``(R, 9)`` poses (NaN where a pose is none)."""
    pos = np.linalg.norm(pose[:, :3] - target[:, :3], axis=1)
    diff = np.linalg.norm((axes_to_rotation(pose) - target_rotation).reshape(len(pose), 9), axis=1)
    return pos, geodesic_angle(diff)


def _rotvec(R: np.ndarray) -> np.ndarray:
    """The rotation vectors ``(R, 3)`` of rotations ``(R, 3, 3)`` (through the quaternion, as scipy's
    ``as_rotvec``; numpy, since importing scipy's rotations costs a one-target solve most of its time)."""
    q = matrix_to_quat(R)
    q = np.where(q[:, 3:] < 0, -q, q)
    s = np.linalg.norm(q[:, :3], axis=1)
    angle = 2.0 * np.arctan2(s, q[:, 3])
    with np.errstate(invalid="ignore", divide="ignore"):  # the small angles' series where angle / s would be 0 / 0
        scale = np.where(angle < 1e-3, 2.0 + angle**2 / 12 + 7 * angle**4 / 2880, angle / s)
    return scale[:, None] * q[:, :3]


def _rotation(v: np.ndarray) -> np.ndarray:
    """The rotations ``(R, 3, 3)`` of rotation vectors ``(R, 3)`` (scipy's ``from_rotvec``, through the quaternion)."""
    angle = np.linalg.norm(v, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.where(angle < 1e-3, 0.5 - angle**2 / 48 + angle**4 / 3840, np.sin(angle / 2) / angle)
    return quat_to_matrix(np.concatenate([scale[:, None] * v, np.cos(angle / 2)[:, None]], axis=1))


def _rotations(R: np.ndarray) -> np.ndarray:
    """``(R,)`` bool: which of ``R (R, 3, 3)`` are finite proper rotations (to a loose 1e-6)."""
    finite = np.isfinite(R).all(axis=(1, 2))
    safe = np.where(finite[:, None, None], R, np.eye(3))
    off = np.abs(np.swapaxes(safe, 1, 2) @ safe - np.eye(3)).max(axis=(1, 2))
    return finite & (off < 1e-6) & (np.linalg.det(safe) > 0)


def reaim(
    z: np.ndarray, u: np.ndarray, y: np.ndarray, best_aim: np.ndarray, gain: np.ndarray, position_only: bool = False
) -> np.ndarray:
    """The next aims ``(R, 9)``: ``z − d`` for the model's error ``d = u − y`` at the best move (plant ``u``,
    model ``y``), taken by the fraction ``gain (R,)`` from ``best_aim`` (the aim of that move); the
    orientation composed on SO(3) (``R_y R_uᵀ R_z``, a fraction of the geodesic from the best aim's;
    ``position_only``: the target's own axes). Float64 numpy arrays."""
    g = gain[:, None]
    position = best_aim[:, :3] + g * ((z[:, :3] - (u[:, :3] - y[:, :3])) - best_aim[:, :3])
    if position_only:
        out = np.concatenate([position, z[:, 3:]], axis=1)
    else:
        position = np.where(np.isfinite(position), position, z[:, :3])
        with np.errstate(invalid="ignore", divide="ignore"):
            Ry, Ru, Rz, Ra = (axes_to_rotation(p) for p in (y, u, z, best_aim))
        full = Ry @ np.swapaxes(Ru, 1, 2) @ Rz  # the aim whose plant orientation is Rz if the error stays R_u R_yᵀ
        # a model's output whose axes are no rotation (an untrained network, NaN): no correction of the orientation
        full = np.where(_rotations(Ry)[:, None, None] & _rotations(Ru)[:, None, None], full, Rz)
        Ra = np.where(_rotations(Ra)[:, None, None], Ra, Rz)
        step = _rotvec(np.swapaxes(Ra, 1, 2) @ full) * gain[:, None]
        out = np.concatenate([position, rotation_to_axes(Ra @ _rotation(step))], axis=1)
    return out


class _Best:
    """Each target's best move so far (``(N, ...)`` numpy): its joints, the plant's and the model's poses there,
    the aim it was searched for, its errors and score, the restart that found it and whether that stalled."""

    def __init__(self, q: np.ndarray, z: np.ndarray) -> None:
        N = len(z)
        self.q, self.aim = q.copy(), z.copy()
        self.u, self.y = np.zeros((N, 9)), np.zeros((N, 9))
        self.pos, self.rot, self.score = np.full(N, math.inf), np.full(N, math.inf), np.full(N, math.inf)
        self.restart, self.stalled = np.zeros(N, dtype=np.int64), np.zeros(N, dtype=bool)

    def take(self, rows: np.ndarray, better: np.ndarray, values: dict[str, np.ndarray], found: SolveResult) -> None:
        """Rows ``rows[better]`` moved better this round: their new best ``values`` (each ``(len(rows), ...)``)."""
        r = rows[better]
        for name, value in values.items():
            getattr(self, name)[r] = value[better]
        self.restart[r] = np.asarray(found.restart)[better]
        if found.stalled is not None:
            self.stalled[r] = np.asarray(found.stalled)[better]


def solve_model_first(
    arm: Arm,
    targets: Any,
    config: SolveConfig,
    plant: PoseSource,
    model: Model | None = None,
    start: Any = None,
    device: Any = "cpu",
    on_round: Callable[[int, int], None] | None = None,
    search: Search | None = None,
) -> SolveResult:
    """Solve ``targets (N, 9)`` on the model and move ``plant`` only to its answers (the module
    docstring); the other arguments as :func:`~dcmik_cli.solving.solvers.loop.solve`'s (``model``: a torch
    model or an exported one). ``on_round(m, searching)`` after every round; ``search``: the rounds' search
    (default :func:`model_search`). The result's ``pose`` is the plant's measured pose of ``q`` (no move
    is made again), its errors are judged on it, ``plant_queries`` are the moves, ``iterations`` the
    search iterations of every round of a target, and ``mse_curve`` (``max_moves + 1`` entries, ``[0]``
    NaN: nothing is measured before the first move) the mean squared error of the best move so far."""
    from dcmik_cli.solving.starts import default_start

    t0 = time.perf_counter()
    z = np.ascontiguousarray(as_rows(np.asarray(targets, dtype=np.float64), 9, None, "targets"))
    N, dof = len(z), arm.dof
    source = search_source(arm, config, model)
    if search is None:
        search = model_search(arm, model, source, device)
    first = search_config(config, source is not None)
    # later rounds stay on the branch of the warm start: its restarts wake only where it stalls on the model
    later = replace(first, lazy_restarts=True)
    keys = target_keys(z, config.seed)
    begin = default_start(arm) if start is None else as_rows(np.asarray(start, dtype=np.float64), dof, N, "start")
    q_from = np.ascontiguousarray(np.broadcast_to(begin, (N, dof)), dtype=np.float64)
    Rz = axes_to_rotation(z)
    best = _Best(q_from, z)
    aim, gain = z.copy(), np.ones(N)
    moves, iterations = np.zeros(N, dtype=np.int64), np.zeros(N, dtype=np.int64)
    converged = np.zeros(N, dtype=bool)
    curve = [math.nan]
    rot_scale = 0.0 if config.position_only else config.pos_tol / config.rot_tol  # radians as arm lengths
    for m in range(1, config.max_moves + 1):
        rows = np.flatnonzero(~converged)
        if rows.size == 0:
            break
        at = np.ascontiguousarray(best.q[rows] if m > 1 else q_from[rows])
        found = search(np.ascontiguousarray(aim[rows]), first if m == 1 else later, at, keys[rows] ^ np.uint64(m))
        q = np.array(found.q, dtype=np.float64)
        y = np.array(found.pose, dtype=np.float64)  # the model's pose of its answer
        u = measure(plant, q)  # one move of each searching target
        moves[rows] += 1
        iterations[rows] += np.asarray(found.iterations, dtype=np.int64)
        pe, re = (np.nan_to_num(e, nan=math.inf) for e in pose_errors(u, z[rows], Rz[rows]))
        ok = (pe <= config.pos_tol) & ((re <= config.rot_tol) | config.position_only)
        score = np.where(ok, 0.0, 1e6) + pe + rot_scale * re
        better = score < best.score[rows]
        best.take(rows, better, {"q": q, "u": u, "y": y, "aim": aim[rows], "pos": pe, "rot": re, "score": score}, found)
        converged[rows] |= ok
        # a move that made it worse: the model is wrong there, take less of it; one that helped: more again
        gain[rows] = np.where(better, np.minimum(gain[rows] * 2.0, 1.0), gain[rows] * 0.5)
        aim[rows] = reaim(z[rows], best.u[rows], best.y[rows], best.aim[rows], gain[rows], config.position_only)
        curve.append(float(((best.u - z) ** 2).mean(-1).mean()))
        if on_round is not None:
            on_round(m, int((~converged).sum()))
    out = ~converged
    curve += curve[-1:] * (config.max_moves + 1 - len(curve))  # every target solved early: its last value
    return SolveResult(
        q=best.q,
        pose=best.u,
        pos_err=best.pos,
        rot_err=best.rot,
        iterations=iterations,
        converged=converged,
        mse_curve=np.asarray(curve, dtype=np.float64),
        seconds=time.perf_counter() - t0,
        restart=best.restart,
        plant_queries=moves,
        stalled=best.stalled & out,
        out_of_moves=out,
    )


def model_first_sequence(
    arm: Arm,
    targets: np.ndarray,
    config: SolveConfig,
    plant: PoseSource,
    model: Model | None = None,
    start: np.ndarray | None = None,
    device: Any = "cpu",
    on_target: Callable[[int], None] | None = None,
) -> SolveResult:
    """:func:`solve_model_first` of ``targets (N, 9)`` in order, each from the previous answer (a path;
    :func:`~dcmik_cli.solving.solvers.loop.solve_sequence`'s rules: the first with at least ``FIRST_RESTARTS``)."""
    from dcmik_cli.solving.solvers.loop import FIRST_RESTARTS

    t0 = time.perf_counter()
    opening = replace(config, restarts=max(config.restarts, FIRST_RESTARTS))
    results: list[SolveResult] = []
    first = None if start is None else np.asarray(start).reshape(-1, arm.dof)[:1]
    source = search_source(arm, config, model)
    search = model_search(arm, model, source, device)
    for i in range(len(targets)):  # the order is the point: each target starts from the answer before it
        begin = first if not results else results[-1].q
        cfg = opening if not results else config
        results.append(solve_model_first(arm, targets[i : i + 1], cfg, plant, model, begin, device, search=search))
        if on_target is not None:
            on_target(i + 1)
    return replace(SolveResult.concat(results), seconds=time.perf_counter() - t0)
