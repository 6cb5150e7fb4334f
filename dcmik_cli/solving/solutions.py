"""Solution and trace files of ``dcmik solve`` (docs/design.md §2.3), written atomically and read back.

A solution file has one row per target. Its format follows the ``--out`` extension
(:func:`check_solution_path`; anything but ``.parquet``, ``.csv`` and ``.json`` is bad input):

``.parquet``
    ``target (9)``, ``q (dof)``, ``pose (9)`` (the true forward kinematics of ``q``), ``pos_err`` (arm
    lengths), ``rot_err`` (rad), ``iterations``, ``converged`` and ``stalled`` (bool: no start's best
    error improved any more, docs/design.md §6.1). Written with the ``arm``
    (:func:`write_solutions`'s keyword; the units interface), it also holds, in people's
    units, ``target_m (3)`` and ``pose_m (3)`` (positions in metres; arm lengths for chains),
    ``target_quat (4)`` and ``quat (4)`` (x, y, z, w; ``w > 0`` or, for a half turn, the largest
    component positive), ``pos_err_m`` (= ``pos_err × scale``) and, when given, ``position_only``
    (bool). Its ``dcmik`` metadata holds ``format``, ``kind: "solutions"``, the ``arm``, the ``solver``
    settings, the ``model`` path and the wall time.
``.csv`` / ``.json``
    One scalar column per joint, named after the joint (radians, metres for prismatic joints), then
    ``target_x, target_y, target_z, target_qx, target_qy, target_qz, target_qw``, the achieved ``x, y,
    z, qx, qy, qz, qw``, ``pos_err_m``, ``rot_err``, ``iterations``, ``converged``, ``stalled`` (and
    ``position_only`` when given). The JSON file is a list of one flat object per row (what
    ``pandas.read_json`` reads as it is); its ``dcmik`` metadata lies beside it in ``NAME.meta.json``
    (:func:`json_sidecar`), where ``dcmik info`` and ``--start`` find it. The CSV has a header line and
    no metadata. Files of the older layout ``{"dcmik": metadata, "solutions": [row, ...]}`` are still read.

The target columns (``target_m``, ``target_quat`` and their CSV / JSON twins) are the targets *as given*
(the quaternion normalised, never sign-flipped) when the caller passes them (``target_given``), so a
solution joins back to its input rows by value; otherwise they are derived from the 9-vector (``w > 0``).

With a plant (``--plant``) every row also carries ``plant_queries`` (the joint rows its solve, all
starts, passed to the plant) and the metadata ``plant_queries``, their total; under the model-first policy
(docs/design.md §6.6) also ``out_of_moves`` (bool: still off after ``max_moves`` moves) and its count.

Any of the three works as ``--start`` (:func:`read_start`): the ``q`` column of a Parquet, the joint
columns by name of a CSV or JSON. A trace file has one row per iteration and target: ``iteration``,
``target``, ``pos_err``, ``rot_err`` and, when asked for, ``q``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dcmik_cli.data.datasets import FORMAT_VERSION, read_arm, read_meta, read_vectors, write_parquet
from dcmik_cli.errors import DcmikError, ref
from dcmik_cli.geometry.arms import Arm
from dcmik_cli.geometry.units import check_pose9, pose9_to_metres
from dcmik_cli.io import atomic_path
from dcmik_cli.solving.solvers import SolveConfig, SolveResult

START = ref("start")  # the start file (solve's --start)

TRACE_ROWS_PER_GROUP = 200_000


def solution_meta(
    arm: Arm, config: SolveConfig, result: SolveResult, model: str | None, extra: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """The ``dcmik`` metadata object of a solution file."""
    meta: dict[str, Any] = {
        "format": FORMAT_VERSION,
        "kind": "solutions",
        "arm": arm.to_json(),
        "solver": config.to_json(),
        "model": model,
        "seconds": float(result.seconds),
        "targets": len(result.q),
        "success_rate": result.success_rate,
    }
    if result.plant_queries is not None and (extra or {}).get("plant"):  # plant rows, all targets
        meta["plant_queries"] = int(np.sum(result.plant_queries))
        if result.out_of_moves is not None:
            meta["out_of_moves"] = int(np.sum(result.out_of_moves))
    meta.update(extra or {})
    return meta


SOLUTION_SUFFIXES = (".parquet", ".csv", ".json")
START_SUFFIXES = SOLUTION_SUFFIXES


def check_solution_path(path: str | os.PathLike[str], flag: str = ref("out")) -> str:
    """The format of a solution path (``"parquet"``, ``"csv"`` or ``"json"``) from its extension; any
    other extension, or a directory, is bad input. Call it before any work."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in SOLUTION_SUFFIXES:
        raise DcmikError(f"{flag} {path}: unknown extension {suffix or '(none)'!r}; use .parquet, .csv or .json")
    if p.is_dir():
        raise DcmikError(f"{flag} {path} is a directory; give a file name")
    return suffix[1:]


