"""``dcmik calibrate`` (issue 20): recovery of seeded origin and offset errors from noise-free data,
the calibrated URDF read by PyBullet and yourdfpy against dcmik's kinematics, combinations the data
cannot see left nominal, the text left alone outside the changed origins, and every bad input (one
line, exit 2, nothing written)."""

from __future__ import annotations

import difflib
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pytest
import torch
from cli_run import dcmik_in_process as cli
from test_urdf import UNSEEN_URDF, pybullet_direct_poses, yourdfpy_poses

from dcmik_cli.calibration.calibrate import (
    CalibrationConfig,
    MeasuredPoses,
    calibrated_urdf,
    calibration_chain,
    rewrite_origins,
)
from dcmik_cli.calibration.fit import fit
from dcmik_cli.errors import DcmikError
from dcmik_cli.geometry.arms import urdf_arm, urdf_arm_from_text
from dcmik_cli.geometry.units import axes_to_rotation, matrix_to_quat

EE = "tool"
JOINTS = ["j1", "j2", "j3", "j4", "j5"]
OFFSETS = {"j1": 0.004, "j2": -0.006, "j3": 0.003, "j4": 0.0015, "j5": -0.005}  # rad (j4: prismatic, m)


def perturbed(text: str, seed: int = 5) -> str:
    """The "real" arm: every origin on the path base_link -> tool moved 1-3 mm and turned 0.1-0.3°
    (written with ElementTree, independently of dcmik's own origin rewriting)."""
    rng = np.random.default_rng(seed)
    root = ET.fromstring(text)
    path = {"j1", "j2", "f_mid", "j3", "j4", "j5", "f_tool"}
    for joint in root.iter("joint"):
        if joint.get("name") not in path:
            continue
        origin = joint.find("origin")
        xyz = np.array([float(v) for v in origin.get("xyz", "0 0 0").split()])
        rpy = np.array([float(v) for v in origin.get("rpy", "0 0 0").split()])
        xyz = xyz + rng.uniform(1e-3, 3e-3) * rng.normal(size=3) / np.sqrt(3)
        rpy = rpy + np.deg2rad(rng.uniform(0.1, 0.3)) * rng.normal(size=3) / np.sqrt(3)
        origin.set("xyz", " ".join(repr(float(v)) for v in xyz))
        origin.set("rpy", " ".join(repr(float(v)) for v in rpy))
    return ET.tostring(root, encoding="unicode")


def measure_rows(real_file: Path, q: np.ndarray) -> np.ndarray:
    """PyBullet's poses (metres, x, y, z, qx, qy, qz, qw) of the real arm at q plus its zero offsets."""
    shifted = q + np.array([OFFSETS[j] for j in JOINTS])
    pose = pybullet_direct_poses(str(real_file), JOINTS, EE, 1.0, shifted)
    return np.concatenate([pose[:, :3], matrix_to_quat(axes_to_rotation(pose))], 1)


def write_measurements(path: Path, q: np.ndarray, pose: np.ndarray, names: list[str] | None = None) -> Path:
    cols = {name: q[:, j] for j, name in enumerate(names or JOINTS)}
    cols.update({c: pose[:, k] for k, c in enumerate(("x", "y", "z", "qx", "qy", "qz", "qw"))})
    pacsv.write_csv(pa.table(cols), path)
    return path


@pytest.fixture(scope="module")
def case(tmp_path_factory: pytest.TempPathFactory) -> dict:
    folder = tmp_path_factory.mktemp("calibrate")
    nominal = folder / "nominal.urdf"
    nominal.write_text(UNSEEN_URDF)
    real = folder / "real.urdf"
    real.write_text(perturbed(UNSEEN_URDF))
    arm = urdf_arm(nominal, ee_link=EE)
    rng = np.random.default_rng(0)
    q = arm.sample_joints(400, rng)
    measurements = write_measurements(folder / "m.csv", q, measure_rows(real, q))
    return {"folder": folder, "nominal": nominal, "real": real, "arm": arm, "measurements": measurements}


