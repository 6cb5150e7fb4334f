"""Measurement files → datasets of a ``measured`` arm (``dcmik gen-data --measurements``).

A measurement file is CSV or Parquet, one row per measured configuration:

- ``x, y, z, qx, qy, qz, qw``: the measured end-effector pose in the base frame, metres and a unit
  quaternion (x, y, z, w order; normalised on the way in, but one whose norm is off by more than
  ``QUAT_TOL`` is bad input: it is a column mix-up or a broken tracker row, not a rotation);
- every other column is a joint value (radians, metres for prismatic joints), in file order, named
  by its header.

The arm (:class:`~dcmik_cli.geometry.arms.measured.MeasuredArm`) takes its limits from ``lower`` / ``upper``
(comma lists, one value per joint) or the data's per-joint min / max, and its length from
``arm_length`` or the largest measured distance from the base origin. Poses become the internal
9-vector ``[p / arm_length, z axis, x axis]`` through :mod:`dcmik_cli.geometry.units`.

Bad input — another extension, a missing pose column, duplicate headers, no joint column, fewer than
``MIN_ROWS`` rows, an empty or NaN cell, a zero or non-unit quaternion, limits that do not fit or
``lower`` above ``upper``, a joint column that never changes (a zero-width joint), a position farther than
``MAX_REACH_M`` from the base (millimetres), a given arm length far from the farthest point
(:func:`check_arm_length`) — is
one :class:`~dcmik_cli.errors.DcmikError` (fields of the limits and length are :class:`FieldError`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dcmik_cli.errors import DcmikError, FieldError, ref
from dcmik_cli.geometry.arms.measured import MeasuredArm, measured_arm
from dcmik_cli.geometry.units import QUAT_TOL, poses_from_metres
from dcmik_cli.limits import MAX_COORDINATE, MAX_LIMIT

POSE_COLUMNS = ("x", "y", "z", "qx", "qy", "qz", "qw")
SUFFIXES = (".csv", ".parquet")
MIN_ROWS = 2
MIN_ARM_LENGTH = 1e-6  # metres: positions are divided by the arm length
MAX_REACH_M = 20.0  # metres from the base: beyond any arm (the largest reach about 5 m), millimetres taken for metres
REACH_FACTOR = 100.0  # a given arm length is at most this many times the farthest measured point


@dataclass(frozen=True)
class Measurements:
    """A measurement file read: its arm, joints ``q (N, dof)`` and poses ``pose (N, 9)`` (arm lengths)."""

    arm: MeasuredArm
    q: np.ndarray
    pose: np.ndarray
    source: str

    def __len__(self) -> int:
        return len(self.q)


def parse_limits(text: str | None, dof: int, field: str) -> np.ndarray | None:
    """``"a,b,..."`` as ``dof`` finite floats, ``None`` for ``None``; a single value applies to every joint."""
    if text is None:
        return None
    try:
        values = np.array([float(s) for s in str(text).split(",")], dtype=np.float64)
    except ValueError:
        raise FieldError(field, f"must be comma-separated numbers, got {text!r}") from None
    if len(values) == 1:
        values = np.full(dof, values[0])
    if len(values) != dof:
        raise FieldError(field, f"has {len(values)} values, the measurements have {dof} joints")
    if not np.isfinite(values).all():
        raise FieldError(field, f"must be finite numbers, got {text!r}")
    if (np.abs(values) > MAX_LIMIT).any():
        raise FieldError(field, f"has a limit beyond ±{MAX_LIMIT:g}, got {text!r}")
    return values


def _check_magnitude(values: np.ndarray, names: list[str] | tuple[str, ...], bound: float, where: str) -> None:
    """Refuse a value beyond ``±bound`` (more than float64 squares and sums survive), naming its column."""
    big = np.abs(values) > bound
    if big.any():
        i, j = (int(v[0]) for v in np.nonzero(big))
        raise DcmikError(
            f"{where}: row {i} has {names[j]} = {values[i, j]:g}, beyond ±{bound:g} ({int(big.any(axis=1).sum())} rows)"
        )


def _read_rows(path: Any, what: str) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    """One measurement file's joint names and ``q``, ``xyz``, ``quat`` rows, each cell checked."""
    from dcmik_cli.data.targets import read_table, scalar_columns

    suffix = Path(path).suffix.lower()
    if suffix not in SUFFIXES:
        raise DcmikError(f"{what} {path}: unknown extension {suffix or '(none)'!r}; use .csv or .parquet")
    table = read_table(path, what)
    names = list(table.column_names)
    where = f"{what} {path}"
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise DcmikError(f"{where}: column {twice[0]!r} appears more than once; every header must be unique")
    missing = [c for c in POSE_COLUMNS if c not in names]
    if missing:
        raise DcmikError(
            f"{where} has no pose column{'s' if len(missing) > 1 else ''} {', '.join(missing)} "
            f"(needs {', '.join(POSE_COLUMNS)} in metres and a quaternion, x, y, z, w)"
        )
    joints = [n for n in names if n not in POSE_COLUMNS]
    if not joints:
        raise DcmikError(f"{where} has no joint columns (every column other than {', '.join(POSE_COLUMNS)})")
    if table.num_rows < 1:
        raise DcmikError(f"{where} has no rows")
    q = scalar_columns(table, joints, path, what)
    xyz = scalar_columns(table, POSE_COLUMNS[:3], path, what)
    quat = scalar_columns(table, POSE_COLUMNS[3:], path, what)
    _check_magnitude(q, joints, MAX_LIMIT, where)  # 1e308 or a uint64 of 2**63: not a joint value
    _check_magnitude(xyz, POSE_COLUMNS[:3], MAX_COORDINATE, where)
    with np.errstate(over="ignore"):  # (1e308, ...) has an infinite norm, refused below as not 1
        norm = np.linalg.norm(quat, axis=1)
    bad = np.abs(norm - 1.0) > QUAT_TOL
    if bad.any():
        i = int(np.argmax(bad))
        raise DcmikError(
            f"{where}: row {i} has a quaternion of norm {norm[i]:.4g} ({int(bad.sum())} rows); "
            f"qx, qy, qz, qw must be a unit quaternion (to {QUAT_TOL:g})"
        )
    return joints, q, xyz, quat


