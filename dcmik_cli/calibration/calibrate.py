"""Geometric kinematic calibration of a URDF from measured poses (``dcmik calibrate``).

The parameters (docs/design.md §1.6): every joint on the URDF path base link → end-effector link,
fixed or movable, carries a 6-vector that changes its ``<origin>``; a movable joint's vector holds its
**zero offset** (revolute: a rotation about its axis, prismatic: a shift along it), which is folded into
the joint's own origin when the URDF is written:

- revolute / continuous: ``T' = [R·Exp(ω⊥) · Rot(axis, δθ) | p + t]`` (``t`` 3, ``ω⊥`` 2 ⊥ the axis, ``δθ``);
- prismatic: ``T' = [R·Exp(ω) | p + t⊥ + R·Exp(ω)·axis·δd]`` (``t⊥`` 2 ⊥ the axis, ``δd``, ``ω`` 3);
- fixed: ``T' = [R·Exp(ω) | p + t]``.

``t`` is in the parent link's frame (metres), ``ω`` in the joint frame (radians). The first joint's
vector spans a full rigid motion of the path: it is the **base** transform. The last joint's, when the
end-effector link hangs on a fixed joint (``panda_hand`` on ``panda_hand_joint``), is the **tool**
transform; after a movable last joint a tool could only be written as a new link, so there is none.

The fit (:mod:`dcmik_cli.calibration.fit`: ``scipy.optimize.least_squares`` under a robust loss, the
geometry and the joints' terms together) is maximum a posteriori: the residual of each measured row is
the position difference over ``pos_sigma`` and the rotation difference (the vector of
``R_measᵀ·R_model``'s skew part) over ``rot_sigma``, and a Tikhonov prior pulls every parameter toward
its nominal value with standard deviations ``prior_pos`` and ``prior_rot``. A combination of
parameters that the data cannot see (a shift along a revolute axis, traded with the next origin's)
then stays at its nominal value, and one it sees well is unbiased to far below the noise. Derivatives are
autograd through :meth:`CalibrationChain.end_effector`: the path's changed origins folded into the
constants of :func:`~dcmik_cli.geometry.walk.walk_chain`, the walk of
:class:`~dcmik_cli.geometry.arms.urdf.UrdfArm` (checked against it in tests/test_walk.py, against PyBullet in
tests/test_calibrate.py).

A held-out share of the rows (``holdout``) is never fitted: the pose error on it before (the nominal
URDF) and after tells whether calibration helped. The written URDF is the input text with only the
changed joints' ``<origin>`` attributes rewritten (an origin is added where a joint had none).

Bad input — an unreadable URDF or measurement file, joint columns that are not the path's movable
joints, too few rows for the parameters — raises :class:`~dcmik_cli.errors.DcmikError`.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from dcmik_cli.errors import DcmikError, name_mismatch, ref
from dcmik_cli.geometry.kinematics import axis_angle_rotation, exp_so3, skew_vector
from dcmik_cli.geometry.units import geodesic_angle, matrix_to_rpy
from dcmik_cli.geometry.walk import FoldedChain, folded_chain, walk_chain
from dcmik_cli.settings import at_least, integer_in, one_of, positive, setting, share, validate

PARAMS_PER_JOINT = 6
MIN_HOLDOUT_ROWS = 5
WRITE_CHECK_TOL = 1e-9  # metres / radians: the written URDF must reproduce the fitted chain to this
UNCHANGED = 1e-12  # metres / radians: a joint whose parameters all stay below this keeps its origin text


@dataclass(frozen=True)
class CalibrationConfig:
    """The fit's settings, each a :func:`~dcmik_cli.settings.setting` from which ``dcmik calibrate``'s
    option is made (docs/design.md §9.3); :meth:`check` refuses bad values as :class:`FieldError`."""

    # share of the rows kept out of the fit, to report the error on
    holdout: float = setting(0.2, "share of the rows held out to report on", check=share)
    seed: int = setting(0, "which rows are held out", check=at_least(0))
    iterations: int = setting(100, "model evaluations of each least-squares fit at most", check=at_least(1))
    # the tracker's noise weights the residual
    pos_sigma: float = setting(5e-5, "tracker position noise, metres", check=positive)
    rot_sigma: float = setting(3e-4, "tracker rotation noise, radians", check=positive)
    prior_pos: float = setting(0.01, "prior std of an origin's shift from nominal, metres", check=positive)
    prior_rot: float = setting(0.02, "prior std of an origin's turn or zero offset, radians", check=positive)
    # the joints' physics (dcmik_cli.geometry.joint_terms) and how they are chosen
    terms: str = setting(
        "physical",
        "physical: geometry plus the joint terms that lower the held-out error; geometric: origins only",
        check=one_of(lambda: ("physical", "geometric")),
    )
    harmonics: int = setting(3, "transmission harmonics of each joint's angle tried", check=integer_in(1, 8))
    prior_transmission: float = setting(0.01, "prior std of a transmission harmonic, radians", check=positive)
    prior_compliance: float = setting(1e-3, "prior std of a joint's compliance, rad/N·m", check=positive)
    prior_payload_mass: float = setting(2.0, "prior std of the payload's mass, kg", check=positive)
    min_gain: float = setting(0.02, "a term group is kept if it lowers the held-out error by this share", check=share)
    loss: str = setting(
        "soft_l1",
        "robust loss of the least-squares fit (linear: plain least squares)",
        check=one_of(lambda: ("linear", "soft_l1", "huber", "cauchy", "arctan")),
    )
    f_scale: float = setting(3.0, "where the robust loss turns linear, in noise sigmas", check=positive)

    def __post_init__(self) -> None:
        validate(self)

    def check(self) -> None:
        """Every field's bound (also run on construction)."""
        validate(self)


