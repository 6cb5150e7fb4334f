"""The model-first policy with a plant (docs/design.md §6.6): search on the model, move the arm only to answers.

On a real arm every plant query is a move and a measurement. Under ``plant_policy = "model-first"`` (the
default with a plant) the whole search — restarts, the start pool, line search, stall handling — runs on
the *model*: the learned network (``gradient``, ``lm``: a residual's prior included) or the arm's own
kinematics (``exact``, ``fd``: the nominal or calibrated URDF). The plant is asked only for the model's
best answer of each target, once per *round*:

1. search every unsolved target's *aim* on the model (:func:`~dcmik_cli.solving.solvers.loop.solve`, the plant
   not asked; eager restarts, since a model query costs no move; tolerances ``SEARCH_SHARE`` of the
   success tolerances, so that the plant's error is the model's, not the search's);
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
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np

from dcmik_cli.errors import DcmikError, ref
from dcmik_cli.geometry.arms import Arm
from dcmik_cli.geometry.kinematics import POSE_DIM, encode_pose, pose_errors, pose_to_rotation
from dcmik_cli.lazytorch import torch
from dcmik_cli.solving.solvers.base import PoseSource
from dcmik_cli.solving.solvers.config import SolveConfig, SolveResult
from dcmik_cli.solving.solvers.ops import Model, as_batch, model_dtype
from dcmik_cli.solving.solvers.registry import SOLVERS

if TYPE_CHECKING:
    from torch import Tensor

SEARCH_SHARE = 0.1  # the model search's tolerances, as a share of the success tolerances
KEY_STREAM = 0x3A11  # the targets' own keys (target_keys) mix this in, apart from every other stream
_MASK = np.uint64(0xFFFFFFFFFFFFFFFF)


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


def search_source(arm: Arm, config: SolveConfig, model: Model | None) -> PoseSource | None:
    """What the search measures on instead of the plant: the model (``None`` for the arm's kinematics)."""
    method = SOLVERS[config.method]
    if method.needs_model:
        return ModelPoses(model)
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


def _rotvec(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_rotvec()


def _rotation(v: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(v).as_matrix()


def _rotations(R: np.ndarray) -> np.ndarray:
    """``(R,)`` bool: which of ``R (R, 3, 3)`` are finite proper rotations (to a loose 1e-6)."""
    finite = np.isfinite(R).all(axis=(1, 2))
    safe = np.where(finite[:, None, None], R, np.eye(3))
    off = np.abs(np.swapaxes(safe, 1, 2) @ safe - np.eye(3)).max(axis=(1, 2))
    return finite & (off < 1e-6) & (np.linalg.det(safe) > 0)


def reaim(z: Tensor, u: Tensor, y: Tensor, best_aim: Tensor, gain: Tensor, position_only: bool = False) -> Tensor:
    """The next aims ``(R, 9)``: ``z − d`` for the model's error ``d = u − y`` at the best move (plant ``u``,
    model ``y``), taken by the fraction ``gain (R,)`` from ``best_aim`` (the aim of that move); the
    orientation composed on SO(3) (``R_y R_uᵀ R_z``, a fraction of the geodesic from the best aim's;
    ``position_only``: the target's own axes)."""
    g = gain[:, None].to(z.dtype)
    position = best_aim[:, :3] + g * ((z[:, :3] - (u[:, :3] - y[:, :3])) - best_aim[:, :3])
    if position_only:
        return torch.cat([position, z[:, 3:]], dim=1)
    position = torch.where(torch.isfinite(position), position, z[:, :3])
    Ry, Ru, Rz, Ra = (pose_to_rotation(p).cpu().numpy() for p in (y, u, z, best_aim))
    full = Ry @ np.swapaxes(Ru, 1, 2) @ Rz  # the aim whose plant orientation is Rz if the error stays R_u R_yᵀ
    # a model's output whose axes are no rotation (an untrained network, NaN): no correction of the orientation
    full = np.where(_rotations(Ry)[:, None, None] & _rotations(Ru)[:, None, None], full, Rz)
    Ra = np.where(_rotations(Ra)[:, None, None], Ra, Rz)
    step = _rotvec(np.swapaxes(Ra, 1, 2) @ full) * gain.cpu().numpy()[:, None]
    R = torch.as_tensor(Ra @ _rotation(step), dtype=z.dtype, device=z.device)
    return encode_pose(R, position)


def solve_model_first(
    arm: Arm,
    targets: Tensor | np.ndarray,
    config: SolveConfig,
    plant: PoseSource,
    model: Model | None = None,
    start: Tensor | np.ndarray | None = None,
    device: str | torch.device = "cpu",
    on_round: Callable[[int, int], None] | None = None,
) -> SolveResult:
    """Solve ``targets (N, 9)`` on the model and move ``plant`` only to its answers (the module
    docstring); the other arguments as :func:`~dcmik_cli.solving.solvers.loop.solve`'s. ``on_round(m,
    searching)`` after every round. The result's ``pose`` is the plant's measured pose of ``q`` (no move
    is made again), its errors are judged on it, ``plant_queries`` are the moves, ``iterations`` the
    search iterations of every round of a target, and ``mse_curve`` (``max_moves + 1`` entries, ``[0]``
    NaN: nothing is measured before the first move) the mean squared error of the best move so far."""
    from dcmik_cli.solving.solvers.loop import solve

    t0 = time.perf_counter()
    dev = torch.device(device)
    z = as_batch(targets, POSE_DIM, None, "targets").to(dev)
    N, dof = z.shape[0], arm.dof
    source = search_source(arm, config, model)
    search = search_config(config, source is not None)
    # later rounds stay on the branch of the warm start: its restarts wake only where it stalls on the model
    later = replace(search, lazy_restarts=True)
    keys = target_keys(z.cpu().numpy(), config.seed)
    f64 = torch.float64
    if start is None:
        from dcmik_cli.solving.starts import default_start

        q_from = torch.as_tensor(default_start(arm), dtype=f64, device=dev).expand(N, dof).clone()
    else:
        q_from = as_batch(start, dof, N, "start").to(dev).expand(N, dof).clone()
    target_rotations = pose_to_rotation(z)
    inf = torch.full((N,), math.inf, dtype=f64, device=dev)
    best = {
        "q": q_from.clone(),
        "u": torch.zeros(N, POSE_DIM, dtype=f64, device=dev),
        "y": torch.zeros(N, POSE_DIM, dtype=f64, device=dev),
        "aim": z.clone(),
        "pos": inf.clone(),
        "rot": inf.clone(),
        "score": inf.clone(),
    }
    aim, gain = z.clone(), torch.ones(N, dtype=f64, device=dev)
    moves = torch.zeros(N, dtype=torch.long, device=dev)
    iterations = torch.zeros(N, dtype=torch.long, device=dev)
    restart = torch.zeros(N, dtype=torch.long, device=dev)
    stalled = torch.zeros(N, dtype=torch.bool, device=dev)
    converged = torch.zeros(N, dtype=torch.bool, device=dev)
    curve = [math.nan]
    rot_scale = 0.0 if config.position_only else config.pos_tol / config.rot_tol  # radians as arm lengths
    for m in range(1, config.max_moves + 1):
        rows = (~converged).nonzero()[:, 0]
        if rows.numel() == 0:
            break
        found = solve(
            arm,
            aim[rows],
            search if m == 1 else later,
            model=model,
            start=best["q"][rows] if m > 1 else q_from[rows],
            device=dev,
            pose_source=source,
            target_keys=keys[rows.cpu().numpy()] ^ np.uint64(m),  # each round its own draws
        )
        q = torch.as_tensor(found.q, dtype=f64, device=dev)
        y = torch.as_tensor(found.pose, dtype=f64, device=dev)  # the model's pose of its answer
        u = plant(q)  # one move of each searching target
        moves[rows] += 1
        iterations[rows] += torch.as_tensor(found.iterations, device=dev)
        pe, re = pose_errors(u, z[rows], target_rotations[rows])
        pe, re = torch.nan_to_num(pe, nan=math.inf), torch.nan_to_num(re, nan=math.inf)
        ok = (pe <= config.pos_tol) & ((re <= config.rot_tol) | config.position_only)
        score = torch.where(ok, 0.0, 1e6) + pe + rot_scale * re
        better = score < best["score"][rows]
        r = rows[better]
        for name, value in (("q", q), ("u", u), ("y", y), ("aim", aim[rows]), ("pos", pe), ("rot", re)):
            best[name][r] = value[better]
        best["score"][r] = score[better]
        restart[r] = torch.as_tensor(found.restart, device=dev)[better]
        if found.stalled is not None:
            stalled[r] = torch.as_tensor(found.stalled, device=dev)[better]
        converged[rows] = ok | converged[rows]
        # a move that made it worse: the model is wrong there, take less of it; one that helped: more again
        gain[rows] = torch.where(better, torch.clamp(gain[rows] * 2.0, max=1.0), gain[rows] * 0.5)
        b = {name: best[name][rows] for name in ("u", "y", "aim")}
        aim[rows] = reaim(z[rows], b["u"], b["y"], b["aim"], gain[rows], config.position_only)
        curve.append(float(((best["u"] - z) ** 2).mean(-1).mean()))
        if on_round is not None:
            on_round(m, int((~converged).sum()))
    out = ~converged
    curve += curve[-1:] * (config.max_moves + 1 - len(curve))  # every target solved early: its last value
    return SolveResult(
        q=best["q"].cpu().numpy(),
        pose=best["u"].cpu().numpy(),
        pos_err=best["pos"].cpu().numpy(),
        rot_err=best["rot"].cpu().numpy(),
        iterations=iterations.cpu().numpy().astype(np.int64),
        converged=converged.cpu().numpy(),
        mse_curve=np.asarray(curve, dtype=np.float64),
        seconds=time.perf_counter() - t0,
        restart=restart.cpu().numpy().astype(np.int64),
        plant_queries=moves.cpu().numpy().astype(np.int64),
        stalled=(stalled & out).cpu().numpy(),
        out_of_moves=out.cpu().numpy(),
    )


def model_first_sequence(
    arm: Arm,
    targets: np.ndarray,
    config: SolveConfig,
    plant: PoseSource,
    model: Model | None = None,
    start: np.ndarray | None = None,
    device: str | torch.device = "cpu",
    on_target: Callable[[int], None] | None = None,
) -> SolveResult:
    """:func:`solve_model_first` of ``targets (N, 9)`` in order, each from the previous answer (a path;
    :func:`~dcmik_cli.solving.solvers.loop.solve_sequence`'s rules: the first with at least ``FIRST_RESTARTS``)."""
    from dcmik_cli.solving.solvers.loop import FIRST_RESTARTS

    t0 = time.perf_counter()
    opening = replace(config, restarts=max(config.restarts, FIRST_RESTARTS))
    results: list[SolveResult] = []
    first = None if start is None else np.asarray(start).reshape(-1, arm.dof)[:1]
    for i in range(len(targets)):  # the order is the point: each target starts from the answer before it
        begin = first if not results else results[-1].q
        cfg = opening if not results else config
        results.append(solve_model_first(arm, targets[i : i + 1], cfg, plant, model, begin, device))
        if on_target is not None:
            on_target(i + 1)
    return replace(SolveResult.concat(results), seconds=time.perf_counter() - t0)
