"""A roboticist's units around the internal pose: metres, quaternions, roll/pitch/yaw.

The solver core and every dataset speak the internal 9-vector of docs/design.md §1.3,
``[p / scale (3), z axis (3), x axis (3)]``: the end-effector position divided by ``arm.scale`` (the arm
length in metres for URDF arms; 1 for the analytic chains, whose unit *is* the arm length) and the
first and third columns of the rotation base → end effector. This module converts between that
vector and what people write:

- positions in **metres** for URDF arms (arm lengths for chains: ``scale = 1``),
- quaternions in **x, y, z, w** order (the ROS / scipy convention), normalised on the way in,
- roll, pitch, yaw in radians with the URDF / ROS convention ``R = Rz(yaw) · Ry(pitch) · Rx(roll)``.

Everything is pure and batched numpy (no Python loop over rows); torch tensors on the CPU are
accepted wherever an array is. Rotations are ``(N, 3, 3)`` and act on column vectors (the columns are
the end-effector axes in the base frame). Bad input — a zero or non-finite quaternion, a 9-vector
whose axes are not unit length and orthogonal — raises :class:`~dcmik_cli.errors.DcmikError` naming the
first bad row (rows counted from 0), never a silent wrong answer.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from dcmik_cli.errors import DcmikError, ref
from dcmik_cli.limits import MAX_COORDINATE, MAX_LIMIT

FAST_ROWS = 64  # pose9_to_metres of up to this many rows takes fastkin's loop instead of numpy's passes
HALF_TURN_W = 1e-6  # below this |w| a quaternion's sign is chosen by its largest component
AXIS_TOL = 1e-6  # |z| - 1, |x| - 1 and z·x of a 9-wide pose must be within this
POSITION_NAMES = ("x", "y", "z")
POSE9_NAMES = ("x", "y", "z", "z axis x", "z axis y", "z axis z", "x axis x", "x axis y", "x axis z")
POSE_FLAG = ref("pose")  # the targets a user types: the --pose flag on the command line
POSE_HELP = "X,Y,Z[,QX,QY,QZ,QW]: metres (arm lengths for chains) and a quaternion in x, y, z, w order"
# the success tolerance of a position when none is given: 1 mm (1e-3 arm lengths of a chain, whose unit is its length)
DEFAULT_POS_TOL_M = 1e-3
QUAT_TOL = 1e-3  # |‖quaternion‖ − 1| above this in a measured pose (a file's, a plant's) is bad input


def _rows(
    values: Any, width: int, what: str, names: tuple[str, ...] | None = None, bound: float | None = None
) -> np.ndarray:
    """``values`` as a float64 ``(N, width)`` array (one row may be given as ``(width,)``), all finite
    and, with ``bound``, within ``±bound`` (``names``: the columns, for the message)."""
    try:
        a = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise DcmikError(f"{what} must be numbers, got {type(values).__name__}") from None
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != width:
        raise DcmikError(f"{what} must have {width} values per row, got shape {tuple(np.shape(values))}")
    if len(a) == 0:
        raise DcmikError(f"{what} has no rows")
    bad = ~np.isfinite(a).all(axis=1)
    if bad.any():
        raise DcmikError(f"{what}: row {int(np.argmax(bad))} has NaN or infinite values ({int(bad.sum())} rows)")
    if bound is not None:
        big = np.abs(a) > bound
        if big.any():
            i, j = (int(v[0]) for v in np.nonzero(big))
            column = names[j] if names is not None else f"value {j + 1}"
            raise DcmikError(
                f"{what}: row {i} has {column} = {a[i, j]:g}, beyond ±{bound:g}, more than dcmik can compute "
                f"with ({int(big.any(axis=1).sum())} rows)"
            )
    return a


def joint_rows(q: Any, dof: int, what: str = "q") -> np.ndarray:
    """Joint values as a float64 ``(N, dof)`` array (one row may be given as ``(dof,)``): ``None``, NaN,
    infinite or absurd (beyond ±``MAX_LIMIT``) values, another width or rank are a :class:`DcmikError`
    naming ``what`` (an API argument or a file's column)."""
    try:
        a = np.asarray(q, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise DcmikError(f"{what} must be joint values (numbers), got {type(q).__name__}") from None
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != dof:
        raise DcmikError(f"{what} must be (N, {dof}) joint values (one row may be ({dof},)), got shape {a.shape}")
    if len(a) == 0:
        raise DcmikError(f"{what} has no rows")
    bad = ~np.isfinite(a).all(axis=1)
    if bad.any():
        raise DcmikError(
            f"{what}: row {int(np.argmax(bad))} has NaN, None or infinite joint values ({int(bad.sum())} rows)"
        )
    return _rows(a, dof, what, None, MAX_LIMIT)


# --- quaternions -------------------------------------------------------------------------------
def normalise_quaternions(quat: Any, what: str = "quaternions") -> np.ndarray:
    """Unit quaternions ``(N, 4)`` (x, y, z, w) from any non-zero finite ones; a zero one is bad input."""
    q = _rows(quat, 4, what)
    # scaled by the largest component first: the norm of (1e308, 1e308, 1e308, 1e308) overflows to inf
    # (and q / inf would be the zero quaternion, silently read as the identity)
    big = np.abs(q).max(axis=1, keepdims=True)
    unit = q / np.where(big > 0, big, 1.0)
    inner = np.linalg.norm(unit, axis=1)
    with np.errstate(over="ignore"):  # an infinite norm is fine here: only a tiny one is refused
        norm = big[:, 0] * inner
    # A quaternion this short has no direction to normalise to: it is a typo, not a rotation.
    bad = norm < 1e-9
    if bad.any():
        raise DcmikError(f"{what}: row {int(np.argmax(bad))} is a zero quaternion (x, y, z, w = 0, 0, 0, 0)")
    return unit / inner[:, None]


def quat_to_matrix(quat: Any, what: str = "quaternions") -> np.ndarray:
    """Rotation matrices ``(N, 3, 3)`` of quaternions ``(N, 4)`` in x, y, z, w order (normalised first)."""
    x, y, z, w = normalise_quaternions(quat, what).T
    R = np.empty((len(x), 3, 3))  # filled in place: a tenth of the cost of stacking rows (one pose per call)
    R[:, 0, 0], R[:, 0, 1], R[:, 0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)
    R[:, 1, 0], R[:, 1, 1], R[:, 1, 2] = 2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)
    R[:, 2, 0], R[:, 2, 1], R[:, 2, 2] = 2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)
    return R