@pytest.fixture(scope="module")
def calibrated(case: dict, tmp_path_factory: pytest.TempPathFactory) -> dict:
    import json

    from dcmik_cli.cli.app import main  # capsys is function-scoped: the module's one run is called directly

    out = case["folder"] / "cal.urdf"
    report = case["folder"] / "cal.json"
    args = ["calibrate", "--urdf", str(case["nominal"]), "--ee-link", EE, "--measurements", str(case["measurements"])]
    try:
        main([*args, "--out", str(out), "--report", str(report)])
    except SystemExit as exc:
        assert not exc.code
    return {"out": out, "report": json.loads(report.read_text())}


def test_recovers_seeded_origin_and_offset_errors(case: dict, calibrated: dict) -> None:
    """Noise-free measurements: the calibrated URDF, read by dcmik, is the real arm to 1e-6 m and rad
    on configurations it never saw; the nominal one was millimetres off."""
    cal = urdf_arm(calibrated["out"], ee_link=EE)
    q = case["arm"].sample_joints(200, np.random.default_rng(99))
    truth = measure_rows(case["real"], q)
    with torch.no_grad():
        R, p = cal.end_effector(torch.from_numpy(q))
        _R0, p0 = case["arm"].end_effector(torch.from_numpy(q))
    from dcmik_cli.geometry.units import quat_to_matrix

    R_true = quat_to_matrix(truth[:, 3:])
    pos = np.linalg.norm(p.numpy() * cal.scale - truth[:, :3], axis=1)
    rot = np.abs(R.numpy() - R_true).max(axis=(1, 2))
    pos0 = np.linalg.norm(p0.numpy() * case["arm"].scale - truth[:, :3], axis=1)
    print(f"nominal {pos0.max() * 1e3:.3f} mm -> calibrated {pos.max():.2e} m, {rot.max():.2e}")
    assert pos0.max() > 2e-3
    assert pos.max() < 1e-6 and rot.max() < 1e-6
    r = calibrated["report"]
    assert r["holdout_before"]["pos_median_mm"] > 1.0
    assert r["holdout_after"]["pos_p95_mm"] < 1e-3 and r["holdout_after"]["rot_p95_rad"] < 1e-6
    assert r["geometric_parameters"] == 6 * 7 and r["tool"] is True  # j1 f_mid j2 j3 j4 j5 f_tool
    assert r["moved"][0]["unit"] in ("m", "rad")


def test_calibrated_urdf_readers_agree(case: dict, calibrated: dict) -> None:
    """PyBullet and yourdfpy read the calibrated file as dcmik's kinematics do."""
    cal = urdf_arm(calibrated["out"], ee_link=EE)
    q = cal.sample_joints(50, np.random.default_rng(3))
    with torch.no_grad():
        ours = cal.forward_kinematics(torch.from_numpy(q)).numpy()
    pb = pybullet_direct_poses(str(calibrated["out"]), JOINTS, EE, cal.scale, q)
    yd = yourdfpy_poses(str(calibrated["out"]), JOINTS, "base_link", EE, cal.scale, q)
    assert np.abs(ours - pb).max() < 1e-6
    assert np.abs(ours - yd).max() < 1e-9


def test_text_changes_only_on_the_path_origins(case: dict, calibrated: dict) -> None:
    before = case["nominal"].read_text().splitlines()
    after = calibrated["out"].read_text().splitlines()
    assert len(before) == len(after)
    changed = [a for b, a in zip(before, after, strict=True) if a != b]
    assert changed and all(line.strip().startswith("<origin") for line in changed)
    assert len(changed) == 7  # the seven origins of the path; the side branch and its mount untouched
    diff = "".join(difflib.unified_diff(before, after))
    assert "sensor_mount" not in diff and "side_fixed" not in diff


