"""Solution and trace files of ``dcmik solve`` (DESIGN §2.3), written atomically and read back.

A solution file has one row per target: ``target (9)``, ``q (dof)``, ``pose (9)`` (the true forward
kinematics of ``q``), ``pos_err``, ``rot_err`` (rad), ``iterations`` and ``converged`` (bool). Its
``dcmik`` metadata holds ``format``, ``kind: "solutions"``, the ``arm``, the ``solver`` settings, the
``model`` path and the wall time. A trace file has one row per iteration and target: ``iteration``,
``target``, ``pos_err``, ``rot_err`` and, when asked for, ``q``.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from dcmik_cli.arms import Arm
from dcmik_cli.datasets import FORMAT_VERSION, read_arm, read_meta, read_vectors, write_parquet
from dcmik_cli.errors import DcmikError
from dcmik_cli.solvers import SolveConfig, SolveResult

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
    meta.update(extra or {})
    return meta


def write_solutions(
    path: str | os.PathLike[str], targets: np.ndarray, result: SolveResult, meta: Mapping[str, Any]
) -> int:
    """Write the solution file (one row group); returns the row count."""
    batch = {
        "target": np.asarray(targets, dtype=np.float64),
        "q": result.q,
        "pose": result.pose,
        "pos_err": result.pos_err.astype(np.float64),
        "rot_err": result.rot_err.astype(np.float64),
        "iterations": result.iterations.astype(np.int64),
        "converged": result.converged.astype(bool),
    }
    return write_parquet(path, [batch], meta)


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
    """Target poses ``(N, 9)`` from the ``pose`` column of a Parquet file (a dataset, for instance)."""
    return read_vectors(path, "pose", 9)


def read_start(path: str | os.PathLike[str], arm: Arm, targets: int) -> np.ndarray:
    """Start joints from the ``q`` column of a Parquet file: one row per target, or one for all."""
    q = read_vectors(path, "q", arm.dof)
    if len(q) not in (1, targets):
        raise DcmikError(f"--start {path} has {len(q)} rows; give one per target ({targets}) or a single row")
    return q
