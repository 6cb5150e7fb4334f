"""Hostile input, third probe (issue 22), cases 5-7: absurd finite values, long names, deep metadata, ulimit -v.

Case 5: a value float64 cannot compute with (1e308, a uint64 of 2**63) is refused where it enters,
with the field named — it was written into a dataset that ``train`` then refused, gave numpy warnings
and "arm length must be positive, got inf", NaN joints with exit 0, or a quaternion that silently
became the identity. Case 6: names over the file system's limit and deeply nested JSON metadata
were tracebacks. Every CLI case: exit 2, one ``error:`` line naming the field, nothing written.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
import pytest
import torch
from cli_run import dcmik_in_process

from dcmik_cli.application.api import IK
from dcmik_cli.data.datasets import dataset_meta, write_parquet
from dcmik_cli.errors import DcmikError
from dcmik_cli.geometry.arms import chain_arm
from dcmik_cli.geometry.units import normalise_quaternions, pose9_to_metres, quat_to_matrix

POSE = ("x", "y", "z", "qx", "qy", "qz", "qw")


def _measurements(n: int = 20) -> dict[str, np.ndarray]:
    arm = chain_arm(2)
    q = arm.sample_joints(n, np.random.default_rng(0))
    xyz, quat = pose9_to_metres(arm, arm.forward_kinematics(torch.from_numpy(q)).numpy())
    cols = dict(zip(POSE, np.concatenate([xyz, quat], 1).T, strict=True))
    cols.update({f"j{k}": q[:, k] for k in range(q.shape[1])})
    return cols


def refused(capsys: pytest.CaptureFixture[str], folder: Path, *args: str) -> str:
    """Run ``dcmik ARGS``; assert exit 2, one ``error:`` line and no new file in ``folder``; the line."""
    before = sorted(p.name for p in folder.iterdir())
    code, _, err = dcmik_in_process(capsys, *args)
    assert code == 2 and err.startswith("error: ") and err.count("\n") == 1, (code, err)
    assert "Traceback" not in err and "Warning" not in err
    assert sorted(p.name for p in folder.iterdir()) == before
    return err


def _write(folder: Path, name: str, cols: dict[str, np.ndarray]) -> Path:
    path = folder / name
    table = pa.table(cols)
    pacsv.write_csv(table, path) if name.endswith(".csv") else pq.write_table(table, path)
    return path


@pytest.mark.filterwarnings("error")  # numpy's overflow warnings were part of the failure
@pytest.mark.parametrize(
    ("name", "column", "value", "words"),
    [
        ("joint_1e308.csv", "j1", 1e308, ("j1 = 1e+308", "beyond")),
        ("joint_uint64.parquet", "j0", np.uint64(2**63), ("j0 = 9.22337e+18", "beyond")),
        ("position_1e308.csv", "y", 1e308, ("y = 1e+308", "beyond")),
        ("quaternion_1e308.csv", "qz", 1e308, ("quaternion of norm inf",)),
    ],
)
def test_absurd_measurements_are_refused_naming_the_column(
    name: str, column: str, value: object, words: tuple[str, ...], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cols = _measurements()
    values = cols[column].copy()
    if isinstance(value, np.uint64):
        values = np.abs(values * 1000).astype(np.uint64)
    values[3] = value
    cols[column] = values
    src = _write(tmp_path, name, cols)
    err = refused(capsys, tmp_path, "gen-data", "--measurements", str(src), "--out", str(tmp_path / "d.parquet"))
    for word in words:
        assert word in err, err


@pytest.mark.parametrize(
    ("flag", "value", "words"),
    [
        ("--lower", "-1e308", ("--lower", "beyond")),
        ("--upper", "1e308", ("--upper", "beyond")),
        ("--arm-length", "1e308", ("--arm-length", "must lie in")),
        ("--arm-length", "1e-300", ("--arm-length", "must lie in")),
    ],
)
def test_absurd_measurement_flags_are_refused(
    flag: str, value: str, words: tuple[str, ...], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    src = _write(tmp_path, "m.csv", _measurements())
    out = str(tmp_path / "d.parquet")
    err = refused(capsys, tmp_path, "gen-data", "--measurements", str(src), f"{flag}={value}", "--out", out)
    for word in words:
        assert word in err, err


@pytest.mark.filterwarnings("error")
def test_absurd_targets_are_refused_where_they_enter(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    solve = ["solve", "--chain", "2", "--method", "exact", "--iterations", "3", "--out", str(tmp_path / "s.parquet")]
    err = refused(capsys, tmp_path, *solve, "--pose", "1e308,1e308,1e308")  # was: NaN joints and exit 0
    assert "--pose" in err and "beyond" in err
    targets = _write(tmp_path, "t.csv", {"x": np.array([0.1, 0.2]), "y": np.array([0.0, -1e300]), "z": np.zeros(2)})
    err = refused(capsys, tmp_path, *solve, "--targets", str(targets))
    assert "row 1 has y = -1e+300" in err and str(targets) in err
    rpy = {"x": np.zeros(1), "y": np.zeros(1), "z": np.zeros(1), "roll": np.zeros(1)}
    rpy.update(pitch=np.array([1e300]), yaw=np.zeros(1))
    err = refused(capsys, tmp_path, *solve, "--targets", str(_write(tmp_path, "r.csv", rpy)))
    assert "pitch = 1e+300" in err
    with pytest.raises(DcmikError, match=r"poses.*beyond"):
        IK.from_chain(2).solve([1e308, 0.0, 0.0])


def test_a_huge_quaternion_is_normalised_not_the_identity() -> None:
    """(1e308, 1e308, 1e308, 1e308) overflowed its norm and became (0, 0, 0, 0)/inf: the identity."""
    q = normalise_quaternions([[1e308, 1e308, 1e308, 1e308], [0.0, 0.0, 3e-5, 4e-5]])
    np.testing.assert_allclose(q, [[0.5, 0.5, 0.5, 0.5], [0.0, 0.0, 0.6, 0.8]], rtol=1e-15)
    np.testing.assert_allclose(quat_to_matrix([[1e308] * 4]), quat_to_matrix([[1.0] * 4]), atol=1e-15)
    with pytest.raises(DcmikError, match="zero quaternion"):
        normalise_quaternions([[0.0, 0.0, 0.0, 1e-300]])


# --- case 6: names and metadata ------------------------------------------------------------------
def test_names_over_the_file_system_limit(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    long = "n" * (os.pathconf(tmp_path, "PC_NAME_MAX") + 1)
    arm = chain_arm(2)
    data = tmp_path / "d.parquet"
    q = arm.sample_joints(4, np.random.default_rng(0))
    write_parquet(data, [{"q": q, "pose": arm.forward_kinematics(torch.from_numpy(q)).numpy()}], dataset_meta(arm, {}))
    solve = ["solve", "--chain", "2", "--method", "exact", "--random", "2", "--iterations", "2"]
    for args, words in (
        ([*solve, "--out", str(tmp_path / f"{long}.parquet")], "--out"),
        ([*solve, "--out", str(tmp_path / "s.parquet"), "--trace", str(tmp_path / f"{long}.parquet")], "--trace"),
        (["info", str(data), "--urdf-out", str(tmp_path / long)], "--urdf-out"),
        (["info", str(tmp_path / f"{long}.parquet")], "FILE"),
        (["train", "--data", str(tmp_path / f"{long}.parquet"), "--out", str(tmp_path / "m.pt")], "--data"),
        ([*solve, "--start", str(tmp_path / f"{long}.parquet"), "--out", str(tmp_path / "s.parquet")], "--start"),
    ):
        err = refused(capsys, tmp_path, *args)
        assert words in err and "longer than the file system allows" in err, err


def _nested(depth: int) -> object:
    return json.loads("[" * depth + "]" * depth)


DEPTH = 200_000  # far past the interpreter's recursion limit, a few hundred kilobytes of text


def test_deeply_nested_metadata_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    arm = chain_arm(2)
    q = arm.sample_joints(40, np.random.default_rng(0))
    data = tmp_path / "d.parquet"
    write_parquet(data, [{"q": q, "pose": arm.forward_kinematics(torch.from_numpy(q)).numpy()}], dataset_meta(arm, {}))
    table = pq.read_table(data)
    meta = table.schema.metadata[b"dcmik"].decode()
    deep = meta[:-1] + ', "note": ' + "[" * DEPTH + "]" * DEPTH + "}"
    pq.write_table(table.replace_schema_metadata({b"dcmik": deep.encode()}), data)
    (tmp_path / "deep.json").write_text('{"solutions": ' + "[" * DEPTH + "]" * DEPTH + "}")
    for args in (
        ["info", str(data)],
        ["train", "--data", str(data), "--out", str(tmp_path / "m.pt"), "--epochs", "1"],
        ["info", str(tmp_path / "deep.json")],
    ):
        err = refused(capsys, tmp_path, *args)
        assert "nested too deeply" in err, err


# --- case 7: memory checks honour ulimit -v ------------------------------------------------------
def test_available_memory_honours_the_address_space_limit(monkeypatch: pytest.MonkeyPatch) -> None:
    import resource

    from dcmik_cli import limits

    unlimited = limits.available_memory()
    monkeypatch.setattr(resource, "getrlimit", lambda which: (1 << 62, resource.RLIM_INFINITY))
    vm = limits._address_space_free()
    assert vm is not None and (1 << 62) - vm > 10 << 20  # this process's VmSize is taken off
    monkeypatch.setattr(resource, "getrlimit", lambda which: (1, resource.RLIM_INFINITY))
    assert limits.available_memory() == 0 < unlimited
    with pytest.raises(DcmikError, match="needs about"):
        limits.check_memory(limits.SMALL_NEED + 1, "--random 10")


def test_cli_under_ulimit_v_is_refused_in_one_line(tmp_path: Path) -> None:
    """Under a 2.5 GB address-space limit, 2,000,000 targets passed the RAM check (8.8 GB of 20 GB
    free) and ended in numpy's MemoryError traceback."""
    import resource
    import subprocess

    from cli_run import COMMAND, ENV, ROOT

    def limit() -> None:  # in the child only
        resource.setrlimit(resource.RLIMIT_AS, (2_500_000_000, resource.RLIM_INFINITY))

    out = tmp_path / "s.parquet"
    args = [*COMMAND, "solve", "--chain", "2", "--method", "exact", "--random", "2000000", "--iterations", "1"]
    r = subprocess.run(
        [*args, "--out", str(out)], env=ENV, cwd=ROOT, capture_output=True, text=True, preexec_fn=limit, timeout=300
    )
    assert r.returncode == 2, r.stderr[-2000:]
    lines = r.stderr.splitlines()
    assert len(lines) == 1 and "needs about" in lines[0] and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert list(tmp_path.iterdir()) == []


def test_a_targets_file_with_a_column_twice_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Probed beyond the issue: pyarrow's KeyError traceback ("Field "x" exists 2 times in schema")."""
    (tmp_path / "t.csv").write_text("x,x,y,z\n0.1,0.1,0.2,0.3\n")
    solve = ["solve", "--chain", "2", "--method", "exact", "--iterations", "3", "--out", str(tmp_path / "s.parquet")]
    err = refused(capsys, tmp_path, *solve, "--targets", str(tmp_path / "t.csv"))
    assert "column 'x' appears more than once" in err
