"""``dcmik calibrate`` with the joints' physics: the gravity torque against PyBullet's inverse dynamics,
the fit's Jacobian against forward-mode autograd of its residuals, seeded transmission, compliance,
coupled and payload terms recovered from noise-free PyBullet measurements, the calibrated arm's JSON
read back by every command (``--plant``, ``--urdf``, ``--prior``), and the hostile inputs of the
measurement files (degrees, millimetres, w-first quaternions, a joint that never moves, one row a
million times, an ``--out`` over the installed URDF)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pytest
import torch
from cli_run import dcmik_in_process as cli

from dcmik_cli.calibration.calibrate import CalibrationConfig, calibration_chain, read_measured_poses, rotation_residual
from dcmik_cli.calibration.fit import physical_model
from dcmik_cli.geometry.arms import resolve_urdf_path, urdf_arm
from dcmik_cli.geometry.joint_terms import gravity_torque, mass_model
from dcmik_cli.solving.plants import plant_from_spec

PANDA = "franka_panda/panda.urdf"
EE = "panda_hand"
COLUMNS = ("x", "y", "z", "qx", "qy", "qz", "qw")
COMPLIANCE = [1.5e-4, 1e-4, 2e-4, 1.2e-4, 3e-4, 2e-4, 1e-4]
PAYLOAD = {"mass": 1.5, "centre": [0.01, -0.02, 0.08]}
TRUTH = {
    "urdf": PANDA,
    "ee_link": EE,
    "transmission": {
        "panda_joint1": [[1, 0.0012, 0.4], [2, 0.0006, 2.0]],
        "panda_joint2": [[1, 0.0008, -1.0]],
        "panda_joint4": [[2, 0.0010, 0.7]],
        "panda_joint6": [[1, 0.0015, 2.5]],
    },
    "coupled": {"panda_joint3": [["panda_joint2", 1, 0.0009, 0.3]]},
    "compliance": {f"panda_joint{k + 1}": c for k, c in enumerate(COMPLIANCE)},
    "payload": PAYLOAD,
}


def write_rows(path: Path, names: tuple[str, ...], q: np.ndarray, pose: np.ndarray) -> Path:
    cols = {n: q[:, j] for j, n in enumerate(names)}
    cols.update({c: pose[:, k] for k, c in enumerate(COLUMNS)})
    pacsv.write_csv(pa.table(cols), path)
    return path


@pytest.fixture(scope="module")
def case(tmp_path_factory: pytest.TempPathFactory) -> dict:
    folder = tmp_path_factory.mktemp("physics")
    truth = folder / "truth.json"
    truth.write_text(json.dumps(TRUTH))
    arm = urdf_arm(PANDA, ee_link=EE)
    q = arm.sample_joints(260, np.random.default_rng(0))
    with plant_from_spec(str(truth), arm, EE) as plant:
        pose = np.asarray(plant.measure_metres(q))
    m = write_rows(folder / "m.csv", arm.joint_names, q, pose)
    return {"folder": folder, "truth": truth, "arm": arm, "q": q, "pose": pose, "measurements": m}


def test_gravity_torque_is_pybullets_inverse_dynamics(case: dict, tmp_path: Path) -> None:
    """The torque from the URDF's inertias (fingers past the hand included) equals PyBullet's at rest."""
    arm = case["arm"]
    spec = tmp_path / "c.json"
    spec.write_text(json.dumps({"urdf": PANDA, "compliance": 1e-4}))
    q = case["q"][:20]
    with plant_from_spec(str(spec), arm, EE) as plant:
        want = plant.gravity_torque(q)
    model = mass_model(arm.urdf, arm.base_link, arm.ee_link)
    R, p = arm.frames(torch.from_numpy(q))
    got = gravity_torque(model, R[:, :-1], p[:, :-1]).numpy()
    assert np.abs(want).max() > 10.0
    assert np.abs(got - want).max() < 1e-9


def test_fit_jacobian_against_autograd(case: dict) -> None:
    chain = calibration_chain(resolve_urdf_path(PANDA).read_text(), EE, None, "panda")
    model = physical_model(chain, 2)
    data = read_measured_poses(case["measurements"], chain).take(np.arange(30))
    rng = np.random.default_rng(1)
    theta = torch.from_numpy(rng.normal(0, 1e-3, model.layout.size))
    s = model.layout.slices
    theta[s["compliance"]] = 1e-4
    theta[s["payload_mass"]] = 1.0
    q, R_m, p_m = (torch.from_numpy(a) for a in (data.q, data.R, data.p))
    config = CalibrationConfig()

    def rows(t: torch.Tensor) -> torch.Tensor:
        R, p = model.pose(t, q)
        return torch.cat([(p - p_m) / config.pos_sigma, rotation_residual(R, R_m) / config.rot_sigma], 1).reshape(-1)

    want = torch.func.jacfwd(rows)(theta).numpy()
    got = model.jacobian(theta, q, R_m, p_m, config, True)
    for name in ("transmission", "coupled", "compliance", "payload_mass", "payload_moment"):
        scale = np.abs(want[:, s[name]]).max()
        assert np.abs(got[:, s[name]] - want[:, s[name]]).max() < 1e-9 * scale, name
    # the geometry: exact but for the gravity torque's dependence on it (compliance x millimetres)
    g = s["geometry"]
    assert np.abs(got[:, g] - want[:, g]).max() < 0.02 * np.abs(want[:, g]).max()


@pytest.fixture(scope="module")
def cal_json(case: dict) -> Path:
    from dcmik_cli.cli.app import main

    out = case["folder"] / "out" / "cal.json"
    out.parent.mkdir()
    try:
        main(
            [
                "calibrate", "--urdf", PANDA, "--ee-link", EE, "--measurements", str(case["measurements"]),
                "--harmonics", "2", "--out", str(out), "--report", str(case["folder"] / "report.json"),
            ]
        )  # fmt: skip
    except SystemExit as exc:
        assert not exc.code
    return out


def test_seeded_terms_are_recovered_from_noise_free_data(case: dict, cal_json: Path) -> None:
    """The noise-free PyBullet measurements of the seeded plant: every seeded term group is kept, each
    term recovered, the geometry left nominal, the held-out error at the micrometre."""
    spec = json.loads(cal_json.read_text())
    r = spec["calibration"]
    assert set(r["terms_kept"]) >= {"compliance", "payload", "harmonic 1", "harmonic 2", "coupled"}, r["stages"]
    assert r["holdout_geometric"]["pos_median_mm"] > 0.3  # a URDF alone cannot follow these errors
    assert r["holdout_after"]["pos_p95_mm"] < 2e-3 and r["holdout_after"]["rot_p95_rad"] < 1e-5
    compliance = [spec["compliance"].get(f"panda_joint{k + 1}", 0.0) for k in range(7)]
    # joint 1 turns about the vertical: gravity never loads it, its compliance is unobservable and stays 0
    assert abs(compliance[0]) < 1e-8
    assert np.allclose(compliance[1:], COMPLIANCE[1:], rtol=0.02)
    assert abs(spec["payload"]["mass"] - PAYLOAD["mass"]) < 0.05 * PAYLOAD["mass"]
    assert np.abs(np.array(spec["payload"]["centre"]) - PAYLOAD["centre"]).max() < 5e-3
    amp = {n: {int(t[0]): t[1] for t in ts} for n, ts in spec["transmission"].items()}
    for joint, ts in TRUTH["transmission"].items():
        for n, a, _phase in ts:
            assert abs(amp[joint][n] - a) < 2e-5, (joint, n)
    coupled = {(j, t[0], t[1]): t[2] for j, ts in spec["coupled"].items() for t in ts}
    assert abs(coupled[("panda_joint3", "panda_joint2", 1)] - 0.0009) < 2e-5
    # the geometry stays nominal: nothing absorbed into the origins
    geo = urdf_arm(cal_json.parent / "cal.urdf", ee_link=EE)
    q = torch.from_numpy(case["q"][:50])
    with torch.no_grad():
        _, p = geo.end_effector(q)
        _, p0 = case["arm"].end_effector(q)
    assert float((p - p0).abs().max()) * geo.scale < 1e-4


def test_the_json_arm_is_read_back_by_plant_and_urdf(case: dict, cal_json: Path) -> None:
    """``--plant cal.json`` (PyBullet) and ``--urdf cal.json`` (dcmik's kinematics with the terms) give
    the same poses, and both are the truth's on configurations the fit never saw."""
    spec = json.loads(cal_json.read_text())
    assert spec["urdf"] == "cal.urdf" and (cal_json.parent / "cal.urdf").is_file()
    assert spec["calibration"]["terms_kept"] and spec["calibration"]["units"]["position"].startswith("m")
    arm = case["arm"]
    q = arm.sample_joints(40, np.random.default_rng(7))
    with plant_from_spec(str(case["truth"]), arm, EE) as truth, plant_from_spec(str(cal_json), arm, None) as plant:
        want, got = np.asarray(truth.measure_metres(q)), np.asarray(plant.measure_metres(q))
    cal = urdf_arm(cal_json)
    assert cal.kind == "calibrated-urdf" and cal.ee_link == EE and cal.name == arm.name
    with torch.no_grad():
        _R, p = cal.end_effector(torch.from_numpy(q))
    assert np.abs(got[:, :3] - want[:, :3]).max() < 1e-5
    assert np.abs(p.numpy() * cal.scale - got[:, :3]).max() < 1e-6
    # the Jacobian: the URDF's at the actual angles times their derivative, against central differences
    qt = torch.from_numpy(q[:5])
    _, J = cal.jacobian(qt)
    eps, eye = 1e-6, torch.eye(arm.dof, dtype=torch.float64)
    fd = torch.stack(
        [
            (cal.forward_kinematics(qt + eps * eye[k]) - cal.forward_kinematics(qt - eps * eye[k])) / (2 * eps)
            for k in range(arm.dof)
        ],
        -1,
    )
    assert float((J - fd).abs().max()) < 1e-6
    # an --ee-link that disagrees with the file's is refused
    from dcmik_cli.errors import DcmikError

    with pytest.raises(DcmikError, match="disagrees"):
        urdf_arm(cal_json, ee_link="panda_link7")


def test_the_json_arm_is_read_back_by_every_command(
    case: dict, cal_json: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from dcmik_cli.data.datasets import read_dataset
    from dcmik_cli.learning.checkpoint import load_checkpoint
    from dcmik_cli.solving.solutions import read_solutions

    arm = case["arm"]
    data = tmp_path / "d.parquet"
    code, _, err = cli(capsys, "gen-data", "--urdf", str(cal_json), "--samples", "64", "--out", str(data))
    assert code == 0, err
    ds = read_dataset(data)
    assert ds.arm.kind == "calibrated-urdf"
    with plant_from_spec(str(case["truth"]), arm, EE) as truth:
        want = np.asarray(truth.measure_metres(ds.q[:10]))
        target = np.asarray(truth.measure_metres(arm.sample_joints(3, np.random.default_rng(5))))
    assert np.abs(ds.pose[:10, :3] * ds.arm.scale - want[:, :3]).max() < 1e-5
    # solve for the calibrated arm with its own (analytic x terms) Jacobian
    sol = tmp_path / "s.parquet"
    poses = [",".join(repr(float(v)) for v in row) for row in target]
    args = [
        "solve",
        "--urdf",
        str(cal_json),
        "--method",
        "exact",
        "--pos-tol-m",
        "1e-6",
        "--rot-tol",
        "1e-5",
        "--out",
        str(sol),
    ]
    code, _, err = cli(capsys, *args, *[a for p in poses for a in ("--pose", p)])
    assert code == 0, err
    s = read_solutions(sol)
    with plant_from_spec(str(case["truth"]), arm, EE) as truth:
        got = np.asarray(truth.measure_metres(s.q))
    assert np.abs(got[:, :3] - target[:, :3]).max() < 1e-4  # open loop, on the truth: 0.1 mm
    # a residual over the calibrated arm: its prior keeps the terms through the checkpoint
    measured = tmp_path / "m.parquet"
    code, _, err = cli(capsys, "gen-data", "--measurements", str(case["measurements"]), "--out", str(measured))
    assert code == 0, err
    model = tmp_path / "r.pt"
    code, _, err = cli(
        capsys, "train", "--data", str(measured), "--prior", str(cal_json), "--blocks", "4", "--cells", "2",
        "--epochs", "1", "--out", str(model),
    )  # fmt: skip
    assert code == 0, err
    prior_arm = load_checkpoint(model).model.prior.arm
    assert prior_arm.kind == "calibrated-urdf" and json.loads(prior_arm.terms_json)["compliance"]
    code, _out, err = cli(capsys, "info", str(model))
    assert code == 0, err


@pytest.mark.parametrize("fault", ["degrees", "millimetres", "wxyz", "stuck joint", "copies"])
def test_hostile_measurements_are_refused(
    case: dict, tmp_path: Path, capsys: pytest.CaptureFixture[str], fault: str
) -> None:
    arm = case["arm"]
    q, pose = case["q"].copy(), case["pose"].copy()
    message = {
        "degrees": "outside the URDF's limits",
        "millimetres": "millimetres",  # the reader refuses it first, with the hint
        "wxyz": "do not fit this arm",
        "stuck joint": "never moves",
        "copies": "distinct",
    }[fault]
    if fault == "degrees":
        q = np.rad2deg(q)
    elif fault == "millimetres":
        pose[:, :3] *= 1e3
    elif fault == "wxyz":
        pose[:, 3:] = np.roll(pose[:, 3:], 1, axis=1)
    elif fault == "stuck joint":
        q[:, 3] = -1.0
    else:
        q, pose = np.repeat(q[:5], 20_000, axis=0), np.repeat(pose[:5], 20_000, axis=0)
    if fault != "copies":
        q, pose = q[:120], pose[:120]
    m = write_rows(tmp_path / "m.csv", arm.joint_names, q, pose)
    out = tmp_path / "out" / "cal.json"
    out.parent.mkdir()
    args = ["calibrate", "--urdf", PANDA, "--ee-link", EE, "--measurements", str(m), "--terms", "geometric"]
    code, _, err = cli(capsys, *args, "--out", str(out))
    assert code == 2 and message in err, err
    assert len(err.strip().splitlines()) == 1 and err.startswith("error: ")
    assert not list(out.parent.iterdir())


def test_out_over_the_installed_urdf_is_refused(case: dict, capsys: pytest.CaptureFixture[str]) -> None:
    installed = resolve_urdf_path(PANDA)
    before = installed.read_bytes()
    args = ["calibrate", "--urdf", PANDA, "--ee-link", EE, "--measurements", str(case["measurements"])]
    code, _, err = cli(capsys, *args, "--out", str(installed))
    assert code == 2 and "same file" in err
    assert installed.read_bytes() == before


def test_urdf_written_elsewhere_finds_its_meshes(
    case: dict, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A calibrated URDF in another folder: PyBullet loads it and finds every mesh."""
    import pybullet as pb

    out = tmp_path / "deep" / "cal.urdf"
    out.parent.mkdir()
    args = ["calibrate", "--urdf", PANDA, "--ee-link", EE, "--measurements", str(case["measurements"])]
    code, _, err = cli(capsys, *args, "--out", str(out))
    assert code == 0, err
    import re

    names = re.findall(r'filename="([^"]+)"', out.read_text())
    assert names and all((out.parent / n).resolve().is_file() for n in names)
    client = pb.connect(pb.DIRECT)
    try:
        body = pb.loadURDF(str(out), useFixedBase=True, physicsClientId=client)
        assert pb.getNumJoints(body, physicsClientId=client) > 7
    finally:
        pb.disconnect(client)