def _read_files(paths: list[Any], what: str) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    """Several measurement files as one, in file order; every file's joints those of the first (by
    name, any column order)."""
    parts = [_read_rows(p, what) for p in paths]
    joints = parts[0][0]
    for path, (names, *_rest) in zip(paths[1:], parts[1:], strict=True):
        if sorted(names) != sorted(joints):
            raise DcmikError(
                f"{what} {path} has joint columns {', '.join(names)}; {paths[0]} has {', '.join(joints)} "
                "(the files of one arm need the same joints)"
            )
    q = np.concatenate([part[1][:, [part[0].index(n) for n in joints]] for part in parts])
    xyz = np.concatenate([part[2] for part in parts])
    quat = np.concatenate([part[3] for part in parts])
    return joints, q, xyz, quat


def read_measurements(
    path: str | os.PathLike[str] | list[Any],
    lower: str | None = None,
    upper: str | None = None,
    arm_length: float | None = None,
    label: str | None = None,
    what: str = ref("measurements"),
) -> Measurements:
    """Read a measurement file (see the module docstring), or several as one (a list: a planned set and
    the moves logged since, rows in file order, joints matched by name); ``label`` names the arm
    (default: the first file's stem)."""
    paths = list(path) if isinstance(path, (list, tuple)) else [path]
    if not paths:
        raise DcmikError(f"{what}: no measurement file given")
    joints, q, xyz, quat = _read_files(paths, what)
    where = f"{what} {', '.join(str(p) for p in paths)}"
    if len(q) < MIN_ROWS:
        raise DcmikError(f"{where} has {len(q)} row; a measured arm needs at least {MIN_ROWS}")
    lo = parse_limits(lower, len(joints), "lower")
    hi = parse_limits(upper, len(joints), "upper")
    if lo is not None and hi is not None and (lo > hi).any():
        j = int(np.argmax(lo > hi))
        raise FieldError("lower", f"{lo[j]:g} is above {ref('upper')} {hi[j]:g} for joint {joints[j]}")
    still = q.min(axis=0) == q.max(axis=0)  # lower = upper, a zero-width joint: nothing to learn of it
    if still.any():
        j, n = int(np.argmax(still)), int(still.sum())
        others = f" ({n} such columns)" if n > 1 else ""
        raise DcmikError(
            f"{where}: column {joints[j]} is {q[0, j]:g} in every row{others}; a joint "
            f"that never moves cannot be learned: drop the column, or measure the arm with it moving"
        )
    lo = q.min(axis=0) if lo is None else lo
    hi = q.max(axis=0) if hi is None else hi
    outside = (q < lo - 1e-12) | (q > hi + 1e-12)
    if outside.any():
        i, j = (int(v[0]) for v in np.nonzero(outside))
        raise DcmikError(f"{where}: row {i} has {joints[j]} = {q[i, j]:g}, outside the limits [{lo[j]:g}, {hi[j]:g}]")
    farthest = float(np.linalg.norm(xyz, axis=1).max())
    if farthest > MAX_REACH_M:
        raise DcmikError(
            f"{where}: a measured position lies {farthest:.4g} m from the base, beyond any arm's "
            f"{MAX_REACH_M:g} m: x, y, z must be metres (millimetres? divide them by 1000)"
        )
    if arm_length is None:
        arm_length = farthest
        if arm_length <= 0:
            raise DcmikError(f"{where}: every measured position is the base origin; give {ref('arm_length')}")
    elif not (np.isfinite(arm_length) and arm_length > 0):
        raise FieldError("arm_length", f"must be positive, got {arm_length}")
    elif not MIN_ARM_LENGTH <= arm_length <= MAX_COORDINATE:  # positions are divided by it
        raise FieldError("arm_length", f"must lie in [{MIN_ARM_LENGTH:g}, {MAX_COORDINATE:g}] metres, got {arm_length}")
    arm = measured_arm(joints, lo, hi, float(arm_length), label=label or Path(paths[0]).stem)
    pose, _ = poses_from_metres(arm, xyz, quat, where)
    return Measurements(arm=arm, q=q, pose=pose, source=", ".join(str(p) for p in paths))


