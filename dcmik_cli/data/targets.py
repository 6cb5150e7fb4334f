"""Target poses for ``dcmik solve`` from files and ``--pose`` flags, in the internal 9-vector.

:func:`read_targets` reads

- **Parquet with a 9-wide ``pose`` column** (a dataset, a solution file, a hand-made targets file): the
  internal vector of docs/design.md §1.3, position in arm lengths; checked with
  :func:`~dcmik_cli.geometry.units.check_pose9`.
- **CSV or Parquet with scalar columns ``x, y, z``** in metres for URDF arms (arm lengths for chains),
  and optionally ``qx, qy, qz, qw`` (a quaternion, x, y, z, w order, normalised) *or* ``roll, pitch,
  yaw`` (radians, ``Rz(yaw) · Ry(pitch) · Rx(roll)``). Without an orientation every row is a
  position-only target. Other columns are ignored; when ``x, y, z`` are there a ``pose`` column is not
  read, so a solution CSV (achieved ``x..qw`` beside ``target_x..``) gives its achieved poses, like the
  Parquet's ``pose`` column.

Bad input is one :class:`~dcmik_cli.errors.DcmikError`: another extension, a missing or partial set of
columns (``qx, qy`` without ``qz, qw``; both a quaternion and roll/pitch/yaw), non-numeric or missing
values, NaN, a zero quaternion, no rows, or a Parquet whose ``dcmik`` metadata names another arm (kind,
dof, joint names, base and end-effector link differ from the arm being solved).
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dcmik_cli.errors import DcmikError, ref
from dcmik_cli.geometry.arms import Arm
from dcmik_cli.geometry.units import (
    POSE_FLAG,
    check_pose9,
    matrix_to_quat,
    normalise_quaternions,
    parse_pose,
    pose9_from_rotation,
    poses_from_metres,
    rpy_to_matrix,
)

TARGETS = ref("targets")  # the targets file (solve's --targets)

TARGET_SUFFIXES = (".parquet", ".csv")
POSITION = ("x", "y", "z")
QUATERNION = ("qx", "qy", "qz", "qw")
RPY = ("roll", "pitch", "yaw")


@dataclass(frozen=True)
class Targets:
    """Targets in the solver's units: ``pose (N, 9)`` internal 9-vectors, ``position_only (N,)`` bool
    (rows whose orientation is to be ignored; they carry the identity) and where they came from.

    ``given``: the targets as the user wrote them, ``(xyz (N, 3) metres, quat (N, 4) x, y, z, w)``, the
    quaternion normalised but with its sign kept (``q`` and ``-q`` are one rotation, but a solution
    file that flips it no longer joins back to its input by value); ``None`` for 9-vector input."""

    pose: np.ndarray
    position_only: np.ndarray
    source: str
    given: tuple[np.ndarray, np.ndarray] | None = None

    def __len__(self) -> int:
        return len(self.pose)


def _given(xyz: np.ndarray, quat: np.ndarray | None, where: str) -> tuple[np.ndarray, np.ndarray]:
    """``given`` of :class:`Targets`: positions as they are, quaternions normalised (identity if none)."""
    if quat is None:
        quat = np.broadcast_to(np.array([0.0, 0.0, 0.0, 1.0]), (len(xyz), 4))
    q = normalise_quaternions(quat, where)
    return np.array(xyz, dtype=np.float64), np.array(np.broadcast_to(q, (len(xyz), 4)))


def arm_mismatch(arm: Arm, other: Mapping[str, Any]) -> str | None:
    """Why the ``ARM`` JSON object ``other`` describes a different arm than ``arm``, or ``None``.

    Compared: kind, dof, joint names and (URDF) base and end-effector link — a pose of another link or
    of another arm means something else, whatever its numbers. Limits are not compared: a dataset with
    a smaller ``--angle-scale`` is still the same arm.
    """
    mine = arm.to_json()
    for key in ("kind", "dof", "joint_names", "base_link", "ee_link"):
        a, b = mine.get(key), other.get(key)
        if key in ("base_link", "ee_link") and (a is None or b is None):
            continue
        if (list(a) if isinstance(a, (list, tuple)) else a) != (list(b) if isinstance(b, (list, tuple)) else b):
            return f"{key} {b!r} instead of {a!r}"
    return None


def check_same_arm(arm: Arm, meta: Mapping[str, Any] | None, path: str | os.PathLike[str], what: str) -> None:
    """Refuse a file whose ``dcmik`` metadata names another arm than ``arm``."""
    if not meta or not isinstance(meta.get("arm"), dict):
        return
    why = arm_mismatch(arm, meta["arm"])
    if why is not None:
        raise DcmikError(f"{what} {path} belongs to another arm than {arm.name} ({why})")


def _suffix(path: str | os.PathLike[str], allowed: Iterable[str], what: str) -> str:
    suffix = Path(path).suffix.lower()
    allowed = tuple(allowed)
    if suffix not in allowed:
        raise DcmikError(f"{what} {path}: unknown extension {suffix or '(none)'!r}; use one of {', '.join(allowed)}")
    return suffix


def read_table(path: str | os.PathLike[str], what: str = TARGETS) -> Any:
    """A CSV or Parquet file as a ``pyarrow.Table``; unreadable, missing or empty files are bad input."""
    import pyarrow as pa
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    suffix = _suffix(path, (*TARGET_SUFFIXES, ".json"), what)
    p = Path(path)
    if not p.is_file():
        raise DcmikError(f"{what} file not found: {path}")
    try:
        if suffix == ".csv":
            table = pacsv.read_csv(p)
        elif suffix == ".json":
            table = pa.Table.from_pylist(_json_rows(p, what))
        else:
            table = pq.read_table(p)
    except DcmikError:
        raise
    except (pa.ArrowException, OSError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise DcmikError(f"{what} {path} is not a readable {suffix[1:]} file: {first[:200]}") from None
    if table.num_rows == 0:
        raise DcmikError(f"{what} {path} has no rows")
    return table


def _load_json(path: Path, what: str) -> Any:
    import json

    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DcmikError(f"{what} {path} is not a readable JSON file: {exc}".lstrip()) from None
    except RecursionError:  # a few kilobytes of [[[[...]]]]
        raise DcmikError(f"{what} {path} is not a readable JSON file: nested too deeply".lstrip()) from None


def _json_rows(path: Path, what: str) -> list[dict[str, Any]]:
    """The rows of a solution JSON file: a list of row objects (or, the older layout, the
    ``"solutions"`` list of ``{"dcmik": meta, "solutions": [rows]}``)."""
    doc = _load_json(path, what)
    rows = doc.get("solutions") if isinstance(doc, dict) else doc
    if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
        raise DcmikError(f"{what} {path}: expected a list of row objects (or {{'solutions': [...]}})")
    return rows


def json_meta(path: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The ``dcmik`` metadata of a solution JSON file, or ``None``: its ``NAME.meta.json`` beside it
    (:func:`dcmik_cli.solving.solutions.json_sidecar`), a metadata file itself, or the older layout's ``dcmik``
    object. A sidecar that is not readable JSON is bad input; one that is missing means no metadata."""
    p = Path(path)
    doc = _load_json(p, "")
    if isinstance(doc, dict):
        meta = doc.get("dcmik") if "dcmik" in doc else doc if "kind" in doc and "format" in doc else None
        return meta if isinstance(meta, dict) else None
    side = p.with_name(p.stem + ".meta.json")
    if not side.is_file():
        return None
    meta = _load_json(side, f"the metadata of {path},")
    return meta if isinstance(meta, dict) else None


