"""The strongest IK a user would pick where the kinematics are known, for `make bench`:
roboticstoolbox-python's compiled ``ik_LM`` and pinocchio's damped least squares, and the UR5 of
example-robot-data. They come with the ``bench`` extra (``pip install -e .[bench]``); where they are
missing, :func:`missing` says which, and the bench records the rows as skipped. Nothing downloads.

Both load the arm's own URDF text (meshes stripped, as pytorch_kinematics does) and are checked
against dcmik's kinematics before they solve anything. Targets are dcmik's 9-vectors; each library
gets the end-effector frame in metres in the arm's base frame. Their tolerances are set so that their
own success implies the bench's (the position error in metres and the angle each within the bound):

- roboticstoolbox ``ETS.ik_LM`` (C++, Chan's damping): up to 100 searches × 30 iterations from random
  starts (its defaults), success when ``E = ½ eᵀe ≤ tol`` with ``e`` the position error and the
  angle-axis error, so ``tol = ½ min(pos_tol_m, rot_tol)²``.
- pinocchio: the damped least-squares loop of its documentation (``framesForwardKinematics``,
  ``log6``, ``computeFrameJacobian``, ``Jlog6``, a full step with ``λ = 1e-6``, projected onto the
  limits), up to 100 iterations per start, from the middle of the limits (or the given start), then up
  to 10 seeded random starts; a start ends when the position and angle errors are within the bounds.
"""

from __future__ import annotations

import importlib.util
import site
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dcmik_cli.geometry.arms import Arm, urdf_arm
from dcmik_cli.geometry.arms.pybullet import strip_geometry
from pipelines.bench_ik import POS_TOL, ROT_TOL, Solver, target_frames

UR5_FILE = "ur_description/urdf/ur5_robot.urdf"  # in example-robot-data's robots folder
UR5_BASE, UR5_EE = "base_link", "tool0"
RTB_ITERATIONS, RTB_SEARCHES = 30, 100
PIN_ITERATIONS, PIN_RESTARTS, PIN_DAMPING = 100, 10, 1e-6
FK_CHECK_TOL = 1e-9  # metres / axis components: an anchor whose FK differs from dcmik's is refused


def missing() -> list[str]:
    """The bench extra's packages that cannot be imported here."""
    mods = {"roboticstoolbox": "roboticstoolbox-python", "pinocchio": "pin"}
    out = [pkg for mod, pkg in mods.items() if importlib.util.find_spec(mod) is None]
    if ur5_path() is None:
        out.append("example-robot-data")
    return out


def ur5_path() -> Path | None:
    """example-robot-data's ``ur5_robot.urdf`` (installed by pip under ``cmeel.prefix``), or ``None``."""
    roots = [Path(p) for p in [*site.getsitepackages(), site.getusersitepackages(), *sys.path] if p]
    for root in roots:
        f = root / "cmeel.prefix" / "share" / "example-robot-data" / "robots" / UR5_FILE
        if f.is_file():
            return f
    return None


def ur5_arm() -> Arm:
    """The UR5 of example-robot-data, ``base_link`` → ``tool0`` (raises where it is not installed)."""
    path = ur5_path()
    if path is None:
        raise FileNotFoundError("example-robot-data is not installed (pip install -e .[bench])")
    return urdf_arm(path, ee_link=UR5_EE, base_link=UR5_BASE)


def _frames(arm: Arm, targets: torch.Tensor) -> np.ndarray:
    """``(N, 4, 4)`` homogeneous end-effector frames (metres) of dcmik targets."""
    R, p = target_frames(arm, targets)
    T = np.tile(np.eye(4), (len(p), 1, 1))
    T[:, :3, :3], T[:, :3, 3] = R, p
    return T


