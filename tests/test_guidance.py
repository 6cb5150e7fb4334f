"""Issue 23: defaults and guidance a roboticist can trust.

Each test is one of the issue's must-shows. Answers are checked against references that are not
dcmik's own code where one exists: the UR5's wrapped joints against PyBullet's pose of the written
joints, the training summary's millimetres against numpy on the model's own predictions, the JSON
rows with the standard library's ``json``. ``tests/data/ur5.urdf`` is the UR5 of ur_description
(example-robot-data) without its meshes.
"""

from __future__ import annotations

import csv
import json
import math
import re
from pathlib import Path

import numpy as np
import pybullet as pb
import pytest
import torch
from cli_run import dcmik_in_process, dcmik_process

from dcmik_cli.errors import DcmikError
from dcmik_cli.geometry.arms import urdf_arm
from dcmik_cli.geometry.arms.measured import measured_arm
from dcmik_cli.geometry.kinematics import nearest_equivalent

UR5 = Path(__file__).parent / "data" / "ur5.urdf"
PANDA = "franka_panda/panda.urdf"


def csv_rows(path: Path) -> list[dict[str, float]]:
    with path.open(newline="") as fh:
        return [
            {k: float(v) if v not in ("true", "false") else v == "true" for k, v in r.items()}
            for r in csv.DictReader(fh)
        ]