def scalar_columns(table: Any, names: Iterable[str], path: str | os.PathLike[str], what: str) -> np.ndarray:
    """Numeric scalar columns of a table as float64 ``(N, len(names))``; missing values are bad input."""
    import pyarrow as pa

    out = []
    for name in names:
        col = table.column(name)
        if col.null_count:
            raise DcmikError(f"{what} {path}: column {name!r} has {col.null_count} empty values")
        if not (pa.types.is_integer(col.type) or pa.types.is_floating(col.type) or pa.types.is_decimal(col.type)):
            raise DcmikError(f"{what} {path}: column {name!r} is not numeric ({col.type})")
        out.append(col.to_numpy().astype(np.float64))
    values = np.stack(out, axis=1)
    bad = ~np.isfinite(values).all(axis=1)
    if bad.any():
        raise DcmikError(f"{what} {path}: row {int(np.argmax(bad))} has NaN or infinite values ({int(bad.sum())} rows)")
    return values


def _partial(cols: set[str], group: tuple[str, ...]) -> bool:
    present = [c for c in group if c in cols]
    return 0 < len(present) < len(group)


def read_targets(path: str | os.PathLike[str], arm: Arm, what: str = TARGETS) -> Targets:
    """Targets of ``arm`` from a CSV or Parquet file (see the module docstring for the layouts)."""
    from dcmik_cli.data.datasets import read_meta, read_vectors

    suffix = _suffix(path, TARGET_SUFFIXES, what)
    table = read_table(path, what)
    if suffix == ".parquet":
        check_same_arm(arm, read_meta(path, required=False), path, what)
    cols = set(table.column_names)
    where = f"{what} {path}"
    names = list(table.column_names)
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:  # pyarrow cannot pick one: a KeyError traceback (probed beyond)
        raise DcmikError(f"{where}: column {twice[0]!r} appears more than once; every header must be unique")
    if set(POSITION) <= cols:
        for group in (QUATERNION, RPY):
            if _partial(cols, group):
                missing = [c for c in group if c not in cols]
                raise DcmikError(
                    f"{where} has only part of the columns {','.join(group)} (missing {','.join(missing)})"
                )
        has_q, has_rpy = set(QUATERNION) <= cols, set(RPY) <= cols
        if has_q and has_rpy:
            raise DcmikError(f"{where} has both qx,qy,qz,qw and roll,pitch,yaw; keep one orientation")
        xyz = scalar_columns(table, POSITION, path, what)
        if has_rpy:
            R = rpy_to_matrix(scalar_columns(table, RPY, path, what), where)
            pose, only = pose9_from_rotation(arm, xyz, R, where), np.zeros(len(xyz), dtype=bool)
            quat = matrix_to_quat(R)
        else:
            quat = scalar_columns(table, QUATERNION, path, what) if has_q else None
            pose, only = poses_from_metres(arm, xyz, quat, where)
        return Targets(pose=pose, position_only=only, source=str(path), given=_given(xyz, quat, where))
    if "pose" in cols and suffix == ".parquet":
        pose = check_pose9(read_vectors(path, "pose", 9), where)
        return Targets(pose=pose, position_only=np.zeros(len(pose), dtype=bool), source=str(path))
    raise DcmikError(
        f"{where} needs columns x,y,z (metres; optionally qx,qy,qz,qw or roll,pitch,yaw)"
        + (" or a 9-wide 'pose' column" if suffix == ".parquet" else "")
        + f"; it has {', '.join(table.column_names) or 'none'}"
    )