def matrix_to_quat(R: Any) -> np.ndarray:
    """Unit quaternions ``(N, 4)`` (x, y, z, w) of rotation matrices ``(N, 3, 3)``: ``w > 0``, or for a
    half turn (``|w| <= 1e-6``) the largest component positive.

    Shepperd's method: of the four algebraically equal formulas the one with the largest square root
    is taken per row, so no row divides by a small number (a rotation by π has ``w = 0``).
    """
    R = np.asarray(R, dtype=np.float64)
    if R.ndim == 2:
        R = R[None]
    if R.ndim != 3 or R.shape[1:] != (3, 3):
        raise DcmikError(f"rotation matrices must have shape (N, 3, 3), got {R.shape}")
    r00, r01, r02 = R[:, 0, 0], R[:, 0, 1], R[:, 0, 2]
    r10, r11, r12 = R[:, 1, 0], R[:, 1, 1], R[:, 1, 2]
    r20, r21, r22 = R[:, 2, 0], R[:, 2, 1], R[:, 2, 2]
    t = np.stack([1 + r00 + r11 + r22, 1 + r00 - r11 - r22, 1 - r00 + r11 - r22, 1 - r00 - r11 + r22], axis=1)
    k = np.argmax(t, axis=1)
    s = 2.0 * np.sqrt(np.maximum(np.take_along_axis(t, k[:, None], axis=1)[:, 0], 1e-300))  # 4 × the big one
    cand = np.stack(
        [  # (x, y, z, w) of each case, all divided by s below
            np.stack([r21 - r12, r02 - r20, r10 - r01, s * s / 4], axis=1),
            np.stack([s * s / 4, r01 + r10, r02 + r20, r21 - r12], axis=1),
            np.stack([r01 + r10, s * s / 4, r12 + r21, r02 - r20], axis=1),
            np.stack([r02 + r20, r12 + r21, s * s / 4, r10 - r01], axis=1),
        ],
        axis=1,
    )  # (N, case, 4)
    q = np.take_along_axis(cand, k[:, None, None], axis=1)[:, 0] / s[:, None]
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    # q and -q are one rotation: report w > 0, and for half turns (w ~ 0, where rounding would pick the
    # sign) the largest component positive, so "pointing down" reads (1, 0, 0, 0), not (-1, 0, 0, 0)
    big = np.take_along_axis(q, np.argmax(np.abs(q), axis=1)[:, None], axis=1)
    sign = np.where(np.abs(q[:, 3:4]) > HALF_TURN_W, np.sign(q[:, 3:4]), np.sign(big))
    return q * sign