# --- 5. outputs that join back --------------------------------------------------------------------
def test_json_solution_is_a_list_of_records_and_its_metadata_lies_beside_it(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    out = tmp_path / "sol.json"
    poses = ("0.5,0.1,0.4,1,0,0,0", "0.4,-0.2,0.5,0,1,0,0")
    args = ["solve", "--urdf", PANDA, "--ee-link", "panda_hand", "--method", "exact", "--out", str(out)]
    code, _, err = dcmik_in_process(capsys, *args, *(a for p in poses for a in ("--pose", p)))
    assert code == 0, err
    rows = json.loads(out.read_text())
    # what pandas.read_json reads as it is: a list of flat objects, the same keys in every one
    assert isinstance(rows, list) and len(rows) == 2
    assert all(isinstance(r, dict) and list(r) == list(rows[0]) for r in rows)
    assert all(isinstance(v, (int, float, bool)) for r in rows for v in r.values())
    assert [r["target_x"] for r in rows] == [0.5, 0.4]
    meta = json.loads((tmp_path / "sol.meta.json").read_text())
    assert meta["kind"] == "solutions" and meta["solver"]["method"] == "exact" and meta["targets"] == 2
    # dcmik info and --start still find the metadata (the arm) beside the rows
    code, info, err = dcmik_in_process(capsys, "info", str(out))
    assert code == 0, err
    assert "panda" in info and "exact" in info and "2 rows" in info
    again = tmp_path / "again.json"
    code, _, err = dcmik_in_process(capsys, *args[:-1], str(again), "--start", str(out), "--pose", poses[0])
    assert code != 0 and "2 rows" in err  # two starts for one target: the file was read, rows counted
    code, _, err = dcmik_in_process(
        capsys, *args[:-1], str(again), "--start", str(out), *(a for p in poses for a in ("--pose", p))
    )
    assert code == 0, err
    assert all(r["iterations"] == 0 for r in json.loads(again.read_text()))  # started at the answers
    # a start file of another arm is still refused through the metadata beside it
    code, _, err = dcmik_in_process(
        capsys, "solve", "--urdf", "kuka_iiwa/model.urdf", "--method", "exact", "--out", str(tmp_path / "k.json"),
        "--start", str(out), "--pose", "0.5,0.1,0.4",
    )  # fmt: skip
    assert code == 2 and "another arm" in err


def test_target_quaternion_comes_back_as_given(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    """A quaternion with w < 0, not normalised, is written back normalised but with its own sign, and the
    position exactly as given, in the CSV from --pose and from a --targets CSV alike."""
    given = np.array([[0.45, 0.12, 0.38, 0.2, 0.9, -0.1, -0.4], [0.5, -0.1, 0.45, 0.0, 2.0, 0.0, -0.2]])
    targets = tmp_path / "targets.csv"
    targets.write_text("x,y,z,qx,qy,qz,qw\n" + "\n".join(",".join(repr(float(v)) for v in row) for row in given) + "\n")
    unit = given[:, 3:] / np.linalg.norm(given[:, 3:], axis=1, keepdims=True)
    for source in (
        ["--targets", str(targets)],
        [a for row in given for a in ("--pose", ",".join(repr(float(v)) for v in row))],
    ):
        out = tmp_path / "sol.csv"
        out.unlink(missing_ok=True)
        code, _, err = dcmik_in_process(
            capsys, "solve", "--urdf", PANDA, "--ee-link", "panda_hand", "--method", "exact", "--iterations", "3",
            "--out", str(out), *source,
        )  # fmt: skip
        assert code == 0, err
        rows = csv_rows(out)
        got = np.array([[r[f"target_{k}"] for k in ("x", "y", "z", "qx", "qy", "qz", "qw")] for r in rows])
        np.testing.assert_array_equal(got[:, :3], given[:, :3])
        np.testing.assert_allclose(got[:, 3:], unit, rtol=0, atol=1e-15)
        assert (got[:, 6] < 0).all()  # not flipped to w > 0


# --- 5. wrapped joints ------------------------------------------------------------------------------
def test_nearest_equivalent_is_the_closest_turn_within_the_limits() -> None:
    ur5 = urdf_arm(UR5, ee_link="tool0")
    rng = np.random.default_rng(3)
    lo, hi = ur5.limits()
    q = torch.from_numpy(rng.uniform(lo, hi, (500, 6)))
    ref = torch.from_numpy(rng.uniform(lo, hi, (500, 6)))
    out = nearest_equivalent(ur5, q, ref).numpy()
    qn, rn = q.numpy(), ref.numpy()
    turns = (out - qn) / (2 * math.pi)
    np.testing.assert_allclose(turns, np.round(turns), atol=1e-12)  # whole turns only: the same pose
    assert (out >= lo).all() and (out <= hi).all()
    # brute force: of every equivalent within the limits, the one nearest the reference
    cands = qn[..., None] + 2 * math.pi * np.arange(-3, 4)
    inside = (cands >= lo[:, None]) & (cands <= hi[:, None])
    dist = np.where(inside, np.abs(cands - rn[..., None]), np.inf)
    best = np.take_along_axis(cands, dist.argmin(-1)[..., None], -1)[..., 0]
    full = (hi - lo) >= 2 * math.pi - 1e-9  # the elbow (±π... exactly 2π) too; no joint of a smaller range
    np.testing.assert_allclose(out[:, full], best[:, full], atol=1e-12)
    panda = urdf_arm(PANDA, ee_link="panda_hand")  # ranges below 2π: untouched
    qp = torch.from_numpy(panda.middle())[None]
    assert torch.equal(nearest_equivalent(panda, qp, qp + 1.0), qp)


def test_ur5_answers_with_the_equivalent_angle_nearest_the_start(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The target is the pose of shoulder_pan = -2.5; the start has it at +3.0: the answer comes back as
    -2.5 + 2π = 3.78 (0.78 from the start), which PyBullet puts at the target."""
    q_true = np.array([-2.5, -1.2, 1.4, -1.6, -1.5, 0.4])
    ur5 = urdf_arm(UR5, ee_link="tool0")
    client = pb.connect(pb.DIRECT)
    try:
        body = pb.loadURDF(str(UR5), useFixedBase=True, physicsClientId=client)
        names = {
            pb.getJointInfo(body, i, physicsClientId=client)[1].decode(): i
            for i in range(pb.getNumJoints(body, physicsClientId=client))
        }
        links = {pb.getJointInfo(body, i, physicsClientId=client)[12].decode(): i for i in names.values()}

        def tool0(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            for name, v in zip(ur5.joint_names, q, strict=True):
                pb.resetJointState(body, names[name], float(v), physicsClientId=client)
            state = pb.getLinkState(body, links["tool0"], computeForwardKinematics=True, physicsClientId=client)
            return np.array(state[4]), np.array(state[5])

        xyz, quat = tool0(q_true)
        start = tmp_path / "start.csv"
        start.write_text(
            ",".join(ur5.joint_names) + "\n" + ",".join(["3.0", "-1.0", "1.2", "-1.5", "-1.4", "0.3"]) + "\n"
        )
        out = tmp_path / "sol.csv"
        code, _, err = dcmik_in_process(
            capsys, "solve", "--urdf", str(UR5), "--ee-link", "tool0", "--method", "exact", "--start", str(start),
            "--pose", ",".join(repr(float(v)) for v in [*xyz, *quat]), "--out", str(out),
        )  # fmt: skip
        assert code == 0, err
        row = csv_rows(out)[0]
        q = np.array([row[n] for n in ur5.joint_names])
        assert row["converged"]
        assert q[0] == pytest.approx(-2.5 + 2 * math.pi, abs=1e-3)
        got_xyz, _ = tool0(q)
        np.testing.assert_allclose(got_xyz, xyz, atol=1.5e-3)
    finally:
        pb.disconnect(client)


# --- 7. small ones ----------------------------------------------------------------------------------
def test_ur5_side_link_base_is_no_end_link(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(DcmikError, match="several end links") as exc:
        urdf_arm(UR5)
    assert str(exc.value).endswith(": ee_link, tool0")  # not base: only fixed joints join it to base_link
    code, out, err = dcmik_in_process(capsys, "info", str(UR5), "--ee-link", "tool0")
    assert code == 0, err
    line = next(x for x in out.splitlines() if "end links" in x)
    assert "ee_link, tool0" in line and "base," not in line and "base " not in line.split("│")[-2]


def test_arm_length_printed_in_full_and_compared_to_1e9(capsys: pytest.CaptureFixture[str]) -> None:
    from dcmik_cli.data.measurements import check_init_arm

    code, out, err = dcmik_in_process(capsys, "info", str(UR5), "--ee-link", "tool0")
    assert code == 0, err
    scale = urdf_arm(UR5, ee_link="tool0").scale
    assert f"{scale!r} m" in out  # every digit: a copy of it is the arm length itself
    nominal = measured_arm(["a", "b"], [-1, -1], [1, 1], scale)
    check_init_arm(nominal, measured_arm(["a", "b"], [-1, -1], [1, 1], scale * (1 + 1e-10)), "m.pt")
    with pytest.raises(DcmikError, match="arm length"):
        check_init_arm(nominal, measured_arm(["a", "b"], [-1, -1], [1, 1], float(f"{scale:.6g}")), "m.pt")


def test_default_position_tolerance_is_one_millimetre(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    code, help_text, _ = dcmik_in_process(capsys, "solve", "--help")
    assert code == 0
    flat = " ".join(re.sub(r"[│╭╮╰╯─]", " ", help_text).split())  # rich's boxes and line breaks away
    assert "default 0.001 = 1 mm" in flat
    assert "CSV or JSON with one column per joint name" in flat  # --start takes any of them
    for arm_args, scale in (
        (["--urdf", PANDA, "--ee-link", "panda_hand"], urdf_arm(PANDA, ee_link="panda_hand").scale),
        (["--chain", "2"], 1.0),
    ):
        out = tmp_path / "s.json"
        out.unlink(missing_ok=True)
        code, _, err = dcmik_in_process(
            capsys, "solve", *arm_args, "--method", "exact", "--iterations", "2", "--pose", "0.4,0.1,0.3",
            "--out", str(out),
        )  # fmt: skip
        assert code == 0, err
        meta = json.loads((tmp_path / "s.meta.json").read_text())
        assert meta["solver"]["pos_tol"] * scale == pytest.approx(1e-3, rel=1e-12)
    import dcmik_cli.application.api as api

    ik = api.IK.from_urdf(PANDA, ee_link="panda_hand")
    # the per-call path and the application layer's (another method) finish the settings alike
    for method in ("exact", "fd"):
        meta = ik.solve([0.5, 0.1, 0.4], iterations=1, method=method).meta
        assert meta["solver"]["pos_tol"] * ik.arm.scale == pytest.approx(1e-3, rel=1e-12)


# --- 3 and 4. training speaks in millimetres, one line per epoch in a log -------------------------
@pytest.fixture(scope="module")
def ur5_model(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, str]:
    """A tiny model of the UR5 trained by ``dcmik train`` as its own process, stdout a pipe (a log)."""
    d = tmp_path_factory.mktemp("ur5")
    data, model = d / "ur5.parquet", d / "ur5.pt"
    gen = dcmik_process("gen-data", "--urdf", str(UR5), "--ee-link", "tool0", "--samples", "600", "--out", str(data))
    assert gen.returncode == 0, gen.stderr
    train = dcmik_process(
        "train", "--data", str(data), "--out", str(model), "--epochs", "3", "--blocks", "4", "--cells", "2",
        "--batch-size", "64",
    )  # fmt: skip
    assert train.returncode == 0, train.stderr
    return data, model, train.stdout


def test_training_log_has_one_plain_line_per_epoch_in_millimetres(ur5_model: tuple[Path, Path, str]) -> None:
    _, _, stdout = ur5_model
    lines = [x for x in stdout.splitlines() if x.startswith("epoch ")]
    assert [x.split()[1] for x in lines] == ["1/3", "2/3", "3/3"], stdout
    for x in lines:
        assert re.fullmatch(
            r"epoch \d/3  loss [0-9.e+-]+  val pos [0-9.e+-]+ mm median, [0-9.e+-]+ mm p95; rot [0-9.e+-]+° median, "
            r"[0-9.e+-]+° p95  \(MSE [0-9.e+-]+\)  [0-9.]+ s",
            x,
        ), x
    assert "\x1b[" not in stdout  # no terminal control codes in a log


def test_training_summary_and_info_give_the_validation_error_in_mm_and_degrees(
    ur5_model: tuple[Path, Path, str], capsys: pytest.CaptureFixture[str]
) -> None:
    """The millimetres shown are numpy's: the model's predictions on the validation rows against the
    dataset's poses, position error × arm length."""
    from dcmik_cli.data.datasets import read_dataset
    from dcmik_cli.learning.checkpoint import load_checkpoint
    from dcmik_cli.learning.training import split_indices

    data, model, stdout = ur5_model
    ckpt = load_checkpoint(model)
    ds = read_dataset(data)
    _, val = split_indices(len(ds), 0.1, 0)
    with torch.no_grad():
        est = ckpt.model(torch.from_numpy(ds.q[val]).float()).double().numpy()
    mm = 1e3 * ckpt.arm.scale * np.linalg.norm(est[:, :3] - ds.pose[val, :3], axis=1)
    median, p95 = f"{np.median(mm):.3g}", f"{np.percentile(mm, 95):.3g}"
    summary = " ".join(stdout.split())
    assert f"val pos err median / p95 (mm) │ {median} / {p95}" in summary
    assert "val rot err median / p95 (deg)" in summary
    code, info, err = dcmik_in_process(capsys, "info", str(model))
    assert code == 0, err
    assert f"{median} / {p95}" in info and "(deg)" in info
    record = ckpt.history[-1]
    assert record["val_pos_median"] * ckpt.arm.scale * 1e3 == pytest.approx(float(np.median(mm)), rel=1e-5)


def test_eval_gives_the_model_error_in_mm_and_degrees(ur5_model: tuple[Path, Path, str], tmp_path: Path) -> None:
    _, model, _ = ur5_model
    run = dcmik_process(
        "eval", "--model", str(model), "--out", str(tmp_path / "ev"), "--targets", "2", "--iterations", "3",
        "--methods", "exact", "--no-conditions",
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert re.search(r"forward error on 2,000 fresh samples pos [0-9.e+-]+ mm median", run.stdout), run.stdout
    metrics = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert metrics["forward_pos_median"] > 0 and metrics["forward_rot_p95"] > 0
    assert " mm median" in (tmp_path / "ev" / "report.md").read_text()


# --- 6. what every IK library has ---------------------------------------------------------------------
@pytest.mark.parametrize(("urdf", "ee"), [(str(UR5), "tool0"), (PANDA, "panda_hand"), ("kuka_iiwa/model.urdf", None)])
def test_api_jacobian_matches_finite_differences_in_metres_and_radians(urdf: str, ee: str | None) -> None:
    """Linear rows against central differences of the positions (metres), angular rows against the
    rotation vector of R(q + h) R(q - h)ᵀ / 2h (scipy), at random joints."""
    from scipy.spatial.transform import Rotation

    from dcmik_cli.application.api import IK

    ik = IK.from_urdf(urdf, ee_link=ee)
    lo, hi = ik.arm.limits()
    q = np.random.default_rng(5).uniform(lo, hi, (6, ik.dof))
    J = ik.jacobian(q)
    assert J.shape == (6, 6, ik.dof)
    h = 1e-6
    for j in range(ik.dof):
        step = np.zeros(ik.dof)
        step[j] = h
        (p_plus, q_plus), (p_minus, q_minus) = ik.fk(q + step), ik.fk(q - step)
        np.testing.assert_allclose(J[:, :3, j], (p_plus - p_minus) / (2 * h), atol=1e-7)
        turn = Rotation.from_quat(q_plus) * Rotation.from_quat(q_minus).inv()
        np.testing.assert_allclose(J[:, 3:, j], turn.as_rotvec() / (2 * h), atol=1e-7)


def test_api_fd_on_a_urdf_arm_uses_its_own_kinematics_as_the_plant() -> None:
    from dcmik_cli.application.api import IK

    ik = IK.from_urdf(PANDA, ee_link="panda_hand")
    sol = ik.solve([0.5, 0.1, 0.4, 1, 0, 0, 0], method="fd", restarts=2)
    assert sol.converged[0] and sol.pos_err_m[0] <= 1e-3
    xyz, _ = ik.fk(sol.q)
    np.testing.assert_allclose(xyz[0], [0.5, 0.1, 0.4], atol=1e-3)
    assert sol.result.plant_queries[0] > 0  # the kinematics were asked as a plant is, and counted


# --- 2. sanity checks on reach and units -------------------------------------------------------------
def test_a_unit_slip_is_refused_saying_metres_are_expected(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    out = tmp_path / "sol.csv"
    code, _, err = dcmik_in_process(
        capsys, "solve", "--urdf", PANDA, "--ee-link", "panda_hand", "--method", "exact", "--pose", "400,100,300",
        "--out", str(out),
    )  # fmt: skip
    assert code == 2 and not out.exists() and not list(tmp_path.iterdir())
    assert err.count("\n") == 1 and "Traceback" not in err
    assert "target 0 is 509.9 m from the base" in err and "metres (did you give millimetres?)" in err
    from dcmik_cli.application.api import IK

    with pytest.raises(DcmikError, match="millimetres"):
        IK.from_urdf(PANDA, ee_link="panda_hand").solve([400, 100, 300])


def test_a_target_beyond_reach_is_warned_and_solved_to_its_closest_pose(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    ur5 = urdf_arm(UR5, ee_link="tool0")
    out = tmp_path / "sol.csv"
    code, _, err = dcmik_in_process(
        capsys, "solve", "--urdf", str(UR5), "--ee-link", "tool0", "--method", "exact", "--position-only",
        "--pose", "1.5,0.2,0.3", "--pose", "0.3,0.2,0.4", "--restarts", "2", "--out", str(out),
    )  # fmt: skip
    assert code == 0, err
    lines = [x for x in err.splitlines() if x.strip()]
    assert len(lines) == 1 and lines[0].startswith("warning: 1 of 2 targets lie beyond the reach of ur5-tool0")
    dist = math.dist((0, 0, 0), (1.5, 0.2, 0.3))
    assert f"({ur5.scale:.4g} m, the sum of its joint offsets): target 0 is {dist:.4g} m from the base" in lines[0]
    far, near = csv_rows(out)
    assert not far["converged"] and near["converged"]
    assert far["iterations"] < 500  # stopped when it stalled, not after every iteration
    # the closest pose: no pose is nearer than the reach allows, and the arm is stretched toward it
    assert dist - ur5.scale <= far["pos_err_m"] < dist - 0.8
    assert np.dot([far["x"], far["y"], far["z"]], [1.5, 0.2, 0.3]) / dist > 0.8
    from dcmik_cli.application.api import IK, ReachWarning

    with pytest.warns(ReachWarning, match="beyond the reach"):
        IK.from_urdf(UR5, ee_link="tool0").solve([1.5, 0.2, 0.3], iterations=5)


def test_a_start_in_degrees_is_refused_naming_joint_value_and_limits(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    ur5 = urdf_arm(UR5, ee_link="tool0")
    start = tmp_path / "start.csv"
    start.write_text(",".join(ur5.joint_names) + "\n0,-90,45,0,0,0\n")
    out = tmp_path / "sol.csv"
    code, _, err = dcmik_in_process(
        capsys, "solve", "--urdf", str(UR5), "--ee-link", "tool0", "--method", "exact", "--start", str(start),
        "--pose", "0.3,0.2,0.4", "--out", str(out),
    )  # fmt: skip
    assert code == 2 and not out.exists()
    assert err.count("\n") == 1
    assert "joint shoulder_lift_joint = -90 rad (row 0) is outside its limits [-6.28319, 6.28319] rad" in err
    assert "degrees? give radians" in err
    from dcmik_cli.application.api import IK

    with pytest.raises(DcmikError, match=r"elbow_joint = 3\.5 rad"):
        IK.from_urdf(UR5, ee_link="tool0").solve([0.3, 0.2, 0.4], start=[0, 0, 3.5, 0, 0, 0])


def test_solve_warns_when_an_uncorrected_model_is_far_worse_than_the_tolerance(
    ur5_model: tuple[Path, Path, str], capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    from dcmik_cli.learning.checkpoint import load_checkpoint

    _, model, _ = ur5_model
    ckpt = load_checkpoint(model)
    mm = 1e3 * ckpt.arm.scale * ckpt.history[-1]["val_pos_median"]
    assert mm > 10  # three epochs of a tiny model: far from 1 mm
    args = ["solve", "--model", str(model), "--pose", "0.3,0.2,0.4", "--iterations", "2"]
    code, _, err = dcmik_in_process(capsys, *args, "--no-feedback", "--out", str(tmp_path / "a.csv"))
    assert code == 0, err
    (line,) = [x for x in err.splitlines() if x.strip()]
    assert line.startswith(f"warning: the model's validation position error, {mm:.3g} mm (median), is ")
    assert "times the tolerance of 1 mm and nothing measured corrects it (--no-feedback)" in line
    # with the feedback of eq. 4 the true kinematics correct the model: no warning
    code, _, err = dcmik_in_process(capsys, *args, "--out", str(tmp_path / "b.csv"))
    assert code == 0 and "warning" not in err, err


def _pybullet_link_pose(urdf: str, names: tuple[str, ...], link: str, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(xyz (N, 3), quat (N, 4))`` of ``link``'s frame by PyBullet at joints ``q (N, dof)``."""
    import pybullet_data

    path = urdf if Path(urdf).is_file() else str(Path(pybullet_data.getDataPath()) / urdf)
    client = pb.connect(pb.DIRECT)
    try:
        body = pb.loadURDF(path, useFixedBase=True, physicsClientId=client)
        info = [
            pb.getJointInfo(body, i, physicsClientId=client)
            for i in range(pb.getNumJoints(body, physicsClientId=client))
        ]
        joint = {j[1].decode(): j[0] for j in info}
        index = next(j[0] for j in info if j[12].decode() == link)
        xyz, quat = [], []
        for row in q:
            for name, v in zip(names, row, strict=True):
                pb.resetJointState(body, joint[name], float(v), physicsClientId=client)
            state = pb.getLinkState(body, index, computeForwardKinematics=True, physicsClientId=client)
            xyz.append(state[4])
            quat.append(state[5])
        return np.array(xyz), np.array(quat)
    finally:
        pb.disconnect(client)


@pytest.mark.parametrize(
    ("urdf", "ee", "tool", "link"),
    [
        (PANDA, "panda_hand", "0,0,0.105", "panda_grasptarget"),  # Panda's grasp target sits 0.105 m along z
        (str(UR5), "wrist_3_link", f"0,0.0823,0,{-math.sqrt(0.5)!r},0,0,{math.sqrt(0.5)!r}", "tool0"),  # turned too
    ],
)
def test_tool_frame_solves_for_the_link_pybullet_puts_at_that_offset(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, urdf: str, ee: str, tool: str, link: str
) -> None:
    """Targets are poses of ``link`` (PyBullet, at random joints); the solve knows only ``ee`` and the
    tool offset. The answer's ``link`` pose by PyBullet is the target."""
    from scipy.spatial.transform import Rotation

    from dcmik_cli.application.api import IK

    arm = urdf_arm(urdf, ee_link=ee)
    lo, hi = arm.limits()
    q_true = np.random.default_rng(2).uniform(lo + 0.2 * (hi - lo), hi - 0.2 * (hi - lo), (3, arm.dof))
    xyz, quat = _pybullet_link_pose(urdf, arm.joint_names, link, q_true)
    out = tmp_path / "sol.csv"
    poses = [a for p in np.hstack([xyz, quat]) for a in ("--pose", ",".join(repr(float(v)) for v in p))]
    code, _, err = dcmik_in_process(
        capsys, "solve", "--urdf", urdf, "--ee-link", ee, "--method", "exact", "--tool", tool, "--restarts", "4",
        "--out", str(out), *poses,
    )  # fmt: skip
    assert code == 0, err
    rows = csv_rows(out)
    assert all(r["converged"] for r in rows)
    q = np.array([[r[n] for n in arm.joint_names] for r in rows])
    got_xyz, got_quat = _pybullet_link_pose(urdf, arm.joint_names, link, q)
    np.testing.assert_allclose(got_xyz, xyz, atol=1.1e-3)  # within the 1 mm tolerance (PyBullet: float32)
    angle = (Rotation.from_quat(got_quat) * Rotation.from_quat(quat).inv()).magnitude()
    assert (angle < 0.0101).all()
    meta_tool = [float(v) for v in tool.split(",")]
    ik = IK.from_urdf(urdf, ee_link=ee, tool=meta_tool)  # the API: the same tool frame
    fk_xyz, _ = ik.fk(q)
    np.testing.assert_allclose(fk_xyz, got_xyz, atol=1e-5)
    sol = ik.solve(np.hstack([xyz, quat]), method="exact", restarts=4)
    assert sol.converged.all()


def test_calibrate_with_a_tool_reads_measurements_of_the_tool_frame(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    """Measurements of the UR5's tool0 (PyBullet) calibrate the path to wrist_3_link given tool0's
    offset as --tool: the nominal arm fits them already (held-out error ~0, the URDF unchanged); without
    the tool the same file is 82 mm off before calibration and a quarter turn after: refused."""
    arm = urdf_arm(UR5, ee_link="wrist_3_link")
    q = arm.sample_joints(60, np.random.default_rng(8))
    xyz, quat = _pybullet_link_pose(str(UR5), arm.joint_names, "tool0", q)
    m = tmp_path / "m.csv"
    header = [*arm.joint_names, "x", "y", "z", "qx", "qy", "qz", "qw"]
    m.write_text(
        ",".join(header)
        + "\n"
        + "\n".join(",".join(repr(float(v)) for v in r) for r in np.hstack([q, xyz, quat]))
        + "\n"
    )
    tool = f"0,0.0823,0,{-math.sqrt(0.5)!r},0,0,{math.sqrt(0.5)!r}"
    out, report = tmp_path / "tool.urdf", tmp_path / "tool.json"
    args = ["calibrate", "--urdf", str(UR5), "--ee-link", "wrist_3_link", "--measurements", str(m)]
    code, _, err = dcmik_in_process(capsys, *args, "--out", str(out), "--report", str(report), "--tool", tool)
    assert code == 0, err
    done = json.loads(report.read_text())
    assert done["holdout_before"]["pos_median_mm"] < 0.01  # PyBullet's float32
    assert done["measured_tool"]["xyz"] == [0.0, 0.0823, 0.0]
    # without the tool the same file is the wrong frame: 82 mm and a quarter turn off, refused
    out, report = tmp_path / "none.urdf", tmp_path / "none.json"
    code, _, err = dcmik_in_process(capsys, *args, "--out", str(out), "--report", str(report))
    assert code == 2 and "do not fit this arm" in err and "82.3 mm" in err, err
    assert not out.exists() and not report.exists()


# --- 1. silent failures from the defaults ------------------------------------------------------------
def test_default_start_is_not_singular_where_the_middle_is() -> None:
    from dcmik_cli.geometry.arms import chain_arm
    from dcmik_cli.solving.starts import default_start, manipulability

    for urdf, ee in ((str(UR5), "tool0"), ("kuka_iiwa/model.urdf", None)):  # all zeros: stretched out
        arm = urdf_arm(urdf, ee_link=ee)
        mid, start = arm.middle(), default_start(arm)
        m = manipulability(arm, torch.from_numpy(np.stack([mid, start]))).numpy()
        assert m[0] < 1e-12 < 1e-3 < m[1], (arm.name, m)
        lo, hi = arm.limits()
        assert (np.abs(start - mid) <= 0.25 * (hi - lo) + 1e-12).all()  # still central
        np.testing.assert_array_equal(default_start(arm), start)  # one fixed draw: every run alike
    panda = urdf_arm(PANDA, ee_link="panda_hand")  # not singular at its middle: kept
    np.testing.assert_array_equal(default_start(panda), panda.middle())
    chain = chain_arm(3)  # the paper's protocol: the middle
    np.testing.assert_array_equal(default_start(chain), chain.middle())


def test_sequential_path_from_the_default_start_reaches_every_point(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    """A path whose first point the default start alone does not solve: the first point's restarts
    solve it, and every later point follows from the answer before it."""
    from dcmik_cli.geometry.units import pose9_to_metres
    from dcmik_cli.solving.solvers import SolveConfig, solve

    ur5 = urdf_arm(UR5, ee_link="tool0")
    q, _ = ur5.random_targets(40, np.random.default_rng(11))
    path_q = q[11] + np.linspace(0.0, 0.3, 12)[:, None] * np.array([0.5, -0.4, 0.3, 0.2, -0.3, 0.4])
    with torch.no_grad():
        path = ur5.forward_kinematics(torch.from_numpy(path_q)).numpy()
    config = SolveConfig(method="exact", pos_tol=1e-3 / ur5.scale)
    alone = solve(ur5, torch.from_numpy(path[:1]), config)
    assert not alone.converged[0]  # the premise: from the default start, no restarts, the first point fails
    xyz, quat = pose9_to_metres(ur5, path)
    targets = tmp_path / "path.csv"
    rows = np.hstack([xyz, quat])
    targets.write_text("x,y,z,qx,qy,qz,qw\n" + "\n".join(",".join(repr(float(v)) for v in r) for r in rows) + "\n")
    out = tmp_path / "sol.csv"
    code, _, err = dcmik_in_process(
        capsys, "solve", "--urdf", str(UR5), "--ee-link", "tool0", "--method", "exact", "--sequential",
        "--targets", str(targets), "--out", str(out),
    )  # fmt: skip
    assert code == 0, err
    solved = csv_rows(out)
    assert all(r["converged"] for r in solved), [r["pos_err_m"] for r in solved]
    q_out = np.array([[r[n] for n in ur5.joint_names] for r in solved])
    assert np.abs(np.diff(q_out, axis=0)).max() < 0.3  # one branch: small steps between neighbours
