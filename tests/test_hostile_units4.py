"""Hostile input, fourth probe: measurements and datasets in the wrong units or degenerate, read by every
command that reads them (``gen-data --measurements``, ``calibrate``, ``train --prior``).

Before: a constant joint column became a joint with lower = upper, a constant extra column a zero-width
joint; millimetres became a 983 m arm; ``--arm-length 0.01`` was taken for points 0.98 m out;
``--samples 5`` was ignored (every row written); ``--lower 3 --upper -3`` was reported as a row outside
the limits; ``train --prior`` trained on degrees (a 495 mm validation error) or millimetres. Each is now
one line, exit status 2, nothing written.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pytest
import torch
from cli_run import dcmik_in_process
from test_urdf import UNSEEN_URDF

from dcmik_cli.data.measurements import Measurements, read_measurements, write_measured_dataset
from dcmik_cli.errors import DcmikError
from dcmik_cli.geometry.arms import urdf_arm_from_text
from dcmik_cli.geometry.arms.measured import measured_arm
from dcmik_cli.geometry.units import matrix_to_quat, poses_from_metres

EE = "tool"
ARM = urdf_arm_from_text(UNSEEN_URDF, ee_link=EE)
POSE = ("x", "y", "z", "qx", "qy", "qz", "qw")


def _columns(n: int = 200) -> dict[str, np.ndarray]:
    """Measurements of the unseen URDF's arm (its own kinematics: metres, radians, x, y, z, w)."""
    q = ARM.sample_joints(n, np.random.default_rng(0))
    with torch.no_grad():
        R, p = ARM.end_effector(torch.from_numpy(q))
    pose = np.concatenate([p.numpy() * ARM.scale, matrix_to_quat(R.numpy())], 1)
    cols = {name: q[:, j] for j, name in enumerate(ARM.joint_names)}
    cols.update({c: pose[:, k] for k, c in enumerate(POSE)})
    return cols


def _csv(tmp_path: Path, name: str, cols: dict[str, np.ndarray]) -> Path:
    path = tmp_path / "in" / name
    path.parent.mkdir(exist_ok=True)
    pacsv.write_csv(pa.table(cols), path)
    return path


def _refused(capsys: pytest.CaptureFixture[str], out: Path, *args: str) -> str:
    code, stdout, err = dcmik_in_process(capsys, *args)
    assert code == 2 and stdout.strip() == "", (code, stdout, err[-2000:])
    assert len(err.strip().splitlines()) == 1 and err.startswith("error: ") and "Traceback" not in err, err
    assert not out.exists() and not list(out.parent.glob("*.tmp*")), "nothing written"
    return err


def _degenerate(case: str) -> tuple[dict[str, np.ndarray], tuple[str, ...]]:
    cols = _columns()
    if case == "constant joint":
        cols["j2"] = np.full(len(cols["j2"]), 0.3)
        return cols, ("column j2 is 0.3 in every row", "never moves")
    if case == "constant extra column":  # a gripper's state, say: taken for a joint
        cols = {"gripper": np.zeros(len(cols["x"])), **cols}
        return cols, ("column gripper is 0 in every row",)
    if case == "millimetres":
        for c in POSE[:3]:
            cols[c] = cols[c] * 1000
        return cols, ("from the base, beyond any arm's 20 m", "metres")
    raise AssertionError(case)


DEGENERATE = ["constant joint", "constant extra column", "millimetres"]


