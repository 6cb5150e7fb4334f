"""gen-data files (docs/design.md §2.1): schema, metadata, determinism, row groups, self-description."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from dcmik_cli.cli.app import main
from dcmik_cli.data.datasets import read_dataset
from dcmik_cli.data.generate import GenDataConfig, generate_dataset
from dcmik_cli.errors import DcmikError
from dcmik_cli.geometry.arms import Arm, chain_arm, urdf_arm
from dcmik_cli.geometry.arms.pybullet import PyBulletArm

REPO = Path(__file__).resolve().parents[1]
CRUSTCRAWLER = REPO / "data" / "arms" / "crustcrawler4.urdf"


def gen(out: Path, *args: str) -> Path:
    main(["gen-data", *args, "--out", str(out)])
    return out


def raw_columns(path: Path) -> tuple[bytes, bytes]:
    table = pq.read_table(path)
    q = np.array(table.column("q").combine_chunks().flatten())
    pose = np.array(table.column("pose").combine_chunks().flatten())
    return q.tobytes(), pose.tobytes()


def test_chain_dataset_round_trip(tmp_path: Path) -> None:
    out = gen(tmp_path / "chain.parquet", "--chain", "3", "--samples", "300", "--seed", "5")
    schema = pq.read_schema(out)
    assert schema.field("q").type == pa.list_(pa.float64(), 9)
    assert schema.field("pose").type == pa.list_(pa.float64(), 9)
    assert pa.types.is_fixed_size_list(schema.field("q").type)

    meta = json.loads(schema.metadata[b"dcmik"])
    assert meta["format"] == 1
    arm = meta["arm"]
    assert arm["kind"] == "chain" and arm["dof"] == 9 and arm["joints"] == 3
    assert arm["scale"] == 1.0 and arm["angle_scale"] == 1.0
    assert len(arm["joint_names"]) == 9 and len(set(arm["joint_names"])) == 9
    np.testing.assert_array_equal(arm["lower"], np.tile([-math.pi / 4, -math.pi / 2, -math.pi / 2], 3))
    np.testing.assert_array_equal(arm["upper"], np.tile([math.pi / 4, math.pi / 2, math.pi / 2], 3))
    gen_meta = meta["generator"]
    assert gen_meta["seed"] == 5 and gen_meta["samples"] == 300 and gen_meta["sampler"] == "uniform"

    ds = read_dataset(out)
    assert len(ds) == 300 and ds.q.shape == (300, 9) and ds.pose.shape == (300, 9)
    assert ds.q.dtype == np.float64 and ds.pose.dtype == np.float64
    assert ds.arm == chain_arm(3)
    lo, hi = ds.arm.limits()
    assert (ds.q >= lo).all() and (ds.q <= hi).all()
    fk = ds.arm.forward_kinematics(torch.from_numpy(ds.q)).numpy()
    np.testing.assert_allclose(ds.pose, fk, rtol=0, atol=1e-12)
    # the axes are unit vectors and orthogonal
    np.testing.assert_allclose(np.linalg.norm(ds.pose[:, 3:6], axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose((ds.pose[:, 3:6] * ds.pose[:, 6:9]).sum(axis=1), 0.0, atol=1e-12)


def test_angle_scale_is_recorded(tmp_path: Path) -> None:
    out = gen(tmp_path / "narrow.parquet", "--chain", "2", "--samples", "200", "--angle-scale", "0.25")
    ds = read_dataset(out)
    assert ds.meta["arm"]["angle_scale"] == 0.25 and ds.arm.angle_scale == 0.25
    np.testing.assert_allclose(ds.arm.upper, np.tile([math.pi / 16, math.pi / 8, math.pi / 8], 2))
    assert (np.abs(ds.q) <= np.asarray(ds.arm.upper)).all()


def test_urdf_dataset_is_self_describing(tmp_path: Path) -> None:
    urdf_copy = tmp_path / "urdf" / "crust.urdf"  # a copy, removed before the file is read back
    urdf_copy.parent.mkdir()
    shutil.copy(CRUSTCRAWLER, urdf_copy)
    out = gen(tmp_path / "crust.parquet", "--urdf", str(urdf_copy), "--samples", "250", "--seed", "1")
    text = CRUSTCRAWLER.read_text()
    schema = pq.read_schema(out)
    assert schema.field("q").type == pa.list_(pa.float64(), 4)
    assert schema.field("pose").type == pa.list_(pa.float64(), 9)
    meta = json.loads(schema.metadata[b"dcmik"])
    arm = meta["arm"]
    assert arm["kind"] == "urdf" and arm["dof"] == 4
    assert arm["base_link"] == "base_link" and arm["ee_link"] == "tool_link"
    assert arm["joint_names"] == ["base_yaw", "shoulder_pitch", "elbow_pitch", "wrist_pitch"]
    assert arm["urdf"] == text  # the full URDF text, comments and all
    assert arm["scale"] == pytest.approx(0.57)
    assert meta["generator"]["seed"] == 1 and meta["generator"]["samples"] == 250
    assert meta["generator"]["sampler"] == "uniform"

    urdf_copy.unlink()  # the file alone must be enough from here on
    ds = read_dataset(out)
    assert ds.arm == urdf_arm(CRUSTCRAWLER)
    fk = ds.arm.forward_kinematics(torch.from_numpy(ds.q)).numpy()
    np.testing.assert_allclose(ds.pose, fk, rtol=0, atol=1e-6)
    with PyBulletArm(ds.arm) as sim:
        assert sim.poses(ds.q).tobytes() == ds.pose.tobytes()


def test_urdf_ee_link_is_recorded(tmp_path: Path) -> None:
    out = gen(
        tmp_path / "hand.parquet", "--urdf", "franka_panda/panda.urdf", "--ee-link", "panda_hand", "--samples", "50"
    )
    ds = read_dataset(out)
    assert ds.arm.ee_link == "panda_hand" and ds.arm.dof == 7
    assert ds.arm == Arm.from_json(ds.meta["arm"])
    np.testing.assert_allclose(ds.pose, ds.arm.forward_kinematics(torch.from_numpy(ds.q)).numpy(), atol=1e-6)


@pytest.mark.parametrize("arm_args", [["--chain", "4"], ["--urdf", str(CRUSTCRAWLER)]], ids=["chain", "urdf"])
def test_same_seed_same_bytes(tmp_path: Path, arm_args: list[str]) -> None:
    a = raw_columns(gen(tmp_path / "a.parquet", *arm_args, "--samples", "200", "--seed", "7"))
    b = raw_columns(gen(tmp_path / "b.parquet", *arm_args, "--samples", "200", "--seed", "7"))
    c = raw_columns(gen(tmp_path / "c.parquet", *arm_args, "--samples", "200", "--seed", "8"))
    assert a == b
    assert a[0] != c[0] and a[1] != c[1]


def test_row_groups_follow_the_chunk_and_keep_the_bytes(tmp_path: Path) -> None:
    arm = chain_arm(2)
    chunked = tmp_path / "chunked.parquet"
    whole = tmp_path / "whole.parquet"
    stats = generate_dataset(arm, GenDataConfig(samples=250, seed=0, chunk=100), chunked)
    generate_dataset(arm, GenDataConfig(samples=250, seed=0, chunk=1000), whole)
    assert stats.rows == 250 and stats.dof == 6 and stats.bytes == chunked.stat().st_size
    meta = pq.ParquetFile(chunked).metadata
    assert [meta.row_group(i).num_rows for i in range(meta.num_row_groups)] == [100, 100, 50]
    assert pq.ParquetFile(whole).metadata.num_row_groups == 1
    assert raw_columns(chunked) == raw_columns(whole)
    ds = read_dataset(chunked)
    assert len(ds) == 250 and ds.meta["generator"]["samples"] == 250


def test_failure_mid_write_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """An error after the first row group: no output file, no temporary file, an old file intact."""
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    out = out_dir / "x.parquet"
    out.write_bytes(b"old")
    arm = chain_arm(2)
    real = type(arm).sample_joints
    calls = []

    def flaky(self: Arm, n: int, rng: np.random.Generator) -> np.ndarray:
        calls.append(n)
        if len(calls) == 2:
            raise DcmikError("boom")
        return real(self, n, rng)

    monkeypatch.setattr(type(arm), "sample_joints", flaky)
    with pytest.raises(DcmikError, match="boom"):
        generate_dataset(arm, GenDataConfig(samples=30, seed=0, chunk=10), out)
    assert calls == [10, 10]
    assert sorted(p.name for p in out_dir.iterdir()) == ["x.parquet"]
    assert out.read_bytes() == b"old"


def test_read_dataset_refuses_foreign_files(tmp_path: Path) -> None:
    plain = tmp_path / "plain.parquet"
    pq.write_table(pa.table({"q": [1.0, 2.0]}), plain)
    with pytest.raises(DcmikError, match="not a dcmik file"):
        read_dataset(plain)
    junk = tmp_path / "junk.parquet"
    junk.write_text("not parquet")
    with pytest.raises(DcmikError):
        read_dataset(junk)
    with pytest.raises(DcmikError, match="not found"):
        read_dataset(tmp_path / "missing.parquet")