def check_arm_length(m: Measurements, arm_length: float | None) -> None:
    """``gen-data --arm-length L``: a scale near the arm's reach, so its farthest measured point lies between
    ``L / REACH_FACTOR`` and ``2 L``. A length in the wrong unit (0.01 for points 0.98 m out, or millimetres)
    puts every pose many arm lengths out, or a thousandth of one, which no model of the 9-vectors learns."""
    if arm_length is None:
        return
    farthest = float(np.linalg.norm(m.pose[:, :3], axis=1).max()) * m.arm.scale
    if not arm_length / REACH_FACTOR <= farthest <= 2 * arm_length:
        raise FieldError(
            "arm_length",
            f"is {arm_length:g} m, but the farthest measured point of {m.source} is {farthest:.4g} m from the "
            f"base; give a length near the arm's reach, in metres (the default: that farthest point)",
        )


def write_measured_dataset(m: Measurements, out: str | os.PathLike[str]) -> int:
    """Write the measurements as a dcmik dataset (docs/design.md §2.1) of their measured arm; rows written."""
    from dcmik_cli.data.datasets import dataset_meta, write_parquet

    generator: dict[str, Any] = {"sampler": "measurements", "source": m.source, "pose_source": "measured"}
    return write_parquet(out, [{"q": m.q, "pose": m.pose}], dataset_meta(m.arm, generator))


SCALE_RTOL = 1e-9  # arm lengths of a model and its measured twin agree to this (`dcmik info` prints them in full)


def check_init_arm(init_arm: Any, arm: Any, init_path: str | os.PathLike[str] | None) -> None:
    """``train --init-from`` onto a measured dataset: the model (a nominal URDF's, say) must
    have the same joints, by name and order, and the same arm length, because its outputs are 9-vectors
    in that length; anything else is a :class:`DcmikError` naming the fix. Other arms: no check here."""
    if getattr(arm, "kind", None) != "measured":
        return
    if tuple(init_arm.joint_names) != tuple(arm.joint_names):
        raise DcmikError(
            f"{ref('init_from')} {init_path} has joints {', '.join(init_arm.joint_names)}; the measured arm has "
            f"{', '.join(arm.joint_names)} (same names in the same order needed)"
        )
    if abs(init_arm.scale / arm.scale - 1.0) > SCALE_RTOL:
        raise DcmikError(
            f"{ref('init_from')} {init_path} has arm length {init_arm.scale!r} m, the measured arm {arm.scale!r} m; "
            f"write the measured dataset with gen-data {ref('arm_length')} {init_arm.scale!r}"
        )


