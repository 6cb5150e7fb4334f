"""Measured arms (issue 11): measurement files → datasets round trip, the arm kind without kinematics,
bad files (one line, exit 2, nothing written), and fine-tuning a nominal model onto its measured twin."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pytest
import torch
from cli_run import dcmik_in_process as cli

from dcmik_cli.data.datasets import read_dataset
from dcmik_cli.errors import DcmikError
from dcmik_cli.geometry.arms import Arm, chain_arm
from dcmik_cli.geometry.arms.measured import MeasuredArm, measured_arm
from dcmik_cli.geometry.units import pose9_to_metres

POSE = ("x", "y", "z", "qx", "qy", "qz", "qw")


def chain_measurements(n: int = 50, seed: int = 0) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """Columns of a measurement table of the 2-joint chain (pose columns first, to test file order)."""
    arm = chain_arm(2)
    q = arm.sample_joints(n, np.random.default_rng(seed))
    pose = arm.forward_kinematics(torch.from_numpy(q)).numpy()
    xyz, quat = pose9_to_metres(arm, pose)
    cols = {c: v for c, v in zip(POSE, np.concatenate([xyz, quat], 1).T, strict=True)}
    names = ["elbow", "shoulder", "wrist", "a", "b", "c"]  # any names, kept in file order
    cols.update({name: q[:, j] for j, name in enumerate(names)})
    return cols, q, pose


def write_csv(path: Path, cols: dict[str, np.ndarray]) -> Path:
    pacsv.write_csv(pa.table(cols), path)
    return path


def test_measured_dataset_round_trip(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cols, q, pose = chain_measurements()
    src = write_csv(tmp_path / "m.csv", cols)
    out = tmp_path / "m.parquet"
    code, stdout, err = cli(capsys, "gen-data", "--measurements", str(src), "--arm-length", "1", "--out", str(out))
    assert code == 0, err
    assert "measured" in stdout
    ds = read_dataset(out)
    assert isinstance(ds.arm, MeasuredArm) and ds.meta["arm"]["kind"] == "measured"
    assert ds.arm.joint_names == ("elbow", "shoulder", "wrist", "a", "b", "c")
    np.testing.assert_allclose(ds.q, q, rtol=0, atol=0)
    np.testing.assert_allclose(ds.pose, pose, rtol=0, atol=1e-12)  # arm length 1: the chain's own 9-vector
    np.testing.assert_array_equal(ds.arm.limits()[0], q.min(0))
    np.testing.assert_array_equal(ds.arm.limits()[1], q.max(0))
    assert Arm.from_json(ds.arm.to_json()) == ds.arm
    # default arm length: the farthest measured point; positions are divided by it
    out2 = tmp_path / "m2.parquet"
    code, _, err = cli(
        capsys, "gen-data", "--measurements", str(src), "--lower", "-3", "--upper", "3,3,3,3,3,3", "--out", str(out2)
    )
    assert code == 0, err
    ds2 = read_dataset(out2)
    far = float(np.linalg.norm(pose[:, :3], axis=1).max())
    assert ds2.arm.scale == pytest.approx(far, rel=1e-12)
    np.testing.assert_allclose(ds2.pose[:, :3], pose[:, :3] / far, atol=1e-12)
    assert ds2.arm.lower == (-3.0,) * 6 and ds2.arm.upper == (3.0,) * 6


def test_measured_arm_has_no_kinematics() -> None:
    arm = measured_arm(("j1", "j2"), [-1, -1], [1, 1], 0.5)
    assert not arm.has_kinematics and arm.kind == "measured"
    q = torch.zeros(3, 2, dtype=torch.float64)
    for call in (lambda: arm.forward_kinematics(q), lambda: arm.jacobian(q), arm.dataset_poses):
        with pytest.raises(DcmikError, match="known only by measurement"):
            call()


def _bad_tables() -> dict[str, tuple[str, str]]:
    """name → (CSV text, expected message fragment)."""
    cols, _, _ = chain_measurements(3)
    header = list(cols)
    rows = np.stack(list(cols.values()), 1)

    def text(h: list[str], r: np.ndarray) -> str:
        return ",".join(h) + "\n" + "\n".join(",".join(repr(float(v)) for v in row) for row in r) + "\n"

    nan = rows.copy()
    nan[1, 7] = np.nan
    zero = rows.copy()
    zero[0, 3:7] = 0.0
    long = rows.copy()
    long[2, 3:7] *= 1.1
    return {
        "nan": (text(header, nan), "empty"),  # pyarrow's CSV reader reads nan as a missing value
        "duplicate": (text([*header[:-1], "elbow"], rows), "more than once"),
        "no_qw": (text(header[:6] + header[7:], np.delete(rows, 6, 1)), "qw"),
        "one_row": (text(header, rows[:1]), "at least 2"),
        "zero_quat": (text(header, zero), "norm 0"),
        "non_unit": (text(header, long), "unit quaternion"),
        "empty_cell": (text(header, rows).replace(repr(float(rows[1, 8])), "", 1), "empty"),
    }


@pytest.mark.parametrize("case", list(_bad_tables()))
def test_bad_measurement_files(case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    body, fragment = _bad_tables()[case]
    src = tmp_path / "bad.csv"
    src.write_text(body)
    out = tmp_path / "out.parquet"
    code, stdout, err = cli(capsys, "gen-data", "--measurements", str(src), "--out", str(out))
    assert code == 2 and stdout == ""
    assert err.startswith("error: ") and err.count("\n") == 1 and fragment in err, err
    assert not out.exists()


def test_nan_in_parquet_measurements(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import pyarrow.parquet as pq

    cols, _, _ = chain_measurements(4)
    cols["x"][2] = np.nan
    src = tmp_path / "m.parquet"
    pq.write_table(pa.table(cols), src)
    out = tmp_path / "out.parquet"
    code, stdout, err = cli(capsys, "gen-data", "--measurements", str(src), "--out", str(out))
    assert code == 2 and stdout == "" and "row 2 has NaN" in err and not out.exists(), err


def test_bad_measurement_options(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cols, _, _ = chain_measurements(5)
    src = write_csv(tmp_path / "m.csv", cols)
    out = tmp_path / "out.parquet"
    for args, fragment in (
        (["--lower", "1,2"], "--lower has 2 values"),
        (["--lower", "0.1"], "outside the limits"),
        (["--arm-length", "-1"], "--arm-length must be positive"),
        (["--chain", "2"], "not both"),
    ):
        code, stdout, err = cli(capsys, "gen-data", "--measurements", str(src), "--out", str(out), *args)
        assert code == 2 and stdout == "" and fragment in err and err.count("\n") == 1, err
        assert not out.exists()
    code, _, err = cli(capsys, "gen-data", "--measurements", str(tmp_path / "m.txt"), "--out", str(out))
    assert code == 2 and "unknown extension" in err


def test_init_from_nominal_onto_measured_twin(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The curriculum mechanism from a simulated arm to its measured twin: same joints, same length."""
    from dcmik_cli.data.generate import GenDataConfig, generate_dataset
    from dcmik_cli.geometry.arms import urdf_arm
    from dcmik_cli.learning.training import TrainConfig, train_model

    arm = urdf_arm("franka_panda/panda.urdf", ee_link="panda_hand")
    nominal_data = tmp_path / "nominal.parquet"
    generate_dataset(arm, GenDataConfig(samples=200, seed=0), nominal_data)
    nominal = tmp_path / "nominal.pt"
    train_model(nominal_data, nominal, TrainConfig(blocks=4, cells=1, epochs=1, batch_size=64, seed=0))
    ds = read_dataset(nominal_data)
    xyz, quat = pose9_to_metres(arm, ds.pose)
    cols = {name: ds.q[:, j] for j, name in enumerate(arm.joint_names)}
    cols.update({c: v for c, v in zip(POSE, np.concatenate([xyz, quat], 1).T, strict=True)})
    src = write_csv(tmp_path / "m.csv", cols)
    for length, ok in ((repr(arm.scale), True), ("1.0", False)):
        measured = tmp_path / f"measured-{ok}.parquet"
        code, _, err = cli(
            capsys, "gen-data", "--measurements", str(src), "--arm-length", length, "--out", str(measured)
        )
        assert code == 0, err
        out = tmp_path / f"tuned-{ok}.pt"
        code, _, err = cli(
            capsys, "train", "--data", str(measured), "--init-from", str(nominal), "--epochs", "1", "--out", str(out)
        )
        if ok:
            assert code == 0, err
            from dcmik_cli.learning.checkpoint import load_checkpoint

            assert load_checkpoint(out).arm.kind == "measured"
        else:
            assert code == 2 and "--arm-length" in err and not out.exists()