def rpy_to_matrix(rpy: Any, what: str = "roll, pitch, yaw") -> np.ndarray:
    """Rotations ``(N, 3, 3)`` of roll, pitch, yaw ``(N, 3)`` in radians: ``Rz(yaw) · Ry(pitch) · Rx(roll)``
    (the URDF ``rpy`` attribute and ROS's fixed-axis X-Y-Z convention)."""
    roll, pitch, yaw = _rows(rpy, 3, what, ("roll", "pitch", "yaw"), MAX_LIMIT).T
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    return np.stack(
        [
            np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], axis=-1),
            np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], axis=-1),
            np.stack([-sp, cp * sr, cp * cr], axis=-1),
        ],
        axis=-2,
    )


def matrix_to_rpy(R: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (radians) of one rotation ``R (3, 3)``, ``R = Rz(yaw)·Ry(pitch)·Rx(roll)`` (URDF's
    ``rpy``): :func:`rpy_to_matrix`'s inverse, a gimbal lock's yaw put into the roll."""
    pitch = math.atan2(-R[2, 0], math.hypot(R[0, 0], R[1, 0]))
    if math.hypot(R[0, 0], R[1, 0]) < 1e-12:  # gimbal lock: yaw and roll share an axis; put it in roll
        return np.array([math.atan2(-R[1, 2], R[1, 1]), pitch, 0.0])
    return np.array([math.atan2(R[2, 1], R[2, 2]), pitch, math.atan2(R[1, 0], R[0, 0])])


# --- the internal 9-vector ---------------------------------------------------------------------
def check_pose9(pose: Any, what: str = "targets") -> np.ndarray:
    """A 9-wide pose array ``(N, 9)`` checked to be one: finite, axes unit length and orthogonal to 1e-6.

    Returns it as float64. Metres written straight into the 9-vector still pass (only the position is
    scaled); a hand-made orientation that is not a rotation does not, so it cannot give a silent 0 %.
    """
    p = _rows(pose, 9, what, POSE9_NAMES, MAX_COORDINATE)
    z, x = p[:, 3:6], p[:, 6:9]
    dev = np.stack(
        [np.abs(np.linalg.norm(z, axis=1) - 1), np.abs(np.linalg.norm(x, axis=1) - 1), np.abs((z * x).sum(1))], axis=1
    )
    bad = (dev > AXIS_TOL).any(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise DcmikError(
            f"{what}: row {i} is not a pose: columns 4-6 (z axis) and 7-9 (x axis) must be unit length and "
            f"orthogonal to {AXIS_TOL:g} (|z| = {np.linalg.norm(z[i]):.6g}, |x| = {np.linalg.norm(x[i]):.6g}, "
            f"z·x = {(z[i] * x[i]).sum():.3g}; {int(bad.sum())} bad rows)"
        )
    return p


def rotation_to_axes(R: Any) -> np.ndarray:
    """The ``[z axis (3), x axis (3)]`` part of the 9-vector, ``(N, 6)``, of rotations ``(N, 3, 3)``."""
    R = np.asarray(R, dtype=np.float64)
    return np.concatenate([R[..., :, 2], R[..., :, 0]], axis=-1)


def axes_to_rotation(pose: Any) -> np.ndarray:
    """Rotations ``(N, 3, 3)`` from the axes of 9-vectors ``(N, 9)`` (or of ``(N, 6)`` axes).

    The axes are re-orthonormalised (z first, as :func:`dcmik_cli.geometry.kinematics.pose_to_rotation`), so the
    achieved pose of a float32 model or a rounded file still gives a proper rotation.
    """
    a = np.asarray(pose, dtype=np.float64)
    if a.ndim == 1:
        a = a[None]
    axes = a[:, -6:]
    with np.errstate(invalid="ignore", divide="ignore"):  # a degenerate row (no pose) gives NaN, not a warning
        z = axes[:, :3] / np.linalg.norm(axes[:, :3], axis=1, keepdims=True)
        x = axes[:, 3:] - (axes[:, 3:] * z).sum(1, keepdims=True) * z
        x = x / np.linalg.norm(x, axis=1, keepdims=True)
        y = np.cross(z, x)
    return np.stack([x, y, z], axis=-1)


def geodesic_angle(frobenius: Any) -> np.ndarray:
    """The angle (radians) between two rotations from ``‖R₁ − R₂‖_F`` (any shape): ``2 asin(‖·‖ / √8)``, which
    unlike acos of the trace is exact near 0 (as :func:`dcmik_cli.geometry.kinematics.pose_errors`); NaN stays NaN."""
    with np.errstate(invalid="ignore"):
        return 2.0 * np.arcsin(np.minimum(np.asarray(frobenius) / math.sqrt(8.0), 1.0))


def _scale(arm: Any) -> float:
    return float(getattr(arm, "scale", arm))


def pose9_from_rotation(arm: Any, xyz: Any, R: Any, what: str = "targets") -> np.ndarray:
    """9-vectors ``(N, 9)`` of positions ``(N, 3)`` (metres; arm lengths for chains) and rotations."""
    p = _rows(xyz, 3, what, POSITION_NAMES, MAX_COORDINATE)
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    if len(R) != len(p):
        raise DcmikError(f"{what}: {len(p)} positions but {len(R)} orientations")
    pose = np.concatenate([p / _scale(arm), rotation_to_axes(R)], axis=1)
    _rows(pose[:, :3], 3, f"{what} (in arm lengths)", POSITION_NAMES, MAX_COORDINATE)  # a tiny arm length
    return pose


def poses_from_metres(
    arm: Any, xyz: Any, quat: Any | None = None, what: str = "targets"
) -> tuple[np.ndarray, np.ndarray]:
    """``(pose9 (N, 9), position_only (N,) bool)`` of positions ``(N, 3)`` in metres (arm lengths for
    chains) and quaternions ``(N, 4)`` (x, y, z, w; normalised), or ``None`` for position-only targets.

    ``arm`` is an :class:`~dcmik_cli.geometry.arms.Arm` (its ``scale``) or the scale itself. Position-only rows
    carry the identity orientation, which the solver ignores for them.
    """
    p = _rows(xyz, 3, what, POSITION_NAMES, MAX_COORDINATE)
    if quat is None:
        R = np.broadcast_to(np.eye(3), (len(p), 3, 3))
        only = np.ones(len(p), dtype=bool)
    else:
        R = quat_to_matrix(quat, what)
        if len(R) == 1 and len(p) > 1:
            R = np.broadcast_to(R, (len(p), 3, 3))
        only = np.zeros(len(p), dtype=bool)
    return pose9_from_rotation(arm, p, R, what), only


def pose9_to_metres(arm: Any, pose: Any) -> tuple[np.ndarray, np.ndarray]:
    """``(xyz (N, 3) metres, quat (N, 4) x, y, z, w, sign as :func:`matrix_to_quat`)`` of 9-vectors ``(N, 9)``."""
    a = np.asarray(pose, dtype=np.float64)
    if a.ndim == 1:
        a = a[None]
    if a.ndim != 2 or a.shape[1] != 9:
        raise DcmikError(f"poses must have 9 values per row, got shape {a.shape}")
    if len(a) <= FAST_ROWS:  # one pose of a control loop: compiled where it can be, the same to rounding
        from dcmik_cli.kernels import fastkin

        out = fastkin.pose_to_xyzquat(a, _scale(arm), HALF_TURN_W)
        if out is not None:
            return out[:, :3], out[:, 3:]
    return a[:, :3] * _scale(arm), matrix_to_quat(axes_to_rotation(a))


# --- the command line --------------------------------------------------------------------------
def parse_pose(text: str, flag: str = POSE_FLAG) -> np.ndarray:
    """One ``--pose X,Y,Z[,QX,QY,QZ,QW]`` value: a float64 array of 3 or 7 finite numbers.

    A quaternion must not be zero (it is normalised later); anything else is one :class:`DcmikError`
    line naming the flag.
    """
    usage = f"give X,Y,Z or X,Y,Z,QX,QY,QZ,QW (metres, quaternion in x, y, z, w order), got {text!r}"
    items = [s.strip() for s in str(text).split(",")]
    try:
        values = np.array([float(s) for s in items], dtype=np.float64)
    except ValueError:
        raise DcmikError(f"{flag} must be comma-separated numbers: {usage}") from None
    if len(values) not in (3, 7):
        raise DcmikError(f"{flag} takes 3 or 7 numbers, not {len(values)}: {usage}")
    if not np.isfinite(values).all():
        raise DcmikError(f"{flag} has a NaN or infinite number: {usage}")
    if (np.abs(values[:3]) > MAX_COORDINATE).any():
        raise DcmikError(f"{flag} {text}: a position beyond ±{MAX_COORDINATE:g} is more than dcmik can compute with")
    if len(values) == 7 and math.hypot(*values[3:]) < 1e-9:  # hypot: no overflow warning at 1e308
        raise DcmikError(f"{flag} has a zero quaternion (0,0,0,0 is no rotation; the identity is 0,0,0,1): {usage}")
    return values


# --- errors in people's units --------------------------------------------------------------------
def length_text(arm: Any, value: float) -> str:
    """A position error given in arm lengths as people read it: millimetres for metre arms
    (``arm.unit == "m"``), arm lengths for the chains."""
    if getattr(arm, "unit", "m") == "m":
        return f"{1e3 * _scale(arm) * value:.3g} mm"
    return f"{value:.3g} arm lengths"


def pose_error_text(arm: Any, record: Any, prefix: str = "val_") -> str | None:
    """``"pos 1.2 mm median, 3.4 mm p95; rot 0.5° median, 1.1° p95"`` of a record with the keys of
    :func:`dcmik_cli.learning.training.error_summary` (arm lengths, radians; ``prefix`` ``"forward_"`` for
    :func:`dcmik_cli.application.evaluation.forward_errors`), or ``None`` when it has none."""
    keys = tuple(prefix + k for k in ("pos_median", "pos_p95", "rot_median", "rot_p95"))
    if not all(isinstance(record.get(k), (int, float)) for k in keys):
        return None
    pm, pp, rm, rp = (float(record[k]) for k in keys)
    return (
        f"pos {length_text(arm, pm)} median, {length_text(arm, pp)} p95; "
        f"rot {math.degrees(rm):.3g}° median, {math.degrees(rp):.3g}° p95"
    )
