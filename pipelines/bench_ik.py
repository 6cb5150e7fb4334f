"""IK solvers under one interface for `make bench`, and the one success check they are all judged by.

Every solver gets the same targets in dcmik's pose encoding (docs/design.md §1.3: position in arm lengths,
base frame) and returns joint vectors ``q (N, dof)``; :func:`evaluate` puts every ``q`` through
dcmik's own forward kinematics and :func:`dcmik_cli.geometry.kinematics.pose_errors`, so a solver's own
convergence flags never count. Targets are converted to each library's units and frames here:

- pytorch_kinematics: metres in the chain's root frame (the arm's base link), orientation as a
  ``w, x, y, z`` quaternion;
- PyBullet: metres and an ``x, y, z, w`` quaternion in the *world* frame, for the end-effector link's
  URDF frame (``calculateInverseKinematics`` targets the link frame, not its centre of mass).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from dcmik_cli.geometry.arms import Arm
from dcmik_cli.geometry.kinematics import pose_errors, pose_to_rotation
from dcmik_cli.solving.solvers import SOLVERS, SolveConfig, solve

POS_TOL = 1e-3  # arm lengths (docs/design.md §4)
ROT_TOL = 0.01  # radians
TIGHT_POS_M = 1e-5  # metres: the precision TRAC-IK is judged at (a tight-tolerance row, converted per arm)
TIGHT_ROT = 1e-4  # radians


# --- targets and the check ---------------------------------------------------------------------
def make_targets(arm: Arm, n: int, seed: int) -> tuple[np.ndarray, torch.Tensor]:
    """``(q (n, dof), targets (n, 9) float64)``: the poses of uniform random joint vectors."""
    q, poses = arm.random_targets(n, np.random.default_rng(seed))
    return q, torch.as_tensor(poses)


@dataclass
class Check:
    """The outcome of one solver's ``q`` on the targets, by dcmik's kinematics."""

    pos_err: np.ndarray
    rot_err: np.ndarray
    success: np.ndarray
    outside_limits: int

    @property
    def success_rate(self) -> float:
        return float(self.success.mean())

    def summary(self) -> dict[str, float]:
        return {
            "success": round(self.success_rate, 4),
            "pos_err_median": float(np.median(self.pos_err)),
            "rot_err_median": float(np.median(self.rot_err)),
            "pos_err_p95": float(np.percentile(self.pos_err, 95)),
            "rot_err_p95": float(np.percentile(self.rot_err, 95)),
            "outside_limits": self.outside_limits,
        }


def evaluate(
    arm: Arm, q: np.ndarray, targets: torch.Tensor, pos_tol: float = POS_TOL, rot_tol: float = ROT_TOL
) -> Check:
    """Success at ``pos_err ≤ pos_tol`` arm lengths and ``rot_err ≤ rot_tol`` rad of ``q (N, dof)``'s true
    pose (by default the bench's threshold, 1e-3 arm lengths and 0.01 rad)."""
    qt = torch.as_tensor(np.asarray(q, dtype=np.float64))
    if qt.shape != (targets.shape[0], arm.dof):
        raise ValueError(f"solver returned q of shape {tuple(qt.shape)}, expected {(targets.shape[0], arm.dof)}")
    with torch.no_grad():
        pe, re = pose_errors(arm.forward_kinematics(qt), targets)
    pe = torch.nan_to_num(pe, nan=math.inf).numpy()
    re = torch.nan_to_num(re, nan=math.inf).numpy()
    lo, hi = arm.limits()
    slack = 1e-9
    outside = int((~((q >= lo - slack) & (q <= hi + slack)).all(axis=1)).sum())
    return Check(pos_err=pe, rot_err=re, success=(pe <= pos_tol) & (re <= rot_tol), outside_limits=outside)


def target_frames(arm: Arm, targets: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """``(R_base_ee (N, 3, 3), p_base_ee (N, 3) in metres)`` of the targets."""
    R = pose_to_rotation(targets).numpy()
    p = targets[:, :3].numpy() * arm.scale
    return R, p


def matrix_to_quaternion_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(N, 4)`` as ``x, y, z, w`` from rotation matrices ``(N, 3, 3)`` (Shepperd)."""
    R = np.asarray(R, dtype=np.float64)
    out = np.empty((len(R), 4))
    for k, m in enumerate(R):
        t = np.trace(m)
        if t > 0:
            s = math.sqrt(t + 1.0) * 2
            w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
        elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
            s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
            w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
        elif m[1, 1] > m[2, 2]:
            s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
            w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
        else:
            s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
            w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
        q = np.array([x, y, z, w])
        out[k] = q / np.linalg.norm(q)
    return out


# --- solvers -----------------------------------------------------------------------------------
@dataclass
class Solver:
    """A named IK solver: ``run(targets (N, 9)) -> q (N, dof)``; ``note`` and ``settings`` go into the
    report. Its success is judged at its own ``pos_tol`` (arm lengths) and ``rot_tol`` (rad): the bench's
    threshold unless it is a tight-tolerance row."""

    name: str
    run: Callable[[torch.Tensor], np.ndarray]
    settings: dict[str, Any] = field(default_factory=dict)
    note: str = ""
    pos_tol: float = POS_TOL
    rot_tol: float = ROT_TOL


def dcmik_solvers() -> tuple[str, ...]:
    """dcmik's solver methods, in the registry's order (:data:`dcmik_cli.solving.solvers.SOLVERS`): the one list
    the bench runs and reports."""
    return tuple(SOLVERS)


def needs_model(method: str) -> bool:
    """Whether a dcmik method steps through the learned model (the registry says)."""
    return SOLVERS[method].needs_model


def dcmik_label(method: str) -> str:
    """The bench's name of a dcmik method: ``dcmik-<method>``."""
    return f"dcmik-{method}"


# Which settings of a dcmik method the report lists; a method missing here lists every setting.
DCMIK_SETTING_KEYS = {
    "exact": ("iterations", "restarts", "damping", "rot_weight", "patience", "seed"),
    "lm": (
        "iterations",
        "restarts",
        "damping",
        "jacobian_every",
        "start_pool",
        "feedback",
        "gamma_pos",
        "gamma_rot",
        "rot_weight",
        "patience",
        "seed",
    ),
    "fd": ("iterations", "restarts", "damping", "rot_weight", "patience", "seed"),
    "gradient": (
        "iterations",
        "restarts",
        "eta",
        "momentum",
        "feedback",
        "gamma_pos",
        "gamma_rot",
        "metric_every",
        "rot_weight",
        "patience",
        "seed",
    ),
}


def dcmik_solver(name: str, arm: Arm, config: SolveConfig, model: Any = None) -> Solver:
    """dcmik's own solver (one of :func:`dcmik_solvers`) through :func:`dcmik_cli.solving.solvers.solve`, judged at
    the tolerances it solves to (``config.pos_tol``, ``config.rot_tol``)."""

    def run(targets: torch.Tensor) -> np.ndarray:
        return solve(arm, targets, config, model=model).q

    every = {k: v for k, v in config.to_json().items() if k not in ("trace", "trace_q", "lock")}
    keys = DCMIK_SETTING_KEYS.get(config.method, tuple(every))
    settings = {"method": config.method, **{k: every[k] for k in keys if k in every}}
    if (config.pos_tol, config.rot_tol) != (POS_TOL, ROT_TOL):
        settings.update(pos_tol=config.pos_tol, rot_tol=config.rot_tol)
    return Solver(name, run, settings, SOLVERS[config.method].summary, config.pos_tol, config.rot_tol)


def pk_solver(
    arm: Arm,
    urdf_text: str,
    ee_link: str,
    seed: int,
    max_iterations: int = 30,
    num_retries: int = 10,
    lr: float = 0.2,
    dtype: torch.dtype = torch.float32,
) -> Solver:
    """pytorch_kinematics' ``PseudoInverseIK`` with the settings its README documents (30 iterations,
    10 retries, ``lr=0.2``, early stopping when any retry converged or no retry improves), its default
    float32, and its tolerances set to our success threshold (1e-3 arm lengths in metres, 0.01 rad)."""
    import pytorch_kinematics as pk
    from pytorch_kinematics.transforms import rotation_conversions

    from dcmik_cli.geometry.arms.pybullet import strip_geometry
    from pipelines.bench_urdf import build_pk_chain

    chain = build_pk_chain(strip_links(strip_geometry(urdf_text)), ee_link, dtype=dtype)
    names = list(chain.get_joint_parameter_names())
    if names != list(arm.joint_names):
        raise ValueError(f"pytorch_kinematics sees joints {names}, dcmik {list(arm.joint_names)}")
    lim = torch.tensor(chain.get_joint_limits(), dtype=dtype)  # (2, dof)
    gen = torch.Generator().manual_seed(seed)
    retry_configs = lim[0] + torch.rand(num_retries, arm.dof, generator=gen, dtype=dtype) * (lim[1] - lim[0])

    def run(targets: torch.Tensor) -> np.ndarray:
        R, p = target_frames(arm, targets)
        quat = rotation_conversions.matrix_to_quaternion(torch.from_numpy(R)).to(dtype)
        goal = pk.Transform3d(pos=torch.from_numpy(p).to(dtype), rot=quat, dtype=dtype)
        ik = pk.PseudoInverseIK(
            chain,
            max_iterations=max_iterations,
            num_retries=num_retries,
            retry_configs=retry_configs,
            joint_limits=lim.T,
            early_stopping_any_converged=True,
            early_stopping_no_improvement="all",
            lr=lr,
            pos_tolerance=POS_TOL * arm.scale,
            rot_tolerance=ROT_TOL,
        )
        sol = ik.solve(goal)
        # per target: a converged retry if any, else the one with the smallest error
        score = sol.err_pos.double() / arm.scale + sol.err_rot.double()
        score = torch.where(sol.converged, torch.zeros_like(score), torch.nan_to_num(score, nan=math.inf))
        best = score.argmin(dim=1)
        q = sol.solutions[torch.arange(len(best)), best].double().numpy()
        return np.clip(q, *arm.limits())  # limits rounded to float32 lie up to 1e-7 outside ours

    settings = {
        "class": "PseudoInverseIK",
        "max_iterations": max_iterations,
        "num_retries": num_retries,
        "lr": lr,
        "early_stopping_any_converged": True,
        "early_stopping_no_improvement": "all",
        "pos_tolerance_m": POS_TOL * arm.scale,
        "rot_tolerance": ROT_TOL,
        "dtype": str(dtype).replace("torch.", ""),
        "retry_configs": f"{num_retries} uniform within limits, seed {seed}",
    }
    return Solver("pytorch_kinematics", run, settings, "PseudoInverseIK, the settings of its README")


def strip_links(urdf_text: str) -> str:
    """Drop the ``<contact>`` elements of links (unknown to pytorch_kinematics' parser, which warns)."""
    import xml.etree.ElementTree as ET

    root = ET.fromstring(urdf_text.encode("utf-8"))
    for link in root.iter("link"):
        for elem in link.findall("contact"):
            link.remove(elem)
    return ET.tostring(root, encoding="unicode")


def pybullet_solver(
    arm: Arm,
    seed: int,
    calls: int = 10,
    restarts: int = 9,
    max_iterations: int = 100,
    residual: float = 1e-7,
) -> Solver:
    """PyBullet's ``calculateInverseKinematics`` (damped least squares with its null-space terms) in a
    loop: up to ``calls`` calls per start, each from the last result projected onto the joint limits
    and with that result as the rest pose (a fixed rest pose pulls the null-space solution off the
    target); a start ends when PyBullet's own link frame meets the success threshold. The first start
    is the middle of the limits, up to ``restarts`` more are uniform random (seeded); the best is kept."""
    from dcmik_cli.geometry.arms.pybullet import PyBulletArm, pb

    def run(targets: torch.Tensor) -> np.ndarray:
        R, p = target_frames(arm, targets)
        rng = np.random.default_rng(seed)
        with PyBulletArm(arm) as sim:
            ids = sim.ids
            c, body, ee = ids.client, ids.body, ids.ee
            R_wb, p_wb = sim.link_frame(ids.base)
            movable = [
                i
                for i in range(pb.getNumJoints(body, physicsClientId=c))
                if pb.getJointInfo(body, i, physicsClientId=c)[2] != pb.JOINT_FIXED
            ]
            info = [pb.getJointInfo(body, i, physicsClientId=c) for i in movable]
            ll = np.array([x[8] for x in info], dtype=np.float64)
            ul = np.array([x[9] for x in info], dtype=np.float64)
            ll, ul = np.minimum(ll, ul), np.maximum(ll, ul)
            ours = [movable.index(j) for j in ids.joints]  # positions of dcmik's q in PyBullet's list
            lo, hi = arm.limits()
            ll[ours], ul[ours] = lo, hi
            jr = (ul - ll).tolist()
            mid = 0.5 * (ll + ul)
            out = np.empty((len(p), arm.dof))
            for k in range(len(p)):
                p_w = (R_wb @ p[k] + p_wb).tolist()
                R_w = R_wb @ R[k]
                quat = matrix_to_quaternion_xyzw(R_w[None])[0].tolist()
                best_err, best_q = math.inf, mid[ours]
                for r in range(restarts + 1):
                    cur = mid.copy() if r == 0 else ll + rng.random(len(ll)) * (ul - ll)
                    for j, v in zip(movable, cur, strict=True):
                        pb.resetJointState(body, j, float(v), physicsClientId=c)
                    err, solved = math.inf, False
                    for _ in range(calls):
                        sol = pb.calculateInverseKinematics(
                            body,
                            ee,
                            p_w,
                            quat,
                            lowerLimits=ll.tolist(),
                            upperLimits=ul.tolist(),
                            jointRanges=jr,
                            restPoses=cur.tolist(),
                            maxNumIterations=max_iterations,
                            residualThreshold=residual,
                            physicsClientId=c,
                        )
                        cur = np.clip(np.asarray(sol, dtype=np.float64), ll, ul)
                        for j, v in zip(movable, cur, strict=True):
                            pb.resetJointState(body, j, float(v), physicsClientId=c)
                        state = pb.getLinkState(body, ee, computeForwardKinematics=True, physicsClientId=c)
                        pe = float(np.linalg.norm(np.asarray(state[4]) - p_w)) / arm.scale
                        Rc = np.asarray(pb.getMatrixFromQuaternion(state[5])).reshape(3, 3)
                        re = math.acos(max(-1.0, min(1.0, (float(np.trace(Rc.T @ R_w)) - 1.0) / 2.0)))
                        err, solved = pe + re, pe <= POS_TOL and re <= ROT_TOL
                        if solved:
                            break
                    if err < best_err:
                        best_err, best_q = err, cur[ours].copy()
                    if solved:
                        break
                out[k] = best_q
        return out

    settings = {
        "call": "calculateInverseKinematics",
        "calls_per_start": calls,
        "restarts": restarts,
        "maxNumIterations": max_iterations,
        "residualThreshold": residual,
        "null_space": "lower/upperLimits, jointRanges, restPoses = current joints",
        "projection": "clip to limits after every call",
    }
    return Solver("pybullet", run, settings, "calculateInverseKinematics in a loop with restarts")


# --- timing ------------------------------------------------------------------------------------
def bench_solver(
    solver: Solver,
    arm: Arm,
    targets: torch.Tensor,
    runs: int,
    warmup: int = 20,
    budget_s: float = math.inf,
) -> tuple[dict[str, Any], Check]:
    """Warm up on the first ``warmup`` targets, then time up to ``runs`` full solves, stopping early
    once the next run would take the timed total past ``budget_s`` (at least one run always happens).
    The row reports the median seconds and the check of the last run at the solver's own tolerances
    (``pos_tol``, ``rot_tol`` in the row); ``deterministic`` says whether every run returned the same
    joint vectors (every solver here is seeded)."""
    return bench_solvers([(solver, runs)], arm, targets, warmup, budget_s)[0]


def bench_solvers(
    solvers: list[tuple[Solver, int]],
    arm: Arm,
    targets: torch.Tensor,
    warmup: int = 20,
    budget_s: float = math.inf,
    log: Callable[[str], None] | None = None,
) -> list[tuple[dict[str, Any], Check]]:
    """:func:`bench_solver` for several ``(solver, runs)`` that take turns: every solver's first run,
    then every solver's second, and so on (each within its own ``runs`` and ``budget_s``). The host of
    a virtual machine speeds up and slows down over minutes; taken in turns, every solver meets the
    same spells, and a comparison between them is not one of moments."""
    for solver, _ in solvers:
        if warmup:
            solver.run(targets[:warmup])
    seconds: list[list[float]] = [[] for _ in solvers]
    qs: list[list[np.ndarray]] = [[] for _ in solvers]
    for turn in range(max((runs for _, runs in solvers), default=0)):
        for i, (solver, runs) in enumerate(solvers):
            s = seconds[i]
            if turn >= runs or (s and sum(s) + s[-1] > budget_s):
                continue
            t0 = time.perf_counter()
            qs[i].append(solver.run(targets))
            s.append(time.perf_counter() - t0)
            if log is not None:
                log(f"  turn {turn + 1}: {solver.name} {s[-1]:.2f} s")
    out = []
    for (solver, _), s, q_runs in zip(solvers, seconds, qs, strict=True):
        q = q_runs[-1]
        check = evaluate(arm, q, targets, solver.pos_tol, solver.rot_tol)
        row = {
            "solver": solver.name,
            "targets": int(targets.shape[0]),
            "pos_tol": solver.pos_tol,
            "rot_tol": solver.rot_tol,
            **check.summary(),
            "seconds": float(np.median(s)),
            "runs": len(s),
            "seconds_runs": [round(x, 4) for x in s],
            "deterministic": all(np.array_equal(q, other) for other in q_runs),
            "note": solver.note,
            "settings": solver.settings,
        }
        out.append((row, check))
    return out