def json_sidecar(path: str | os.PathLike[str]) -> Path:
    """Where the metadata of a solution JSON lies: ``NAME.json`` → ``NAME.meta.json`` beside it."""
    p = Path(path)
    return p.with_name(p.stem + ".meta.json")


def solution_outputs(path: str | os.PathLike[str]) -> list[Path]:
    """Every file :func:`write_solutions` writes for ``path``: the file, and a JSON file's metadata."""
    return [Path(path), json_sidecar(path)] if check_solution_path(path) == "json" else [Path(path)]


Given = tuple[np.ndarray, np.ndarray]  # targets as given: (xyz (N, 3) metres, quat (N, 4) x, y, z, w)


def _target_metres(arm: Arm, targets: np.ndarray, given: Given | None) -> Given:
    if given is None:
        return pose9_to_metres(arm, targets)
    xyz, quat = (np.asarray(a, dtype=np.float64) for a in given)
    if xyz.shape != (len(targets), 3) or quat.shape != (len(targets), 4):
        raise DcmikError(f"target_given must be ({len(targets)}, 3) and ({len(targets)}, 4) arrays")
    return xyz, quat


def unit_columns(
    arm: Arm,
    targets: np.ndarray,
    result: SolveResult,
    position_only: np.ndarray | None = None,
    target_given: Given | None = None,
) -> dict[str, np.ndarray]:
    """The solution in people's units, scalar columns only: joints by name, target and achieved
    ``x, y, z`` (metres; arm lengths for chains) and ``qx, qy, qz, qw``, ``pos_err_m``, ``rot_err``,
    ``iterations``, ``converged`` (and ``position_only``). Every column has ``N`` rows. The target
    columns are ``target_given`` where given (see the module docstring)."""
    t_xyz, t_quat = _target_metres(arm, targets, target_given)
    a_xyz, a_quat = pose9_to_metres(arm, result.pose)
    cols: dict[str, np.ndarray] = {}
    for j, name in enumerate(arm.joint_names):
        cols[name] = result.q[:, j]
    fixed: dict[str, np.ndarray] = {}
    for prefix, xyz, quat in (("target_", t_xyz, t_quat), ("", a_xyz, a_quat)):
        for k, axis in enumerate("xyz"):
            fixed[prefix + axis] = xyz[:, k]
        for k, axis in enumerate(("qx", "qy", "qz", "qw")):
            fixed[prefix + axis] = quat[:, k]
    fixed["pos_err_m"] = result.pos_err.astype(np.float64) * arm.scale
    fixed["rot_err"] = result.rot_err.astype(np.float64)
    fixed["iterations"] = result.iterations.astype(np.int64)
    fixed["converged"] = result.converged.astype(bool)
    if result.stalled is not None:  # the stall stop ended the search (docs/design.md §6.1)
        fixed["stalled"] = result.stalled.astype(bool)
    if position_only is not None:
        fixed["position_only"] = np.asarray(position_only, dtype=bool)
    clash = sorted(set(cols) & set(fixed))
    if clash:
        raise DcmikError(f"joint name {clash[0]!r} clashes with a solution column; write a .parquet file instead")
    return {**cols, **fixed}