@pytest.mark.parametrize("case", DEGENERATE)
def test_degenerate_measurements_are_refused_by_gen_data(
    case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cols, words = _degenerate(case)
    src = _csv(tmp_path, "m.csv", cols)
    out = tmp_path / "out" / "d.parquet"
    out.parent.mkdir()
    err = _refused(capsys, out, "gen-data", "--measurements", str(src), "--out", str(out))
    assert "--measurements" in err and all(w in err for w in words), err


@pytest.mark.parametrize("case", DEGENERATE)
def test_every_reader_of_measurements_refuses_them(case: str, tmp_path: Path) -> None:
    """The class: the one reader every command takes its measurements from (gen-data's, calibrate's)."""
    cols, words = _degenerate(case)
    src = _csv(tmp_path, "m.csv", cols)
    for arm_length in (None, 1.0):  # gen-data's default; calibrate's (poses kept in metres)
        with pytest.raises(DcmikError) as info:
            read_measurements(src, arm_length=arm_length)
        assert all(w in str(info.value) for w in words), str(info.value)


@pytest.mark.parametrize("case", DEGENERATE)
def test_calibrate_refuses_them_too(case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cols, words = _degenerate(case)
    src = _csv(tmp_path, "m.csv", cols)
    urdf = tmp_path / "in" / "nominal.urdf"
    urdf.write_text(UNSEEN_URDF)
    out = tmp_path / "out" / "cal.urdf"
    out.parent.mkdir()
    err = _refused(
        capsys, out, "calibrate", "--urdf", str(urdf), "--ee-link", EE, "--measurements", str(src), "--out", str(out)
    )
    assert all(w in err for w in words), err


@pytest.mark.parametrize(
    ("flags", "words"),
    [
        (("--arm-length", "0.01"), ("--arm-length is 0.01 m, but the farthest measured point",)),
        (("--arm-length", "850"), ("--arm-length is 850 m",)),  # millimetres
        (("--samples", "5"), ("--samples does not apply to --measurements",)),
        (("--seed", "3"), ("--seed does not apply to --measurements",)),
        (("--samples", "20000", "--seed", "0"), ("--samples and --seed do not apply",)),  # the defaults, typed
        (("--lower", "3", "--upper", "-3"), ("--lower 3 is above --upper -3 for joint",)),
        (("--lower", "0,0,0,0,0", "--upper", "1,1,-1,1,1"), ("--lower 0 is above --upper -1 for joint j3",)),
    ],
)
def test_gen_data_flags_that_do_not_fit_the_measurements_are_refused(
    flags: tuple[str, ...], words: tuple[str, ...], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    src = _csv(tmp_path, "m.csv", _columns())
    out = tmp_path / "out" / "d.parquet"
    out.parent.mkdir()
    err = _refused(capsys, out, "gen-data", "--measurements", str(src), *flags, "--out", str(out))
    assert all(w in err for w in words), err


def test_an_arm_length_near_the_reach_is_taken(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Not a toy bound: a length under the farthest point (the prior's own 0.6 of test_residual) is a scale."""
    src = _csv(tmp_path, "m.csv", _columns())
    farthest = float(np.linalg.norm(np.stack([_columns()[c] for c in POSE[:3]], 1), axis=1).max())
    for length in (farthest * 0.6, farthest, farthest * 5):
        out = tmp_path / f"d{length:.3f}.parquet"
        code, _, err = dcmik_in_process(
            capsys, "gen-data", "--measurements", str(src), "--arm-length", f"{length:.6f}", "--out", str(out)
        )
        assert code == 0 and out.exists(), err


# --- train --prior: the data in the prior's units --------------------------------------------------------


def _dataset(tmp_path: Path, name: str, q: np.ndarray, xyz_m: np.ndarray, quat: np.ndarray) -> Path:
    """A measured dataset written as gen-data writes one, whatever its units (an older dcmik's, or a
    small arm's in millimetres, which gen-data's bound does not catch)."""
    lo, hi = q.min(axis=0), q.max(axis=0)
    scale = float(np.linalg.norm(xyz_m, axis=1).max())
    arm = measured_arm(list(ARM.joint_names), lo, hi, scale, label=name)
    pose, _ = poses_from_metres(arm, xyz_m, quat, name)
    out = tmp_path / f"{name}.parquet"
    write_measured_dataset(Measurements(arm=arm, q=q, pose=pose, source=name), out)
    return out


@pytest.mark.parametrize(
    ("case", "words"),
    [
        ("degrees", ("outside --prior's limits", "radians expected, not degrees")),
        ("millimetres", ("beyond --prior's reach", "metres")),
        ("metres and radians", ()),
    ],
)
def test_train_prior_refuses_data_in_other_units(
    case: str, words: tuple[str, ...], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cols = _columns(300)
    q = np.stack([cols[n] for n in ARM.joint_names], 1)
    xyz, quat = np.stack([cols[c] for c in POSE[:3]], 1), np.stack([cols[c] for c in POSE[3:]], 1)
    if case == "degrees":
        q = np.degrees(q)
    elif case == "millimetres":
        xyz = xyz * 1000
    data = _dataset(tmp_path, case.replace(" ", "_"), q, xyz, quat)
    prior = tmp_path / "nominal.urdf"
    prior.write_text(UNSEEN_URDF)
    out = tmp_path / "out" / "r.pt"
    out.parent.mkdir()
    args = ["train", "--data", str(data), "--prior", str(prior), "--prior-ee-link", EE, "--epochs", "1"]
    args += ["--blocks", "2", "--cells", "1", "--out", str(out)]
    if not words:
        code, _, err = dcmik_in_process(capsys, *args)
        assert code == 0 and out.exists(), err
        return
    err = _refused(capsys, out, *args)
    assert "--data" in err and all(w in err for w in words), err
