"""Self-describing Parquet files: datasets (docs/design.md §2.1) and solutions (§2.3).

Vector columns are ``fixed_size_list<float64>[k]``; the schema metadata key ``dcmik`` holds one JSON
object describing the file (the arm, the generator or solver and its settings). Writers stream row
groups and write atomically; readers turn every kind of bad file into a :class:`DcmikError`.

Readers trust nothing in a file before checking it: the arm description's sizes and joint
limits (:func:`dcmik_cli.geometry.arms.check_arm_json`) before an :class:`Arm` is built from it, and a
column's row count, from the Parquet footer, against the memory available before it is decompressed
(a few kilobytes of Parquet can hold millions of identical rows).

pyarrow is imported by the functions that read or write Parquet, not with this module: a solve that
writes JSON or CSV, or reads its targets from flags, never loads it (tests/test_startup.py).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dcmik_cli.errors import DcmikError
from dcmik_cli.geometry.arms import Arm, check_arm_json
from dcmik_cli.io import Inputs, atomic_path
from dcmik_cli.limits import check_memory

if TYPE_CHECKING:
    import pyarrow as pa
    import pyarrow.parquet as pq

FORMAT_VERSION = 1
META_KEY = b"dcmik"


def vector_array(values: np.ndarray) -> pa.FixedSizeListArray:
    """An ``(N, k)`` float array as a ``fixed_size_list<float64>[k]`` column."""
    import pyarrow as pa

    values = np.ascontiguousarray(values, dtype=np.float64)
    if values.ndim != 2:
        raise ValueError(f"vector columns need shape (N, k), got {values.shape}")
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), values.shape[1])


def _to_arrow(name: str, values: np.ndarray) -> pa.Array:
    import pyarrow as pa

    values = np.asarray(values)
    if values.ndim == 2:
        return vector_array(values)
    if values.ndim == 1:
        return pa.array(values)
    raise ValueError(f"column {name!r} has unsupported shape {values.shape}")


def write_parquet(
    path: str | os.PathLike[str],
    batches: Iterable[Mapping[str, np.ndarray]],
    meta: Mapping[str, Any],
    flag: str = "output",
    inputs: Inputs = (),
) -> int:
    """Stream ``batches`` (each a dict of equal-length columns) into one Parquet file, atomically.

    Each batch becomes one row group, so memory stays bounded by the batch size. Returns the row count.
    ``flag`` names the output in messages; ``path`` may not be one of ``inputs`` (see
    :func:`dcmik_cli.io.check_output`).
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows = 0
    try:
        with atomic_path(path, flag, inputs) as tmp:
            writer: pq.ParquetWriter | None = None
            try:
                for batch in batches:
                    table = pa.table({k: _to_arrow(k, v) for k, v in batch.items()})
                    if writer is None:
                        schema = table.schema.with_metadata({META_KEY: json.dumps(dict(meta)).encode()})
                        writer = pq.ParquetWriter(tmp, schema, compression="zstd")
                    writer.write_table(table.replace_schema_metadata(writer.schema.metadata))
                    rows += table.num_rows
            finally:
                if writer is not None:
                    writer.close()
            if writer is None:
                raise DcmikError("nothing to write")
    except OSError as exc:  # an unwritable folder, a full disk, a directory in the way...
        raise DcmikError(f"cannot write {path}: {exc.strerror or exc}") from None
    return rows


def _open(path: str | os.PathLike[str]) -> pq.ParquetFile:
    import pyarrow as pa
    import pyarrow.parquet as pq

    p = Path(path)
    if not p.is_file():
        raise DcmikError(f"file not found: {path}")
    try:
        return pq.ParquetFile(p)
    except (pa.ArrowException, OSError) as exc:
        raise DcmikError(f"{path} is not a readable Parquet file: {str(exc).splitlines()[0]}") from None


def read_meta(path: str | os.PathLike[str], required: bool = True) -> dict[str, Any] | None:
    """The ``dcmik`` metadata object of a Parquet file, or ``None`` if absent and not ``required``."""
    raw = (_open(path).schema_arrow.metadata or {}).get(META_KEY)
    if raw is None:
        if required:
            raise DcmikError(f"{path} is not a dcmik file (no 'dcmik' metadata)")
        return None
    try:
        meta = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise DcmikError(f"{path} has corrupt 'dcmik' metadata") from None
    except RecursionError:  # a few kilobytes of [[[[...]]]]
        raise DcmikError(f"{path} has corrupt 'dcmik' metadata (nested too deeply)") from None
    if not isinstance(meta, dict):
        raise DcmikError(f"{path} has corrupt 'dcmik' metadata")
    return meta