def write_solutions(
    path: str | os.PathLike[str],
    targets: np.ndarray,
    result: SolveResult,
    meta: Mapping[str, Any],
    *,
    arm: Arm | None = None,
    position_only: np.ndarray | None = None,
    target_given: Given | None = None,
) -> int:
    """Write the solution file in the format of ``path``'s extension, atomically; returns the row count.

    ``targets (N, 9)`` internal poses. With ``arm`` (the units interface) a Parquet file also gets the
    metre / quaternion columns of the module docstring; CSV and JSON always have them (the arm is
    rebuilt from ``meta["arm"]`` when not given). ``position_only (N,)`` marks position-only rows;
    ``target_given``: the targets as the user gave them, ``(xyz (N, 3) metres, quat (N, 4))``. A JSON
    file's metadata goes to :func:`json_sidecar`, renamed into place after the rows.
    """
    fmt = check_solution_path(path)
    targets = np.asarray(targets, dtype=np.float64)
    if fmt == "parquet":
        batch = {
            "target": targets,
            "q": result.q,
            "pose": result.pose,
            "pos_err": result.pos_err.astype(np.float64),
            "rot_err": result.rot_err.astype(np.float64),
            "iterations": result.iterations.astype(np.int64),
            "converged": result.converged.astype(bool),
        }
        if result.stalled is not None:  # the stall stop ended the search (docs/design.md §6.1)
            batch["stalled"] = result.stalled.astype(bool)
        if result.plant_queries is not None and meta.get("plant"):  #
            batch["plant_queries"] = result.plant_queries.astype(np.int64)
        if result.out_of_moves is not None:  # model-first: still off after max_moves moves
            batch["out_of_moves"] = result.out_of_moves.astype(bool)
        if arm is not None:
            (t_xyz, t_quat) = _target_metres(arm, targets, target_given)
            (a_xyz, a_quat) = pose9_to_metres(arm, result.pose)
            batch.update(
                target_m=t_xyz,
                target_quat=t_quat,
                pose_m=a_xyz,
                quat=a_quat,
                pos_err_m=result.pos_err.astype(np.float64) * arm.scale,
            )
            if position_only is not None:
                batch["position_only"] = np.asarray(position_only, dtype=bool)
        return write_parquet(path, [batch], meta)
    if arm is None:
        arm = read_arm(meta, "the solution metadata")
    cols = unit_columns(arm, targets, result, position_only, target_given)
    if result.plant_queries is not None and meta.get("plant"):  #
        cols["plant_queries"] = result.plant_queries.astype(np.int64)
    if result.out_of_moves is not None:  # model-first: still off after max_moves moves
        cols["out_of_moves"] = result.out_of_moves.astype(bool)
    try:
        if fmt == "csv":
            import pyarrow as pa
            import pyarrow.csv as pacsv

            with atomic_path(path) as tmp:
                pacsv.write_csv(pa.table(cols), tmp)
        else:
            # one flat object per row, Python numbers (what pyarrow's to_pylist gave, without loading it)
            names, columns = list(cols), [c.tolist() for c in cols.values()]
            rows = [dict(zip(names, row, strict=True)) for row in zip(*columns, strict=True)]
            # both written before either is renamed; the rows land first, their metadata right after
            with atomic_path(json_sidecar(path)) as tmp_meta, atomic_path(path) as tmp:
                tmp_meta.write_text(json.dumps(dict(meta), indent=1, allow_nan=False))
                tmp.write_text(json.dumps(rows, indent=1, allow_nan=False))
    except OSError as exc:
        raise DcmikError(f"cannot write {path}: {exc.strerror or exc}") from None
    return len(result.q)


def _trace_batches(result: SolveResult) -> Iterator[dict[str, np.ndarray]]:
    assert result.trace_pos_err is not None and result.trace_rot_err is not None
    steps, n = result.trace_pos_err.shape
    per_group = max(1, TRACE_ROWS_PER_GROUP // max(n, 1))
    for first in range(0, steps, per_group):
        last = min(steps, first + per_group)
        k = last - first
        batch = {
            "iteration": np.repeat(np.arange(first, last, dtype=np.int64), n),
            "target": np.tile(np.arange(n, dtype=np.int64), k),
            "pos_err": result.trace_pos_err[first:last].reshape(-1),
            "rot_err": result.trace_rot_err[first:last].reshape(-1),
        }
        if result.trace_q is not None:
            batch["q"] = result.trace_q[first:last].reshape(k * n, -1)
        yield batch


def write_trace(path: str | os.PathLike[str], result: SolveResult, meta: Mapping[str, Any]) -> int:
    """Write the per-iteration trace (rows ``iteration × target``), streamed in row groups."""
    if result.trace_pos_err is None:
        raise DcmikError("the solve was run without a trace")
    return write_parquet(path, _trace_batches(result), {**meta, "kind": "trace"})


@dataclass(frozen=True)
class Solutions:
    """A loaded solution file."""

    arm: Arm
    meta: dict[str, Any]
    target: np.ndarray
    q: np.ndarray
    pose: np.ndarray
    pos_err: np.ndarray
    rot_err: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray

    def __len__(self) -> int:
        return len(self.q)


def _scalars(path: str | os.PathLike[str], column: str) -> np.ndarray:
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path, columns=[column])
    except (pa.ArrowException, OSError, KeyError) as exc:
        raise DcmikError(f"cannot read column {column!r} of {path}: {str(exc).splitlines()[0]}") from None
    col = table.column(column)
    if col.null_count:
        raise DcmikError(f"column {column!r} of {path} has missing rows")
    return col.to_numpy()