@dataclass(frozen=True)
class PathJoint:
    """One joint of the path base → end effector: its nominal origin and, if it moves, its axis."""

    name: str
    type: str  # fixed, revolute, continuous, prismatic
    origin: np.ndarray  # (4, 4) nominal origin, parent link → joint frame
    axis: np.ndarray  # (3,) unit for rotations (as written for prismatic), zeros for fixed joints
    basis: np.ndarray  # (3, 3) the 6-vector's frame: rows ⊥ axis, ⊥ axis, axis (identity for fixed)

    @property
    def movable(self) -> bool:
        return self.type != "fixed"


def _perpendicular_basis(axis: np.ndarray) -> np.ndarray:
    """Rows ``(b1, b2, a)``: an orthonormal frame whose last row is the unit ``axis``."""
    a = axis / np.linalg.norm(axis)
    helper = np.eye(3)[int(np.argmin(np.abs(a)))]
    b1 = np.cross(a, helper)
    b1 /= np.linalg.norm(b1)
    return np.stack([b1, np.cross(a, b1), a])


@dataclass(frozen=True)
class CalibrationChain:
    """The URDF path as a function of the calibration parameters ``theta (6 · joints,)``."""

    joints: tuple[PathJoint, ...]
    joint_names: tuple[str, ...]  # the movable ones, in path order (the measurement columns)
    base_link: str
    ee_link: str
    scale: float  # the nominal arm's length (m)
    urdf: str = field(repr=False)

    @property
    def n_params(self) -> int:
        return PARAMS_PER_JOINT * len(self.joints)

    @property
    def has_tool(self) -> bool:
        return not self.joints[-1].movable

    def labels(self) -> list[str]:
        """A name per parameter: ``<joint> x`` (shift, parent frame), ``<joint> rx`` (turn, joint frame),
        ``<joint> ⊥1`` / ``⊥2`` (perpendicular to a movable joint's axis), ``<joint> offset``."""
        out = []
        for j in self.joints:
            if j.type == "fixed":
                out += [f"{j.name} {c}" for c in ("x", "y", "z", "rx", "ry", "rz")]
            elif j.type == "prismatic":
                out += [f"{j.name} {c}" for c in ("shift ⊥1", "shift ⊥2", "offset", "rx", "ry", "rz")]
            else:
                out += [f"{j.name} {c}" for c in ("x", "y", "z", "turn ⊥1", "turn ⊥2", "offset")]
        return out

    def is_rotation(self) -> np.ndarray:
        """``(P,)`` bool: which parameters are angles (radians), the rest lengths (metres)."""
        # every kind's 6-vector is three lengths, then three angles (a prismatic offset is a length: its
        # slot is the third)
        return np.tile([False, False, False, True, True, True], len(self.joints))

    def role(self, k: int) -> str:
        """``base``, ``tool`` or ``joint`` of path joint ``k``."""
        if k == 0:
            return "base"
        if k == len(self.joints) - 1 and self.has_tool:
            return "tool"
        return "joint"

    def origins(self, theta: Tensor) -> list[tuple[Tensor, Tensor, Tensor]]:
        """Per path joint: ``(R (..., 3, 3), p (..., 3), offset (...))`` of its changed origin and zero
        offset, for parameters ``theta (..., P)`` (one vector, or one per row)."""
        out = []
        theta = theta.unflatten(-1, (len(self.joints), PARAMS_PER_JOINT))
        for k, j in enumerate(self.joints):
            T = torch.as_tensor(j.origin, dtype=theta.dtype)
            basis = torch.as_tensor(j.basis, dtype=theta.dtype)
            v = theta[..., k, :]
            if j.type == "prismatic":
                t = v[..., 0, None] * basis[0] + v[..., 1, None] * basis[1]
                offset, omega = v[..., 2], v[..., 3:]
            elif j.type == "fixed":
                t, omega, offset = v[..., :3], v[..., 3:], torch.zeros_like(v[..., 0])
            else:
                t = v[..., :3]
                omega = v[..., 3, None] * basis[0] + v[..., 4, None] * basis[1]
                offset = v[..., 5]
            out.append((T[:3, :3] @ exp_so3(omega), T[:3, 3] + t, offset))
        return out

    def end_effector(self, theta: Tensor, q: Tensor) -> tuple[Tensor, Tensor]:
        """``(R (N, 3, 3), p (N, 3) metres)`` of the end-effector link at joints ``q (N, dof)`` for
        parameters ``theta (P,)``."""
        return self.walk(self.fold(self.origins(theta)), q)

    def fold(self, origins: list[tuple[Tensor, Tensor, Tensor]]) -> tuple[FoldedChain, Tensor]:
        """The walk's constants of the path's origins (each shared or one per row, as :meth:`origins`
        gives them), differentiably: every fixed joint's origin composed into the next movable joint's
        (or, after the last, into the tail), each revolute joint's folded into Rodrigues' formula
        (:func:`~dcmik_cli.geometry.walk.folded_chain`); and the movable joints' zero offsets ``(..., dof)``."""
        dtype = origins[0][0].dtype
        R: Tensor | None = None
        p: Tensor | None = None
        rotations, translations, offsets, axes, prismatic = [], [], [], [], []
        for j, (Ro, po, offset) in zip(self.joints, origins, strict=True):
            if R is None or p is None:
                R, p = Ro, po
            else:  # [R | p] · [Ro | po]
                R, p = R @ Ro, p + (R @ po[..., None])[..., 0]
            if j.movable:
                rotations.append(R)
                translations.append(p)
                offsets.append(offset)
                axes.append(j.axis)
                prismatic.append(j.type == "prismatic")
                R = p = None
        if R is None or p is None:  # a movable last joint: no tail
            R, p = torch.eye(3, dtype=dtype), torch.zeros(3, dtype=dtype)
        chain = folded_chain(
            torch.stack(torch.broadcast_tensors(*rotations), -3),
            torch.stack(torch.broadcast_tensors(*translations), -2),
            torch.as_tensor(np.array(axes), dtype=dtype),
            prismatic,
            R,
            p,
        )
        return chain, torch.stack(torch.broadcast_tensors(*offsets), -1)

    def walk(
        self, folded: tuple[FoldedChain, Tensor], q: Tensor, movable_frames: bool = False
    ) -> tuple[Tensor, Tensor]:
        """The end effector of :meth:`end_effector` from :meth:`fold`'s constants and offsets, the walk of
        :func:`~dcmik_cli.geometry.walk.walk_chain` (:class:`~dcmik_cli.geometry.arms.urdf.UrdfArm`'s) at
        ``q`` plus the offsets; with ``movable_frames`` instead the frames after every movable joint,
        ``(N, dof, 3, 3)``, ``(N, dof, 3)`` (the gravity torque's, :mod:`dcmik_cli.geometry.joint_terms`)."""
        chain, offsets = folded
        rotations, positions = walk_chain(chain, q + offsets, keep=movable_frames)
        if movable_frames:
            return torch.stack(rotations[:-1], -3), torch.stack(positions[:-1], -2)
        return rotations[-1], positions[-1]

    def flat_origins(self, theta: Tensor) -> Tensor:
        """:meth:`origins` as one vector ``(13 · joints,)``: per joint ``R`` (9), ``p`` (3), offset (1)."""
        return torch.cat([torch.cat([R.reshape(9), p, o[None]]) for R, p, o in self.origins(theta)])

    def unflat_origins(self, flat: Tensor) -> list[tuple[Tensor, Tensor, Tensor]]:
        """The inverse of :meth:`flat_origins` for ``flat (..., 13 · joints)``."""
        parts = flat.unflatten(-1, (len(self.joints), 13))
        return [
            (parts[..., k, :9].unflatten(-1, (3, 3)), parts[..., k, 9:12], parts[..., k, 12])
            for k in range(len(self.joints))
        ]