def test_nominal_data_writes_the_input_unchanged(
    case: dict, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Measurements of the nominal arm itself: nothing moves, the output is the input byte for byte."""
    arm = case["arm"]
    q = arm.sample_joints(100, np.random.default_rng(4))
    with torch.no_grad():
        R, p = arm.end_effector(torch.from_numpy(q))
    pose = np.concatenate([p.numpy() * arm.scale, matrix_to_quat(R.numpy())], 1)
    m = write_measurements(tmp_path / "m.csv", q, pose)
    out = tmp_path / "same.urdf"
    code, _, err = cli(
        capsys,
        "calibrate",
        "--urdf",
        str(case["nominal"]),
        "--ee-link",
        EE,
        "--measurements",
        str(m),
        "--out",
        str(out),
    )
    assert code == 0, err
    assert out.read_text() == case["nominal"].read_text()


def test_what_the_data_cannot_see_stays_nominal(case: dict) -> None:
    """The fitted parameters have no component in the null space of the data's Jacobian (at nominal, so
    to first order in the errors): a shift along a revolute axis traded with the next origin, say, is
    left at its nominal value, whatever the truth's component there."""
    chain = calibration_chain(UNSEEN_URDF, EE, None, "unseen")
    arm = case["arm"]
    q = torch.from_numpy(arm.sample_joints(60, np.random.default_rng(8)))
    truth = torch.from_numpy(np.random.default_rng(9).normal(0, 2e-4, chain.n_params))
    with torch.no_grad():
        R, p = chain.end_effector(truth, q)
    data = MeasuredPoses(q.numpy(), R.numpy(), p.numpy())
    result = fit(chain, data, CalibrationConfig(holdout=0.2, terms="geometric"))

    def f(theta: torch.Tensor) -> torch.Tensor:
        R, p = chain.end_effector(theta, q)
        return torch.cat([p.reshape(-1), R.reshape(-1)])

    J = torch.func.jacrev(f)(torch.zeros(chain.n_params, dtype=torch.float64))
    prior = torch.from_numpy(result.prior[: chain.n_params])
    _, S, Vh = torch.linalg.svd(J * prior, full_matrices=True)  # in the prior's units, as the fit
    null = Vh[int((1e-8 * S[0] < S).sum()) :]
    assert len(null) >= 6  # this arm has unidentifiable combinations
    fitted, seeded = null @ (torch.from_numpy(result.geometry) / prior), null @ (truth / prior)
    print(f"null-space components: fitted {float(fitted.abs().max()):.3g}, truth {float(seeded.abs().max()):.3g}")
    assert float(fitted.abs().max()) < 1e-2 * float(seeded.abs().max())


def test_rewrite_adds_an_origin_where_a_joint_had_none() -> None:
    text = UNSEEN_URDF.replace('<origin xyz="0.08 0 0.03"/>', "")
    new = rewrite_origins(text, {"j5": (np.array([0.1, 0.0, 0.0]), np.array([0.0, 0.0, 0.5]))})
    arm = urdf_arm_from_text(new, ee_link=EE)
    assert '<origin xyz="0.1 0.0 0.0" rpy="0.0 0.0 0.5"/>' in new and arm.dof == 5


def test_commented_joint_is_not_rewritten() -> None:
    text = UNSEEN_URDF.replace("<robot", '<!-- <joint name="j5"> <origin xyz="9 9 9"/> </joint> -->\n<robot', 1)
    new = rewrite_origins(text, {"j5": (np.array([0.1, 0.0, 0.0]), np.array([0.0, 0.0, 0.5]))})
    assert '<origin xyz="9 9 9"/>' in new


# --- bad input: one line, exit 2, nothing written --------------------------------------------------
def _bad(capsys: pytest.CaptureFixture[str], out: Path, *args: str) -> str:
    code, _, err = cli(capsys, "calibrate", *args, "--out", str(out))
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1 and err.startswith("error: "), err
    assert not out.exists()
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]  # no temporary left
    return err