def read_solutions(path: str | os.PathLike[str]) -> Solutions:
    """Load a solution file; raises :class:`DcmikError` on any problem."""
    meta = read_meta(path)
    assert meta is not None
    if meta.get("format") != FORMAT_VERSION or meta.get("kind", "solutions") != "solutions":
        raise DcmikError(f"{path} is not a dcmik solution file")
    arm = read_arm(meta, path)
    vectors = {name: read_vectors(path, name, width) for name, width in (("target", 9), ("q", arm.dof), ("pose", 9))}
    scalars = {name: _scalars(path, name) for name in ("pos_err", "rot_err", "iterations", "converged")}
    n = len(vectors["q"])
    if any(len(v) != n for v in (*vectors.values(), *scalars.values())):
        raise DcmikError(f"{path}: columns have different lengths")
    return Solutions(
        arm=arm,
        meta=meta,
        target=vectors["target"],
        q=vectors["q"],
        pose=vectors["pose"],
        pos_err=scalars["pos_err"].astype(np.float64),
        rot_err=scalars["rot_err"].astype(np.float64),
        iterations=scalars["iterations"].astype(np.int64),
        converged=scalars["converged"].astype(bool),
    )


def read_targets(path: str | os.PathLike[str]) -> np.ndarray:
    """Target poses ``(N, 9)`` from the ``pose`` column of a Parquet file (a dataset, for instance),
    checked to be poses (:func:`~dcmik_cli.geometry.units.check_pose9`). Metres and quaternions, CSV files and
    the arm check: :func:`dcmik_cli.data.targets.read_targets`."""
    return check_pose9(read_vectors(path, "pose", 9), f"{ref('targets')} {path}")


def read_start(path: str | os.PathLike[str], arm: Arm, targets: int) -> np.ndarray:
    """Start joints ``(1 or targets, dof)``: one row per target, or one for all.

    From the ``q`` column of a Parquet file (a solution, a dataset) or the joint columns, by name, of a
    solution CSV or JSON (any file with one numeric column per joint of ``arm``). A file whose ``dcmik``
    metadata names another arm is bad input.
    """
    from dcmik_cli.data.targets import check_same_arm, json_meta, read_table, scalar_columns

    suffix = Path(path).suffix.lower()
    if suffix not in START_SUFFIXES:
        raise DcmikError(f"{START} {path}: unknown extension {suffix or '(none)'!r}; use .parquet, .csv or .json")
    if suffix == ".parquet":
        check_same_arm(arm, read_meta(path, required=False), path, START)
        q = read_vectors(path, "q", arm.dof)
    else:
        table = read_table(path, START)
        if suffix == ".json":
            check_same_arm(arm, json_meta(path), path, START)
        missing = [name for name in arm.joint_names if name not in table.column_names]
        if missing:
            raise DcmikError(
                f"{START} {path} has no column for joint{'s' if len(missing) > 1 else ''} {', '.join(missing)} "
                f"(one column per joint of {arm.name}: {', '.join(arm.joint_names)})"
            )
        q = scalar_columns(table, arm.joint_names, path, START)
    if len(q) not in (1, targets):
        raise DcmikError(f"{START} {path} has {len(q)} rows; give one per target ({targets}) or a single row")
    return check_start(arm, q, f"{START} {path}")


START_SLACK = 1e-9  # joint units: a start written from a solution at a limit may round past it


def check_start(arm: Arm, q: np.ndarray, what: str = START) -> np.ndarray:
    """Start joints ``q (R, dof)`` checked to lie within the arm's limits; the first joint outside is bad
    input naming the row, the joint, its value and its limits (a start in degrees reads -90 "rad"). The
    solver would otherwise project it onto the limits without a word."""
    q = np.asarray(q, dtype=np.float64)
    lo, hi = arm.limits()
    if q.ndim != 2 or q.shape[1] != arm.dof:
        raise DcmikError(f"{what}: expected {arm.dof} joint values per row, got shape {q.shape}")
    if not np.isfinite(q).all():
        raise DcmikError(f"{what}: row {int(np.argmax(~np.isfinite(q).all(axis=1)))} has NaN or infinite values")
    outside = (q < lo - START_SLACK) | (q > hi + START_SLACK)
    if outside.any():
        row, j = (int(v) for v in np.argwhere(outside)[0])
        unit = arm.joint_units[j]
        hint = " (degrees? give radians)" if unit == "rad" and abs(q[row, j]) > 2 * np.pi else ""
        raise DcmikError(
            f"{what}: joint {arm.joint_names[j]} = {q[row, j]:.6g} {unit} (row {row}) is outside its limits "
            f"[{lo[j]:.6g}, {hi[j]:.6g}] {unit}{hint}; {int(outside.any(axis=1).sum())} rows outside"
        )
    return q