def _path_joints(robot: Any, base: str, ee: str) -> list[Any]:
    joint_by_child = {j.child: j for j in robot.joints}
    path, cur = [], ee
    while cur != base:
        path.append(joint_by_child[cur])
        cur = joint_by_child[cur].parent
    return path[::-1]


def read_calibration_chain(
    path: Path | str, ee_link: str | None, base_link: str | None, source: str
) -> CalibrationChain:
    """:func:`calibration_chain` of the URDF file ``path`` (named ``source`` to the user); a file that cannot
    be read is bad input."""
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DcmikError(f"cannot read URDF {source}: {exc}") from None
    return calibration_chain(text, ee_link, base_link, source)


def calibration_chain(text: str, ee_link: str | None, base_link: str | None, source: str) -> CalibrationChain:
    """The calibration parameters of a URDF's path (checked as every dcmik URDF is)."""
    from dcmik_cli.geometry.arms.urdf import urdf_arm_from_text
    from dcmik_cli.geometry.arms.urdf_reader import read_urdf

    arm = urdf_arm_from_text(text, ee_link=ee_link, base_link=base_link, source=source)
    robot = read_urdf(text, source)
    joints = []
    for j in _path_joints(robot, arm.base_link, arm.ee_link):
        origin = j.origin  # (4, 4), the identity where the URDF gives none
        if j.type == "fixed":
            axis, basis = np.zeros(3), np.eye(3)
        else:
            raw = j.axis  # (1, 0, 0) where the URDF gives none
            axis = raw if j.type == "prismatic" else raw / np.linalg.norm(raw)
            basis = _perpendicular_basis(raw)
        joints.append(PathJoint(j.name, j.type, origin, axis, basis))
    return CalibrationChain(
        joints=tuple(joints),
        joint_names=arm.joint_names,
        base_link=str(arm.base_link),
        ee_link=str(arm.ee_link),
        scale=arm.scale,
        urdf=text,
    )