def test_bad_inputs(case: dict, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    nominal, m = str(case["nominal"]), str(case["measurements"])
    q = case["arm"].sample_joints(40, np.random.default_rng(3))
    pose = np.tile([0.1, 0.0, 0.3, 0.0, 0.0, 0.0, 1.0], (40, 1))
    out = tmp_path / "out" / "cal.urdf"
    out.parent.mkdir()
    base = ("--urdf", nominal, "--ee-link", EE)
    # joint columns that are not the path's joints
    wrong = write_measurements(tmp_path / "wrong.csv", q, pose, ["j1", "j2", "j3", "j4", "elbow"])
    err = _bad(capsys, out, *base, "--measurements", str(wrong))
    assert "no column for joint j5" in err and "elbow" in err
    fewer = write_measurements(tmp_path / "fewer.csv", q[:, :4], pose, ["j1", "j2", "j3", "j4"])
    assert "no column for joint j5" in _bad(capsys, out, *base, "--measurements", str(fewer))
    # too few rows for the parameters
    few = write_measurements(tmp_path / "few.csv", q[:12], pose[:12])
    assert "needs at least" in _bad(capsys, out, *base, "--measurements", str(few))
    # a broken measurement file
    bad_pose = pose.copy()
    bad_pose[3, 0] = np.nan
    _bad(capsys, out, *base, "--measurements", str(write_measurements(tmp_path / "nan.csv", q, bad_pose)))
    bad_pose = pose.copy()
    bad_pose[5, 3:] = [0.5, 0.5, 0.5, 0.0]  # a quaternion of norm 0.87
    assert "quaternion" in _bad(
        capsys, out, *base, "--measurements", str(write_measurements(tmp_path / "q.csv", q, bad_pose))
    )
    _bad(capsys, out, *base, "--measurements", str(tmp_path / "missing.csv"))
    (tmp_path / "m.txt").write_text("x")
    assert "extension" in _bad(capsys, out, *base, "--measurements", str(tmp_path / "m.txt"))
    # URDF problems
    (tmp_path / "broken.urdf").write_text("<robot name='x'><link name='a'>")
    _bad(capsys, out, "--urdf", str(tmp_path / "broken.urdf"), "--measurements", m)
    assert "unknown --ee-link" in _bad(capsys, out, "--urdf", nominal, "--ee-link", "nope", "--measurements", m)
    _bad(capsys, out, "--urdf", str(tmp_path / "nope.urdf"), "--measurements", m)
    # settings
    assert "--holdout" in _bad(capsys, out, *base, "--measurements", m, "--holdout", "1.5")
    assert "--pos-sigma" in _bad(capsys, out, *base, "--measurements", m, "--pos-sigma", "0")
    assert "--iterations" in _bad(capsys, out, *base, "--measurements", m, "--iterations", "0")


def test_out_over_an_input_is_refused(case: dict, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    nominal = tmp_path / "n.urdf"
    nominal.write_text(UNSEEN_URDF)
    code, _, err = cli(
        capsys,
        "calibrate",
        "--urdf",
        str(nominal),
        "--ee-link",
        EE,
        "--measurements",
        str(case["measurements"]),
        "--out",
        str(nominal),
    )
    assert code == 2 and "same file" in err
    assert nominal.read_text() == UNSEEN_URDF


def test_library_refuses_too_few_rows() -> None:
    chain = calibration_chain(UNSEEN_URDF, EE, None, "unseen")
    data = MeasuredPoses(np.zeros((3, 5)), np.tile(np.eye(3), (3, 1, 1)), np.zeros((3, 3)))
    with pytest.raises(DcmikError, match="needs at least"):
        fit(chain, data)


def test_calibrated_urdf_round_trips_the_fit() -> None:
    """The written text reproduces the chain at the fitted parameters (the write is self-checked)."""
    chain = calibration_chain(UNSEEN_URDF, EE, None, "unseen")
    rng = np.random.default_rng(1)
    q = torch.from_numpy(urdf_arm_from_text(UNSEEN_URDF, ee_link=EE).sample_joints(80, rng))
    truth = torch.from_numpy(rng.normal(0, 1e-3, chain.n_params))
    with torch.no_grad():
        R, p = chain.end_effector(truth, q)
    result = fit(chain, MeasuredPoses(q.numpy(), R.numpy(), p.numpy()), CalibrationConfig(terms="geometric"))
    arm = urdf_arm_from_text(calibrated_urdf(chain, result.geometry), ee_link=EE)
    with torch.no_grad():
        R2, p2 = arm.end_effector(q)
    assert float((p2 * arm.scale - p).abs().max()) < 1e-6 and float((R2 - R).abs().max()) < 1e-6