def _dcmik_frames(arm: Arm, q: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return _frames(arm, arm.forward_kinematics(torch.from_numpy(q)))


def _urdf_file(arm: Arm, folder: Path) -> Path:
    f = folder / f"{arm.name}.urdf"
    f.write_text(strip_geometry(arm.urdf or ""))
    return f


class Rtb:
    """roboticstoolbox's ETS of the arm's path, checked against dcmik's FK."""

    def __init__(self, arm: Arm) -> None:
        import tempfile
        import warnings

        import roboticstoolbox as rtb

        with tempfile.TemporaryDirectory() as folder, warnings.catch_warnings():
            warnings.simplefilter("ignore")  # Robot.URDF's deprecation notice
            robot = rtb.Robot.URDF(str(_urdf_file(arm, Path(folder))))
        self.arm = arm
        self.ets = robot.ets(start=arm.base_link, end=arm.ee_link)
        if self.ets.n != arm.dof:
            raise ValueError(f"roboticstoolbox sees {self.ets.n} joints on the path, dcmik {arm.dof}")
        q = arm.sample_joints(16, np.random.default_rng(0))
        ours = _dcmik_frames(arm, q)
        theirs = np.array([np.asarray(self.ets.fkine(x).A) for x in q])
        err = float(np.abs(ours - theirs).max())
        if err > FK_CHECK_TOL:
            raise ValueError(f"roboticstoolbox's FK differs from dcmik's by {err:.3g}")

    def solve(self, T: np.ndarray, q0: np.ndarray | None, tol: float) -> np.ndarray:
        sol = self.ets.ik_LM(T, q0=q0, ilimit=RTB_ITERATIONS, slimit=RTB_SEARCHES, tol=tol, joint_limits=True)
        return np.clip(np.asarray(sol[0], dtype=np.float64), *self.arm.limits())


def rtb_tol(arm: Arm, pos_tol: float, rot_tol: float) -> float:
    """ik_LM's residual bound ``E = ½ eᵀe`` for which its success implies ours (``pos_tol`` in arm lengths)."""
    return 0.5 * min(pos_tol * arm.scale, rot_tol) ** 2


def rtb_solver(arm: Arm, name: str = "roboticstoolbox", pos_tol: float = POS_TOL, rot_tol: float = ROT_TOL) -> Solver:
    """``ik_LM`` called target by target from Python, as a user would."""
    r = Rtb(arm)
    tol = rtb_tol(arm, pos_tol, rot_tol)

    def run(targets: torch.Tensor) -> np.ndarray:
        return np.array([r.solve(T, None, tol) for T in _frames(arm, targets)])

    settings = {
        "call": "ETS.ik_LM",
        "ilimit": RTB_ITERATIONS,
        "slimit": RTB_SEARCHES,
        "tol": tol,
        "method": "chan",
        "joint_limits": True,
        "starts": "its own random search starts",
    }
    return Solver(name, run, settings, "roboticstoolbox-python ik_LM (C++), one call per target", pos_tol, rot_tol)


class Pin:
    """pinocchio's model of the arm's path (joints off the path locked at 0), checked against dcmik's FK."""

    def __init__(self, arm: Arm) -> None:
        import pinocchio as pin

        full = pin.buildModelFromXML(strip_geometry(arm.urdf or ""))
        lock = [full.getJointId(n) for n in list(full.names)[1:] if n not in arm.joint_names]
        self.model = pin.buildReducedModel(full, lock, pin.neutral(full)) if lock else full
        if list(self.model.names)[1:] != list(arm.joint_names) or self.model.nq != arm.dof:
            raise ValueError(f"pinocchio sees joints {list(self.model.names)[1:]}, dcmik {list(arm.joint_names)}")
        self.data = self.model.createData()
        self.frame = self.model.getFrameId(arm.ee_link)
        self.pin, self.arm = pin, arm
        self.lo, self.hi = arm.limits()
        q = arm.sample_joints(16, np.random.default_rng(0))
        ours = _dcmik_frames(arm, q)
        theirs = np.array([self.fk(x) for x in q])
        err = float(np.abs(ours - theirs).max())
        if err > FK_CHECK_TOL:
            raise ValueError(f"pinocchio's FK differs from dcmik's by {err:.3g}")

    def fk(self, q: np.ndarray) -> np.ndarray:
        self.pin.framesForwardKinematics(self.model, self.data, q)
        return np.asarray(self.data.oMf[self.frame].homogeneous)

    def solve(
        self, T: np.ndarray, q0: np.ndarray | None, pos_tol_m: float, rot_tol: float, rng: np.random.Generator
    ) -> np.ndarray:
        pin, model, data, fid = self.pin, self.model, self.data, self.frame
        goal = pin.SE3(T[:3, :3].copy(), T[:3, 3].copy())
        q = 0.5 * (self.lo + self.hi) if q0 is None else np.asarray(q0, dtype=np.float64).copy()
        best, best_err = q, np.inf
        eye = np.eye(6)
        for _ in range(PIN_RESTARTS + 1):
            for _ in range(PIN_ITERATIONS):
                pin.framesForwardKinematics(model, data, q)
                iMd = data.oMf[fid].actInv(goal)
                # the bench's errors: position distance, geodesic angle
                pe = float(np.linalg.norm(data.oMf[fid].translation - goal.translation))
                re = float(np.linalg.norm(pin.log3(iMd.rotation)))
                if pe + re < best_err:
                    best, best_err = q.copy(), pe + re
                if pe <= pos_tol_m and re <= rot_tol:
                    return q
                err = pin.log(iMd).vector
                J = pin.computeFrameJacobian(model, data, q, fid)
                J = -pin.Jlog6(iMd.inverse()) @ J
                v = -J.T @ np.linalg.solve(J @ J.T + PIN_DAMPING * eye, err)
                q = np.clip(pin.integrate(model, q, v), self.lo, self.hi)
            q = self.lo + rng.random(len(q)) * (self.hi - self.lo)
        return best


def pinocchio_solver(
    arm: Arm, name: str = "pinocchio", pos_tol: float = POS_TOL, rot_tol: float = ROT_TOL, seed: int = 0
) -> Solver:
    """pinocchio's damped least squares, target by target from Python."""
    p = Pin(arm)

    def run(targets: torch.Tensor) -> np.ndarray:
        rng = np.random.default_rng(seed)
        return np.array([p.solve(T, None, pos_tol * arm.scale, rot_tol, rng) for T in _frames(arm, targets)])

    settings = {
        "loop": "framesForwardKinematics, log6, computeFrameJacobian, Jlog6, full damped step",
        "damping": PIN_DAMPING,
        "iterations_per_start": PIN_ITERATIONS,
        "restarts": PIN_RESTARTS,
        "starts": f"middle of the limits, then seeded uniform (seed {seed})",
    }
    return Solver(
        name, run, settings, "pinocchio's damped least squares (its docs' loop), per target", pos_tol, rot_tol
    )


def anchor_solvers(arm: Arm, runs: int, tight: tuple[float, float] | None = None) -> list[tuple[Solver, Any]]:
    """``(solver, runs)`` of the anchors at the bench's tolerances, or at ``tight = (pos_tol, rot_tol)``
    (arm lengths, rad) as the ``-tight`` rows."""
    if tight is None:
        return [(rtb_solver(arm), runs), (pinocchio_solver(arm), runs)]
    pos, rot = tight
    return [
        (rtb_solver(arm, "roboticstoolbox-tight", pos, rot), runs),
        (pinocchio_solver(arm, "pinocchio-tight", pos, rot), runs),
    ]