# --- measurements --------------------------------------------------------------------------------
@dataclass(frozen=True)
class MeasuredPoses:
    """Measured rows in the chain's joint order: ``q (N, dof)``, ``R (N, 3, 3)``, ``p (N, 3)`` metres."""

    q: np.ndarray
    R: np.ndarray
    p: np.ndarray

    def __len__(self) -> int:
        return len(self.q)

    def take(self, rows: np.ndarray) -> MeasuredPoses:
        return MeasuredPoses(self.q[rows], self.R[rows], self.p[rows])


def read_measured_poses(path: Any, chain: CalibrationChain) -> MeasuredPoses:
    """A measurement file (docs/design.md §2.5) whose joint columns are exactly the chain's movable joints."""
    from dcmik_cli.data.measurements import read_measurements
    from dcmik_cli.geometry.kinematics import pose_to_rotation

    m = read_measurements(path, arm_length=1.0)  # poses in metres: the 9-vector with scale 1
    names = list(m.arm.joint_names)
    why = name_mismatch(
        list(chain.joint_names), names, "has no column for joint {}", "has column {}, not a movable joint of the path"
    )
    if why:
        raise DcmikError(
            f"{ref('measurements')} {path} {why} (the path {chain.base_link} -> {chain.ee_link} moves "
            f"{', '.join(chain.joint_names)})"
        )
    order = [names.index(n) for n in chain.joint_names]
    pose = torch.from_numpy(m.pose)
    return MeasuredPoses(m.q[:, order], pose_to_rotation(pose).numpy(), m.pose[:, :3].copy())