# --- the move log (``dcmik solve --measurements-out``) -----------------------------------------
class MoveLog:
    """A pose source (a plant) that records every joint row it is asked for and the pose it measured:
    on a real arm every plant query is a move, and every move a measurement for the next calibration
    (:func:`append_measurements`). ``queries`` and the plant's other attributes are the plant's."""

    def __init__(self, source: Any) -> None:
        self.source = source
        self.q: list[np.ndarray] = []
        self.pose: list[np.ndarray] = []

    def __call__(self, q: Any) -> Any:
        pose = self.source(q)
        self.q.append(q.detach().cpu().numpy().astype(np.float64, copy=True))
        self.pose.append(pose.detach().cpu().numpy().astype(np.float64, copy=True))
        return pose

    def poses(self, q: np.ndarray) -> np.ndarray:
        pose = self.source.poses(q)
        self.q.append(np.array(q, dtype=np.float64).reshape(len(pose), -1))
        self.pose.append(np.array(pose, dtype=np.float64))
        return pose

    def rows(self, dof: int) -> tuple[np.ndarray, np.ndarray]:
        """``(q (M, dof), pose (M, 9))``: every move so far, in order."""
        if not self.q:
            return np.zeros((0, dof)), np.zeros((0, 9))
        return np.concatenate(self.q), np.concatenate(self.pose)

    def __getattr__(self, name: str) -> Any:  # queries, spec, close, ... of the plant
        return getattr(self.source, name)


def check_move_log(path: str | os.PathLike[str], joint_names: tuple[str, ...], flag: str) -> None:
    """Refuse, before any work, a move log that :func:`append_measurements` could not append to: not
    ``.csv``, or an existing file whose header is not ``joint_names`` then ``x, y, z, qx, qy, qz, qw``."""
    from dcmik_cli.io import check_output

    target = check_output(path, flag)
    if target.suffix.lower() != ".csv":
        raise DcmikError(f"{flag} {path}: a move log is a .csv measurement file")
    if not target.exists() or target.stat().st_size == 0:
        return
    with open(target, encoding="utf-8", errors="replace") as f:
        header = f.readline().strip()
    want = ",".join(f'"{c}"' for c in (*joint_names, *POSE_COLUMNS))
    if header.replace('"', "") != want.replace('"', ""):
        raise DcmikError(
            f"{flag} {path} exists with other columns ({header[:80]!r}); a move log of this arm has "
            f"{', '.join(joint_names)}, {', '.join(POSE_COLUMNS)}: give a new file"
        )


def append_measurements(
    path: str | os.PathLike[str], joint_names: tuple[str, ...], q: np.ndarray, xyz: np.ndarray, quat: np.ndarray
) -> int:
    """Append rows (joints ``q (M, dof)``, measured ``xyz (M, 3)`` metres and ``quat (M, 4)`` x, y, z, w)
    to the measurement file ``path`` (CSV, the format :func:`read_measurements` reads), atomically: the
    rows already there are kept, the file is replaced whole. Returns the rows appended."""
    import pyarrow as pa
    import pyarrow.csv as pacsv

    from dcmik_cli.io import atomic_path

    cols = {name: q[:, j] for j, name in enumerate(joint_names)}
    cols.update({c: v for c, v in zip(POSE_COLUMNS, np.concatenate([xyz, quat], 1).T, strict=True)})
    old = Path(path).read_bytes() if Path(path).is_file() and Path(path).stat().st_size else b""
    with atomic_path(path, ref("measurements_out")) as tmp:
        with open(tmp, "wb") as f:
            f.write(old)
        sink = pa.BufferOutputStream()
        pacsv.write_csv(pa.table(cols), sink, pacsv.WriteOptions(include_header=not old))
        with open(tmp, "ab") as f:
            f.write(sink.getvalue().to_pybytes())
    return len(q)