def _check_rows(pf: pq.ParquetFile, path: str | os.PathLike[str], column: str) -> None:
    """Refuse a column whose decompressed size (from the footer's row and value counts) cannot fit."""
    md = pf.metadata
    # A list column's leaf holds rows x width values; the footer counts them per row group.
    leaves = [i for i in range(md.num_columns) if md.schema.column(i).path.split(".")[0] == column]
    values = sum(md.row_group(g).column(i).num_values for g in range(md.num_row_groups) for i in leaves)
    values = max(values, md.num_rows)
    # the Arrow column, its flattened float64 copy and the reshaped numpy array
    check_memory(3 * 8 * values, f"column {column!r} of {path} ({md.num_rows:,} rows)")


def read_vectors(path: str | os.PathLike[str], column: str, width: int | None = None) -> np.ndarray:
    """A vector column as float64 ``(N, width)``; checks width and finiteness."""
    import pyarrow as pa

    pf = _open(path)
    if column not in pf.schema_arrow.names:
        raise DcmikError(f"{path} has no column {column!r} (columns: {', '.join(pf.schema_arrow.names)})")
    _check_rows(pf, path, column)
    try:
        col = pf.read(columns=[column]).column(column).combine_chunks()
    except (pa.ArrowException, OSError) as exc:
        raise DcmikError(f"cannot read column {column!r} of {path}: {str(exc).splitlines()[0]}") from None
    if not pa.types.is_fixed_size_list(col.type) and not pa.types.is_list(col.type):
        raise DcmikError(f"column {column!r} of {path} is not a list of numbers")
    if col.null_count:
        raise DcmikError(f"column {column!r} of {path} has missing rows")
    try:
        flat = col.flatten().to_numpy(zero_copy_only=False).astype(np.float64)
    except (pa.ArrowException, ValueError, TypeError):
        raise DcmikError(f"column {column!r} of {path} is not numeric") from None
    n = len(col)
    if n == 0:
        raise DcmikError(f"{path} has no rows")
    if flat.size % n:
        raise DcmikError(f"column {column!r} of {path} has rows of different widths")
    values = flat.reshape(n, -1)
    if width is not None and values.shape[1] != width:
        raise DcmikError(f"column {column!r} of {path} is {values.shape[1]} wide, expected {width}")
    if not np.isfinite(values).all():
        bad = int((~np.isfinite(values)).any(axis=1).sum())
        raise DcmikError(f"column {column!r} of {path} has {bad} rows with NaN or infinite values")
    return values


@dataclass(frozen=True)
class Dataset:
    """A loaded dataset: its arm, its metadata, joint values ``q (N, dof)`` and poses ``pose (N, 9)``."""

    arm: Arm
    meta: dict[str, Any]
    q: np.ndarray
    pose: np.ndarray

    def __len__(self) -> int:
        return len(self.q)


def dataset_meta(arm: Arm, generator: Mapping[str, Any]) -> dict[str, Any]:
    return {"format": FORMAT_VERSION, "arm": arm.to_json(), "generator": dict(generator)}


def read_arm(meta: Mapping[str, Any], path: str | os.PathLike[str]) -> Arm:
    """The arm of a dataset's or solution file's metadata; sizes and limits are checked first."""
    if "arm" not in meta or not isinstance(meta["arm"], dict):
        raise DcmikError(f"{path} has no arm description in its metadata")
    check_arm_json(meta["arm"], str(path))
    return Arm.from_json(meta["arm"])


def read_dataset(path: str | os.PathLike[str]) -> Dataset:
    """Load a gen-data Parquet file; raises :class:`DcmikError` on any problem."""
    meta = read_meta(path)
    assert meta is not None
    if meta.get("format") != FORMAT_VERSION:
        raise DcmikError(f"{path} has unsupported dcmik format {meta.get('format')!r}")
    arm = read_arm(meta, path)
    q = read_vectors(path, "q", arm.dof)
    pose = read_vectors(path, "pose", 9)
    if len(q) != len(pose):
        raise DcmikError(f"{path}: q and pose have different lengths")
    return Dataset(arm=arm, meta=meta, q=q, pose=pose)