def min_rows(chain: CalibrationChain, holdout: float) -> int:
    """The fewest measured rows for a fit: six equations per row, twice as many as parameters, and
    :data:`MIN_HOLDOUT_ROWS` held out."""
    fit = math.ceil(2 * chain.n_params / 6)
    return max(fit + MIN_HOLDOUT_ROWS, math.ceil(fit / (1.0 - holdout)), math.ceil(MIN_HOLDOUT_ROWS / holdout))


def split_rows(n: int, holdout: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``(fit, held out)`` row indices: a seeded permutation, ``round(holdout · n)`` held out (at least 1)."""
    order = np.random.default_rng(seed).permutation(n)
    k = max(1, round(holdout * n))
    return np.sort(order[k:]), np.sort(order[:k])


# --- the fit -------------------------------------------------------------------------------------
def rotation_residual(R_model: Tensor, R_meas: Tensor) -> Tensor:
    """``(N, 3)``: the vector of the skew part of ``R_measᵀ·R_model`` (``sin θ`` times the axis)."""
    return skew_vector(R_meas.transpose(-1, -2) @ R_model)


def pose_errors_metres(
    chain: CalibrationChain, theta: np.ndarray, data: MeasuredPoses
) -> tuple[np.ndarray, np.ndarray]:
    """``(position error (N,) m, rotation error (N,) rad, geodesic)`` of the chain at ``theta`` on ``data``."""
    with torch.no_grad():
        R, p = chain.end_effector(torch.from_numpy(theta), torch.from_numpy(data.q))
    pos = np.linalg.norm(p.numpy() - data.p, axis=1)
    M = np.swapaxes(data.R, 1, 2) @ R.numpy()
    rot = geodesic_angle(np.linalg.norm(M - np.eye(3), axis=(1, 2)))
    return pos, rot


def error_summary(pos: np.ndarray, rot: np.ndarray) -> dict[str, float]:
    """Median and p95 of position (mm) and rotation (rad) errors."""
    return {
        "pos_median_mm": float(np.median(pos) * 1e3),
        "pos_p95_mm": float(np.percentile(pos, 95) * 1e3),
        "rot_median_rad": float(np.median(rot)),
        "rot_p95_rad": float(np.percentile(rot, 95)),
    }


# --- writing the URDF ----------------------------------------------------------------------------
def calibrated_origins(chain: CalibrationChain, theta: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``{joint: (xyz, rpy)}`` of every path joint whose origin the parameters change (offsets folded in)."""
    out = {}
    with torch.no_grad():
        origins = chain.origins(torch.from_numpy(theta))
    blocks = theta.reshape(len(chain.joints), PARAMS_PER_JOINT)
    for j, (R, p, offset), block in zip(chain.joints, origins, blocks, strict=True):
        if np.abs(block).max() < UNCHANGED:  # rounding, not a change: the text stays as written
            continue
        R, p, off = R.numpy(), p.numpy(), float(offset)
        if j.type == "prismatic":
            p = p + off * (R @ j.axis)
        elif j.movable:
            R = R @ axis_angle_rotation(torch.from_numpy(j.axis), torch.tensor(off, dtype=torch.float64)).numpy()
        out[j.name] = (p, matrix_to_rpy(R))
    return out


def _masked(text: str) -> str:
    """``text`` with every XML comment blanked (same length), so the tag search skips commented-out XML."""
    return re.sub(r"<!--.*?-->", lambda m: " " * len(m.group(0)), text, flags=re.S)


def _numbers(values: np.ndarray) -> str:
    return " ".join(repr(float(v)) for v in values)


def _set_attribute(tag: str, name: str, value: str) -> str:
    pattern = re.compile(rf"(\s{name}\s*=\s*)([\"'])(.*?)\2", re.S)
    if pattern.search(tag):
        return pattern.sub(lambda m: f"{m.group(1)}{m.group(2)}{value}{m.group(2)}", tag, count=1)
    end = len(tag) - (2 if tag.endswith("/>") else 1)
    return f'{tag[:end].rstrip()} {name}="{value}"{tag[end:]}'


def rewrite_origins(text: str, origins: dict[str, tuple[np.ndarray, np.ndarray]]) -> str:
    """The URDF ``text`` with the ``xyz`` and ``rpy`` of the named joints' ``<origin>`` replaced (added
    where missing); every other character stays as it was."""
    masked = _masked(text)
    edits: list[tuple[int, int, str]] = []
    for name, (xyz, rpy) in origins.items():
        opening = re.compile(rf"<joint\b[^>]*?\sname\s*=\s*([\"']){re.escape(name)}\1[^>]*>", re.S)
        found = list(opening.finditer(masked))
        if len(found) != 1:
            raise DcmikError(f"cannot rewrite joint {name!r}: found {len(found)} <joint name={name!r}> elements")
        start = found[0].end()
        close = masked.find("</joint>", start)
        if close < 0:
            raise DcmikError(f"cannot rewrite joint {name!r}: no </joint> after it")
        origin = re.compile(r"<origin\b[^>]*?/?>", re.S).search(masked, start, close)
        if origin is None:
            edits.append((start, start, f'<origin xyz="{_numbers(xyz)}" rpy="{_numbers(rpy)}"/>'))
        else:
            tag = text[origin.start() : origin.end()]
            tag = _set_attribute(_set_attribute(tag, "xyz", _numbers(xyz)), "rpy", _numbers(rpy))
            edits.append((origin.start(), origin.end(), tag))
    for a, b, new in sorted(edits, reverse=True):
        text = text[:a] + new + text[b:]
    return text


def calibrated_urdf(chain: CalibrationChain, theta: np.ndarray) -> str:
    """The calibrated URDF text of the geometric parameters ``theta (P,)``, checked: parsed again by
    dcmik, it reproduces the fitted chain."""
    from dcmik_cli.geometry.arms.urdf import urdf_arm_from_text

    theta = np.where(np.abs(theta) < UNCHANGED, 0.0, theta)
    text = rewrite_origins(chain.urdf, calibrated_origins(chain, theta))
    arm = urdf_arm_from_text(text, ee_link=chain.ee_link, base_link=chain.base_link, source="the calibrated URDF")
    lo, hi = arm.limits()
    q = torch.from_numpy(lo + np.random.default_rng(0).random((64, arm.dof)) * (hi - lo))
    with torch.no_grad():
        R_want, p_want = chain.end_effector(torch.from_numpy(theta), q)
        R_got, p_got = arm.end_effector(q)
    off = max(float((p_got * arm.scale - p_want).abs().max()), float((R_got - R_want).abs().max()))
    if not off <= WRITE_CHECK_TOL:
        raise DcmikError(
            f"the calibrated URDF does not reproduce the fit (off by {off:.3g}); the input is not rewritable"
        )
    return text


# --- what a measurement file must look like before a fit ------------------------------------------
LIMIT_SLACK = 0.05  # radians (metres for prismatic joints) beyond a URDF limit still taken as measured
REACH_SLACK = 1.25  # a measured point this many times the arm's reach from the base is not in metres
MAX_FIT_ROWS = 20_000  # rows fitted at most (a seeded sample beyond): the Jacobian's memory is bounded


def read_measured_files(paths: list[Any], chain: CalibrationChain) -> MeasuredPoses:
    """Several measurement files (a planned set and the moves logged since) as one, in file order."""
    parts = [read_measured_poses(p, chain) for p in paths]
    return MeasuredPoses(*(np.concatenate([getattr(m, k) for m in parts]) for k in ("q", "R", "p")))


def check_measured(data: MeasuredPoses, chain: CalibrationChain, where: str) -> None:
    """Refuse measurements that cannot be of this arm in dcmik's units (one line each): a joint value
    outside the URDF's limits (degrees?), a point beyond the arm's reach (millimetres?), a joint or pose
    column that never changes (a joint the data cannot calibrate, a stuck tracker)."""
    from dcmik_cli.geometry.arms.urdf import urdf_arm_from_text

    arm = urdf_arm_from_text(chain.urdf, ee_link=chain.ee_link, base_link=chain.base_link)
    lo, hi = arm.limits()
    for j, name in enumerate(chain.joint_names):
        col = data.q[:, j]
        if col.min() < lo[j] - LIMIT_SLACK or col.max() > hi[j] + LIMIT_SLACK:
            bad = col.min() if col.min() < lo[j] - LIMIT_SLACK else col.max()
            raise DcmikError(
                f"{where}: joint {name} = {bad:g} lies outside the URDF's limits [{lo[j]:g}, {hi[j]:g}]; joint "
                "values are radians (metres for prismatic joints), not degrees"
            )
        if np.ptp(col) == 0.0:
            raise DcmikError(
                f"{where}: joint {name} never moves (always {col[0]:g}); its parameters cannot be calibrated"
            )
    reach = arm.scale  # the sum of the path's origin lengths: no point of the arm is farther from the base
    far = float(np.linalg.norm(data.p, axis=1).max())
    if far > REACH_SLACK * reach + 0.05:
        raise DcmikError(
            f"{where}: a measured position is {far:g} from the base, beyond the arm's reach ({reach:.4g} m); "
            "positions are metres, not millimetres"
        )
    for k, c in enumerate("xyz"):
        if np.ptp(data.p[:, k]) == 0.0:
            raise DcmikError(f"{where}: pose column {c} never changes; the tracker did not measure")
    if np.ptp(data.R.reshape(len(data), 9), axis=0).max() == 0.0:
        raise DcmikError(f"{where}: the measured orientation never changes; the tracker did not measure")


def relocate_meshes(text: str, source_dir: Path, out_dir: Path) -> str:
    """``text`` with every relative ``<mesh filename>`` rewritten to resolve from ``out_dir`` as it did
    from ``source_dir`` (a calibrated URDF written elsewhere still finds its meshes). A ``package://X``
    whose ``X`` lies beside the input (PyBullet resolves it so: the Panda's meshes) becomes that relative
    path too; other ``package://``, ``file://`` and absolute names stay."""
    import os

    src, dst = source_dir.resolve(), out_dir.resolve()
    if src == dst:
        return text
    masked = _masked(text)
    edits = []
    for m in re.finditer(r"<mesh\b[^>]*?\sfilename\s*=\s*([\"'])(.*?)\1", masked, re.S):
        name = text[m.start(2) : m.end(2)]
        if name.startswith("package://") and (src / name[len("package://") :]).is_file():
            name = name[len("package://") :]
        if "://" in name or os.path.isabs(name) or not name:
            continue
        target = src / name
        try:
            new = os.path.relpath(target, dst)
        except ValueError:  # another drive
            new = str(target)
        edits.append((m.start(2), m.end(2), new))
    for a, b, new in sorted(edits, reverse=True):
        text = text[:a] + new + text[b:]
    return text