def targets_from_poses(arm: Arm, texts: Iterable[str], flag: str = POSE_FLAG) -> Targets:
    """Targets of repeated ``--pose X,Y,Z[,QX,QY,QZ,QW]`` values (metres; arm lengths for chains).

    A 3-number pose is position-only; a 7-number one carries a quaternion (x, y, z, w, normalised).
    """
    values = [parse_pose(t, flag) for t in texts]
    if not values:
        raise DcmikError(f"no {flag} given")
    xyz = np.stack([v[:3] for v in values])
    only = np.array([len(v) == 3 for v in values])
    identity = np.array([0.0, 0.0, 0.0, 1.0])
    quat = np.stack([identity if len(v) == 3 else v[3:] for v in values])
    pose, _ = poses_from_metres(arm, xyz, quat, flag)
    source = " ".join(f"{flag} {t}" for t in texts)
    return Targets(pose=pose, position_only=only, source=source, given=_given(xyz, quat, flag))


REACH_REFUSED = 10.0  # a target this many reaches from the base is a unit slip (millimetres for metres), not a goal


def check_reach(arm: Arm, pose: np.ndarray, what: str = "targets") -> str | None:
    """Refuse targets ``pose (N, 9)`` that lie more than ten times the arm's reach from its base (a unit
    slip: millimetres given for metres); return one warning line for targets beyond the reach, or ``None``.

    The reach is the arm length (``arm.scale``: the sum of the joint offsets from base to end effector,
    plus a tool's offset), which no pose of the arm exceeds: a target beyond it is unreachable for
    certain, and the solver returns its closest pose (the paper's unreachable case). Distances are from
    the base link's origin.
    """
    tool = getattr(arm, "tool", None)  # a tool frame reaches its offset farther
    limit = 1.0 + (float(np.linalg.norm(tool.xyz)) / arm.scale if tool is not None else 0.0)  # arm lengths
    dist = np.linalg.norm(np.asarray(pose, dtype=np.float64)[:, :3], axis=1) / limit  # reaches
    unit = "m" if arm.unit == "m" else "arm lengths"
    reach = f"{limit * arm.scale:.4g} {unit}"

    def far(i: int) -> str:
        return f"{dist[i] * limit * arm.scale:.4g} {unit} from the base"

    worst = int(np.argmax(dist))
    if dist[worst] > REACH_REFUSED:
        hint = "positions are metres (did you give millimetres?)" if unit == "m" else "positions are arm lengths"
        raise DcmikError(
            f"{what}: target {worst} is {far(worst)}, {dist[worst]:.3g} times the reach of {arm.name} ({reach}): {hint}"
        )
    beyond = dist > 1.0
    if not beyond.any():
        return None
    count = f"{int(beyond.sum())} of {len(dist)} targets lie" if len(dist) > 1 else "the target lies"
    return (
        f"{count} beyond the reach of {arm.name} ({reach}, the sum of its joint offsets): target "
        f"{worst} is {far(worst)}, {(dist[worst] - 1.0) * limit * arm.scale:.3g} {unit} too far; each is solved to its "
        "closest pose"
    )
