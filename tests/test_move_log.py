"""``dcmik solve --plant ... --measurements-out FILE.csv`` (docs/design.md §2.5, §6.6): every move of the
plant appended as a measurement, read back by ``calibrate`` and ``gen-data --measurements``; bad logs refused
before any work."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from cli_run import dcmik_in_process as cli

from dcmik_cli.data.measurements import read_measurements

OFFSET = [0.004, -0.003, 0.005, 0.002, -0.004, 0.003, 0.002]  # rad: the "real" Panda's joint zeros

PLANT = f"""
from pathlib import Path
import numpy as np
import torch
from dcmik_cli.geometry.arms import urdf_arm
from dcmik_cli.geometry.units import pose9_to_metres

ARM = urdf_arm("franka_panda/panda.urdf", ee_link="panda_hand")
LOG = Path(__file__).with_suffix(".count")

def real(q):
    with LOG.open("a") as f:
        f.write(f"{{len(q)}}\\n")
    pose = ARM.forward_kinematics(torch.from_numpy(q + np.array({OFFSET}))).numpy()
    xyz, quat = pose9_to_metres(ARM, pose)
    return np.concatenate([xyz, quat], 1)
"""


@pytest.fixture
def plant(tmp_path: Path) -> Path:
    path = tmp_path / "real_panda.py"
    path.write_text(PLANT)
    return path


def _rows(path: Path) -> int:
    return sum(int(n) for n in path.with_suffix(".count").read_text().split())


def test_every_move_is_a_measurement_that_calibrate_reads(
    plant: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log, out = tmp_path / "moves.csv", tmp_path / "s.parquet"
    base = ["solve", "--urdf", "franka_panda/panda.urdf", "--ee-link", "panda_hand", "--method", "exact"]
    args = [*base, "--plant", f"{plant}:real", "--pos-tol-m", "1e-4", "--rot-tol", "1e-3"]
    args += ["--out", str(out), "--measurements-out", str(log)]
    code, _, err = cli(capsys, *args, "--random", "40", "--seed", "1")
    assert code == 0, err
    first = read_measurements(log)
    assert len(first) == _rows(plant)  # every row the plant was asked for, the random targets' too
    code, _, err = cli(capsys, *args, "--random", "40", "--seed", "2")
    assert code == 0, err
    moves = read_measurements(log)  # appended: the first run's rows kept, in order
    assert len(moves) == _rows(plant) and np.array_equal(moves.q[: len(first)], first.q)
    # the log is the plant's truth: each row's pose is the plant's pose of its joints
    import torch

    from dcmik_cli.geometry.arms import urdf_arm

    arm = urdf_arm("franka_panda/panda.urdf", ee_link="panda_hand")
    with torch.no_grad():
        truth = arm.forward_kinematics(torch.from_numpy(moves.q + np.array(OFFSET))).numpy()
    assert np.allclose(moves.pose[:, :3] * moves.arm.scale, truth[:, :3] * arm.scale, atol=1e-9)  # metres
    assert np.allclose(moves.pose[:, 3:], truth[:, 3:], atol=1e-9)
    # ... which calibrate turns into a URDF nearer the plant than the nominal one
    cal, report = tmp_path / "cal.urdf", tmp_path / "cal.json"
    code, _, err = cli(
        capsys,
        "calibrate",
        "--urdf",
        "franka_panda/panda.urdf",
        "--ee-link",
        "panda_hand",
        "--measurements",
        str(log),
        "--out",
        str(cal),
        "--report",
        str(report),
    )
    assert code == 0, err
    r = json.loads(report.read_text())
    assert r["holdout_after"]["pos_median_mm"] < 0.2 * r["holdout_before"]["pos_median_mm"]
    code, _, err = cli(capsys, "gen-data", "--measurements", str(log), "--out", str(tmp_path / "d.parquet"))
    assert code == 0, err


def test_a_bad_move_log_is_refused_before_any_move(
    plant: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "s.parquet"
    base = ["solve", "--urdf", "franka_panda/panda.urdf", "--ee-link", "panda_hand", "--method", "exact"]
    other = tmp_path / "other.csv"
    other.write_text("a,b,x,y,z,qx,qy,qz,qw\n0,0,0,0,0,0,0,0,1\n")
    for log, extra, fragment in (
        (tmp_path / "m.parquet", ["--plant", f"{plant}:real"], "a move log is a .csv"),
        (other, ["--plant", f"{plant}:real"], "exists with other columns"),
        (tmp_path / "m.csv", [], "give --plant"),
    ):
        before = other.read_text()
        code, _, err = cli(capsys, *base, *extra, "--random", "3", "--out", str(out), "--measurements-out", str(log))
        assert code == 2 and fragment in err and err.count("\n") == 1, err
        assert not out.exists() and other.read_text() == before
        assert not plant.with_suffix(".count").exists()  # nothing was moved


WRONG = """
import numpy as np
import torch
from dcmik_cli.geometry.arms import urdf_arm
from dcmik_cli.geometry.units import pose9_to_metres

ARM = urdf_arm("franka_panda/panda.urdf", ee_link="panda_hand")

def mirrored(q):  # not the URDF's arm at all: every joint turns the other way, in reverse order
    pose = ARM.forward_kinematics(torch.from_numpy(np.ascontiguousarray(q[:, ::-1]))).numpy()
    xyz, quat = pose9_to_metres(ARM, pose)
    return np.concatenate([xyz, quat], 1)
"""


def test_a_badly_wrong_model_runs_out_of_moves_and_says_so(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import pyarrow.parquet as pq

    from dcmik_cli.data.datasets import read_meta

    wrong = tmp_path / "wrong.py"
    wrong.write_text(WRONG)
    out = tmp_path / "s.parquet"
    args = ["solve", "--urdf", "franka_panda/panda.urdf", "--ee-link", "panda_hand", "--method", "exact"]
    args += [
        "--plant",
        f"{wrong}:mirrored",
        "--random",
        "6",
        "--max-moves",
        "3",
        "--iterations",
        "60",
        "--out",
        str(out),
    ]
    code, stdout, err = cli(capsys, *args)
    assert code == 0, err
    table = pq.read_table(out)
    off = table.column("out_of_moves").to_numpy(zero_copy_only=False)
    queries = table.column("plant_queries").to_numpy()
    converged = table.column("converged").to_numpy(zero_copy_only=False)
    assert off.any() and not converged[off].any() and (queries[off] == 3).all()  # stopped at --max-moves
    meta = read_meta(out)
    assert meta is not None and meta["out_of_moves"] == int(off.sum()) and meta["plant_policy"] == "model-first"
    assert "out of moves" in stdout
