"""Units around the internal pose (issue 10): quaternions, roll/pitch/yaw, metres, target files,
solution files in three formats.

References are independent of :mod:`dcmik_cli.geometry.units`: quaternion → matrix through Rodrigues'
axis-angle formula, roll/pitch/yaw through explicit products of elementary rotations, and PyBullet's
``getQuaternionFromEuler`` / ``getMatrixFromQuaternion`` (pure functions, no physics client) and its
link states (a DIRECT client loading the Panda itself). scipy is not installed.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
import pybullet as pb
import pybullet_data
import pytest
import torch

from dcmik_cli.data.datasets import dataset_meta, write_parquet
from dcmik_cli.data.targets import read_targets, targets_from_poses
from dcmik_cli.errors import DcmikError
from dcmik_cli.geometry.arms import chain_arm, urdf_arm
from dcmik_cli.geometry.arms.pybullet import PyBulletArm
from dcmik_cli.geometry.kinematics import pose_errors
from dcmik_cli.geometry.units import (
    axes_to_rotation,
    check_pose9,
    matrix_to_quat,
    parse_pose,
    pose9_to_metres,
    poses_from_metres,
    quat_to_matrix,
    rpy_to_matrix,
)
from dcmik_cli.solving.solutions import check_solution_path, read_solutions, read_start, solution_meta, write_solutions
from dcmik_cli.solving.solvers import SolveConfig, SolveResult

RNG = np.random.default_rng(10)


def random_quats(n: int, rng: np.random.Generator = RNG) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


# --- independent references -----------------------------------------------------------------------
def rodrigues(quat: np.ndarray) -> np.ndarray:
    """Rotation of one unit quaternion (x, y, z, w) as axis-angle: θ = 2 atan2(|v|, w), axis v / |v|."""
    v, w = quat[:3], quat[3]
    s = np.linalg.norm(v)
    if s < 1e-15:
        return np.eye(3)
    axis, angle = v / s, 2.0 * math.atan2(s, w)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def elementary(axis: int, t: float) -> np.ndarray:
    c, s = math.cos(t), math.sin(t)
    R = np.eye(3)
    i, j = [(1, 2), (0, 2), (0, 1)][axis]
    R[i, i], R[j, j] = c, c
    R[i, j], R[j, i] = (-s, s) if axis != 1 else (s, -s)
    return R


def pb_matrix(quat: np.ndarray) -> np.ndarray:
    return np.asarray(pb.getMatrixFromQuaternion([float(v) for v in quat]), dtype=np.float64).reshape(3, 3)


def same_rotation_quat(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance between quaternions up to sign, per row."""
    return np.minimum(np.abs(a - b).max(axis=-1), np.abs(a + b).max(axis=-1))


# --- rotations ------------------------------------------------------------------------------------
def test_quat_to_matrix_matches_rodrigues_and_pybullet() -> None:
    quats = np.concatenate([random_quats(200), [[0, 0, 0, 1], [1, 0, 0, 0], [0, 0, 1, 0], [0, 0.6, 0, 0.8]]])
    R = quat_to_matrix(quats)
    assert R.shape == (len(quats), 3, 3)
    np.testing.assert_allclose(R, np.stack([rodrigues(q) for q in quats]), atol=1e-12)
    np.testing.assert_allclose(R, np.stack([pb_matrix(q) for q in quats]), atol=1e-6)  # PyBullet: float32 inside
    # (1, 0, 0, 0) is half a turn about x: the z axis points down
    np.testing.assert_allclose(quat_to_matrix([1, 0, 0, 0])[0][:, 2], [0, 0, -1], atol=1e-15)


def test_non_unit_quaternions_are_normalised() -> None:
    quats = random_quats(50)
    scale = RNG.uniform(0.01, 100, size=(50, 1))
    np.testing.assert_allclose(quat_to_matrix(quats * scale), quat_to_matrix(quats), atol=1e-12)


@pytest.mark.parametrize("bad", [[0.0, 0.0, 0.0, 0.0], [np.nan, 0, 0, 1], [np.inf, 0, 0, 1]])
def test_zero_or_non_finite_quaternion_is_bad_input_naming_the_row(bad: list[float]) -> None:
    quats = np.array([[0, 0, 0, 1.0], [0, 0, 0, 1.0], bad])
    with pytest.raises(DcmikError, match="row 2"):
        quat_to_matrix(quats)


def test_matrix_to_quat_inverts_and_is_canonical() -> None:
    quats = random_quats(300)
    # Rotations by π (w = 0) and just below: the cases where the trace formula alone divides by ~0
    half_turns = np.concatenate([random_quats(20)[:, :3], np.zeros((20, 1))], axis=1)
    half_turns[:, :3] /= np.linalg.norm(half_turns[:, :3], axis=1, keepdims=True)
    near = half_turns + np.array([0, 0, 0, 1e-9])
    quats = np.concatenate([quats, half_turns, near, [[0, 0, 0, 1.0], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]])
    R = np.stack([rodrigues(q / np.linalg.norm(q)) for q in quats])
    back = matrix_to_quat(R)
    assert back.shape == quats.shape
    np.testing.assert_allclose(np.linalg.norm(back, axis=1), 1.0, atol=1e-12)
    big = np.take_along_axis(back, np.argmax(np.abs(back), axis=1)[:, None], axis=1)[:, 0]
    assert ((back[:, 3] > 1e-6) | ((np.abs(back[:, 3]) <= 1e-6) & (big > 0))).all()
    tilted = rodrigues(np.array([1.0, 1e-8, 0.0, -1e-8]) / np.linalg.norm([1.0, 1e-8, 0.0, -1e-8]))
    np.testing.assert_allclose(matrix_to_quat(tilted)[0], [1, 1e-8, 0, -1e-8], atol=1e-12)  # down reads +x
    assert same_rotation_quat(back, quats / np.linalg.norm(quats, axis=1, keepdims=True)).max() < 1e-8
    np.testing.assert_allclose(np.stack([rodrigues(q) for q in back]), R, atol=1e-12)


def test_rpy_matches_explicit_products_and_pybullet() -> None:
    rpy = RNG.uniform(-math.pi, math.pi, size=(200, 3))
    rpy[:5, 1] = [math.pi / 2, -math.pi / 2, 0, math.pi / 2 - 1e-9, 0]  # gimbal lock is no special case here
    R = rpy_to_matrix(rpy)
    explicit = np.stack([elementary(2, y) @ elementary(1, p) @ elementary(0, r) for r, p, y in rpy])
    np.testing.assert_allclose(R, explicit, atol=1e-12)
    pb_quats = np.array([pb.getQuaternionFromEuler([float(v) for v in row]) for row in rpy])
    np.testing.assert_allclose(R, np.stack([pb_matrix(q) for q in pb_quats]), atol=1e-6)
    assert same_rotation_quat(matrix_to_quat(R), pb_quats).max() < 1e-6


# --- the 9-vector ---------------------------------------------------------------------------------
def fk_poses(arm, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    q = arm.sample_joints(n, np.random.default_rng(seed))
    with torch.no_grad():
        return q, arm.forward_kinematics(torch.from_numpy(q)).numpy()


def test_check_pose9_accepts_poses_and_refuses_what_is_not_one() -> None:
    _, pose = fk_poses(chain_arm(3), 20)
    np.testing.assert_array_equal(check_pose9(pose), pose)
    ok = pose.copy()
    ok[:, 3:6] *= 1 + 5e-7  # within the 1e-6 tolerance
    check_pose9(ok)
    bad = pose.copy()
    bad[7, 3:6] *= 1.01  # z not unit length
    with pytest.raises(DcmikError, match=r"targets x: row 7 .*unit length and orthogonal"):
        check_pose9(bad, "targets x")
    skew = pose.copy()
    skew[4, 6:9] = skew[4, 6:9] + 1e-3 * skew[4, 3:6]  # x not orthogonal to z
    skew[4, 6:9] /= np.linalg.norm(skew[4, 6:9])
    with pytest.raises(DcmikError, match="row 4"):
        check_pose9(skew)
    metres_as_poses = np.concatenate([RNG.uniform(-1, 1, (3, 3)), RNG.uniform(-1, 1, (3, 6))], axis=1)
    with pytest.raises(DcmikError, match="row 0"):
        check_pose9(metres_as_poses)
    nan = pose.copy()
    nan[2, 0] = np.nan
    with pytest.raises(DcmikError, match="row 2"):
        check_pose9(nan)
    with pytest.raises(DcmikError, match="9 values"):
        check_pose9(pose[:, :8])


@pytest.fixture(scope="module")
def panda():
    return urdf_arm("franka_panda/panda.urdf", ee_link="panda_hand")


def pybullet_world_poses(urdf: str, link: str, joint_names, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World position (m) and PyBullet's own quaternion (x, y, z, w) of ``link``, loading the URDF directly."""
    client = pb.connect(pb.DIRECT)
    try:
        body = pb.loadURDF(str(Path(pybullet_data.getDataPath()) / urdf), useFixedBase=True, physicsClientId=client)
        joints, links = {}, {}
        for i in range(pb.getNumJoints(body, physicsClientId=client)):
            info = pb.getJointInfo(body, i, physicsClientId=client)
            joints[info[1].decode()], links[info[12].decode()] = i, i
        xyz, quat = [], []
        for values in q:
            for name, v in zip(joint_names, values, strict=True):
                pb.resetJointState(body, joints[name], float(v), physicsClientId=client)
            state = pb.getLinkState(body, links[link], computeForwardKinematics=True, physicsClientId=client)
            xyz.append(state[4])
            quat.append(state[5])
        return np.array(xyz), np.array(quat)
    finally:
        pb.disconnect(physicsClientId=client)


def test_metres_and_quaternions_of_a_real_link_match_pybullet(panda) -> None:
    """The Panda's base link frame is PyBullet's world frame, so the hand's world pose is its target."""
    q, pose = fk_poses(panda, 30, seed=3)
    xyz_ref, quat_ref = pybullet_world_poses("franka_panda/panda.urdf", "panda_hand", panda.joint_names, q)
    xyz, quat = pose9_to_metres(panda, pose)
    np.testing.assert_allclose(xyz, xyz_ref, atol=1e-5)
    assert same_rotation_quat(quat, quat_ref).max() < 1e-5
    # and back: metres + PyBullet's quaternions give the 9-vector of dcmik's FK (position / arm length)
    pose9, only = poses_from_metres(panda, xyz_ref, quat_ref)
    assert not only.any()
    np.testing.assert_allclose(pose9, pose, atol=1e-5)
    assert panda.scale > 0.5  # the numbers above are metres, not arm lengths
    np.testing.assert_allclose(pose9[:, :3] * panda.scale, xyz_ref, atol=1e-5)


def test_poses_from_metres_position_only_and_round_trip(panda) -> None:
    xyz = RNG.uniform(-0.5, 0.5, (10, 3))
    pose9, only = poses_from_metres(panda, xyz)
    assert only.all() and pose9.shape == (10, 9)
    check_pose9(pose9)
    np.testing.assert_allclose(pose9[:, :3], xyz / panda.scale, atol=1e-15)
    quats = random_quats(10)
    pose9, only = poses_from_metres(panda, xyz, quats * 3.0)
    assert not only.any()
    R = np.stack([rodrigues(q) for q in quats])
    np.testing.assert_allclose(pose9[:, 3:6], R[:, :, 2], atol=1e-12)
    np.testing.assert_allclose(pose9[:, 6:9], R[:, :, 0], atol=1e-12)
    back_xyz, back_quat = pose9_to_metres(panda, pose9)
    np.testing.assert_allclose(back_xyz, xyz, atol=1e-12)
    assert same_rotation_quat(back_quat, quats).max() < 1e-12
    np.testing.assert_allclose(axes_to_rotation(pose9), R, atol=1e-12)
    # chains: the unit is the arm length, scale 1
    pose9, _ = poses_from_metres(chain_arm(2), xyz, quats)
    np.testing.assert_allclose(pose9[:, :3], xyz)


# --- --pose ----------------------------------------------------------------------------------------
def test_parse_pose_good() -> None:
    np.testing.assert_array_equal(parse_pose("0.5,0.1,0.4"), [0.5, 0.1, 0.4])
    np.testing.assert_array_equal(parse_pose(" 0.5, 0.1 ,0.4,1,0,0,0"), [0.5, 0.1, 0.4, 1, 0, 0, 0])
    np.testing.assert_array_equal(parse_pose("-1e-1,0,0,0,0,0,2"), [-0.1, 0, 0, 0, 0, 0, 2])


@pytest.mark.parametrize(
    "text",
    ["0.5,0.1,0.4,1,0", "0.5,0.1", "", "a,b,c", "0.5,0.1,nan", "0.5,inf,0.4", "0.5,0.1,0.4,0,0,0,0", "1;2;3"],
)
def test_parse_pose_bad_is_one_line_naming_the_flag(text: str) -> None:
    from dcmik_cli.cli.common import flag_of

    with pytest.raises(DcmikError) as info:
        parse_pose(text)
    message = str(info.value)  # the library names the field; the command line, its flag
    assert message.startswith("pose ") and info.value.render(flag_of).startswith("--pose ") and "\n" not in message


def test_targets_from_repeated_poses(panda) -> None:
    t = targets_from_poses(panda, ["0.5,0.1,0.4,1,0,0,0", "0.3,0,0.5", "0.4,0.2,0.3,0,0,0,2"])
    assert len(t) == 3 and t.position_only.tolist() == [False, True, False]
    np.testing.assert_allclose(t.pose[:, :3] * panda.scale, [[0.5, 0.1, 0.4], [0.3, 0, 0.5], [0.4, 0.2, 0.3]])
    np.testing.assert_allclose(t.pose[0, 3:6], [0, 0, -1], atol=1e-15)  # gripper pointing down
    np.testing.assert_allclose(t.pose[2, 3:9], [0, 0, 1, 1, 0, 0], atol=1e-15)  # normalised identity
    with pytest.raises(DcmikError, match=r"^pose "):
        targets_from_poses(panda, ["0.5,0.1,0.4", "0.5,0.1,0.4,1,0"])


# --- target files ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def panda_targets(panda, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """100 reachable Panda poses as a 9-vector Parquet and, from PyBullet's own link states, metre files."""
    d = tmp_path_factory.mktemp("targets")
    q, pose = fk_poses(panda, 100, seed=5)
    xyz, quat = pybullet_world_poses("franka_panda/panda.urdf", "panda_hand", panda.joint_names, q)
    files = {"q": q, "pose": pose, "xyz": xyz, "quat": quat, "dir": d}
    files["nine"] = d / "nine.parquet"
    write_parquet(files["nine"], [{"q": q, "pose": pose}], dataset_meta(panda, {"seed": 5}))
    cols = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "qx": quat[:, 0], "qy": quat[:, 1], "qz": quat[:, 2]}
    cols["qw"] = quat[:, 3]
    cols["label"] = np.array([f"p{i}" for i in range(100)])  # other columns are ignored
    files["csv"] = d / "metres.csv"
    pacsv.write_csv(pa.table(cols), files["csv"])
    files["parquet_m"] = d / "metres.parquet"
    pq.write_table(pa.table(cols), files["parquet_m"])
    return files


def test_metre_csv_reads_as_the_equivalent_nine_vector_file(panda, panda_targets: dict) -> None:
    nine = read_targets(panda_targets["nine"], panda)
    assert len(nine) == 100 and not nine.position_only.any()
    for key in ("csv", "parquet_m"):
        metres = read_targets(panda_targets[key], panda)
        assert metres.pose.shape == (100, 9) and not metres.position_only.any()
        np.testing.assert_allclose(metres.pose, nine.pose, atol=1e-5)  # PyBullet computes in float32
        with torch.no_grad():
            pe, re = pose_errors(torch.from_numpy(metres.pose), torch.from_numpy(nine.pose))
        assert float(pe.max()) * panda.scale < 1e-5 and float(re.max()) < 1e-5


def test_rpy_and_position_only_files(panda, tmp_path: Path) -> None:
    rpy = RNG.uniform(-3, 3, (20, 3))
    xyz = RNG.uniform(-0.5, 0.5, (20, 3))
    quat = np.array([pb.getQuaternionFromEuler([float(v) for v in row]) for row in rpy])
    f_rpy, f_q, f_pos = tmp_path / "rpy.csv", tmp_path / "q.csv", tmp_path / "pos.csv"
    xyz_cols = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]}
    pacsv.write_csv(pa.table({**xyz_cols, "roll": rpy[:, 0], "pitch": rpy[:, 1], "yaw": rpy[:, 2]}), f_rpy)
    pacsv.write_csv(pa.table({**xyz_cols, **{k: quat[:, i] for i, k in enumerate(("qx", "qy", "qz", "qw"))}}), f_q)
    pacsv.write_csv(pa.table(xyz_cols), f_pos)
    a, b = read_targets(f_rpy, panda), read_targets(f_q, panda)
    np.testing.assert_allclose(a.pose, b.pose, atol=1e-6)
    pos = read_targets(f_pos, panda)
    assert pos.position_only.all() and not a.position_only.any()
    np.testing.assert_allclose(pos.pose[:, :3], a.pose[:, :3], atol=1e-15)


BAD_CSV = {
    "missing columns": "x,y\n1,2\n",
    "partial quaternion": "x,y,z,qx,qy\n0.1,0.2,0.3,0,0\n",
    "partial rpy": "x,y,z,roll\n0.1,0.2,0.3,0\n",
    "quaternion and rpy": "x,y,z,qx,qy,qz,qw,roll,pitch,yaw\n0.1,0.2,0.3,0,0,0,1,0,0,0\n",
    "zero quaternion": "x,y,z,qx,qy,qz,qw\n0.1,0.2,0.3,0,0,0,1\n0.1,0.2,0.3,0,0,0,0\n",
    "nan": "x,y,z\n0.1,nan,0.3\n",
    "empty value": "x,y,z\n0.1,,0.3\n",
    "words": "x,y,z\n0.1,up,0.3\n",
    "header only": "x,y,z\n",
    "empty file": "",
}


@pytest.mark.parametrize("name", list(BAD_CSV))
def test_bad_target_csv_is_one_line(panda, tmp_path: Path, name: str) -> None:
    path = tmp_path / "t.csv"
    path.write_text(BAD_CSV[name])
    with pytest.raises(DcmikError) as info:
        read_targets(path, panda)
    assert "\n" not in str(info.value) and str(path) in str(info.value), (name, str(info.value))


def test_bad_target_files(panda, panda_targets: dict, tmp_path: Path) -> None:
    d = tmp_path
    (d / "t.txt").write_text("x,y,z\n1,2,3\n")
    with pytest.raises(DcmikError, match=r"unknown extension '\.txt'"):
        read_targets(d / "t.txt", panda)
    with pytest.raises(DcmikError, match="not found"):
        read_targets(d / "absent.csv", panda)
    (d / "junk.parquet").write_bytes(b"not parquet at all")
    with pytest.raises(DcmikError, match="not a readable"):
        read_targets(d / "junk.parquet", panda)
    bad = panda_targets["pose"].copy()
    bad[3, 3:6] *= 2.0
    write_parquet(d / "nonunit.parquet", [{"pose": bad}], {"format": 1})
    with pytest.raises(DcmikError, match="row 3 is not a pose"):
        read_targets(d / "nonunit.parquet", panda)
    # a dataset of another arm (the iiwa; the Panda's finger link) is not a target file of this one
    iiwa = urdf_arm("kuka_iiwa/model.urdf")
    _, pose = fk_poses(iiwa, 5)
    write_parquet(d / "iiwa.parquet", [{"pose": pose}], dataset_meta(iiwa, {}))
    with pytest.raises(DcmikError, match="another arm"):
        read_targets(d / "iiwa.parquet", panda)
    finger = urdf_arm("franka_panda/panda.urdf", ee_link="panda_leftfinger")
    write_parquet(d / "finger.parquet", [{"pose": pose[:, :9]}], dataset_meta(finger, {}))
    with pytest.raises(DcmikError, match="another arm"):
        read_targets(d / "finger.parquet", panda)
    # the same arm with a smaller angle range is the same arm
    narrow = panda.with_angle_scale(0.5)
    write_parquet(d / "narrow.parquet", [{"pose": panda_targets["pose"]}], dataset_meta(narrow, {}))
    assert len(read_targets(d / "narrow.parquet", panda)) == 100


# --- solution files --------------------------------------------------------------------------------
def fake_result(arm, n: int, seed: int = 0) -> tuple[np.ndarray, SolveResult]:
    """Targets and a SolveResult from random joints, with errors from the true kinematics."""
    q, pose = fk_poses(arm, n, seed)
    _, targets = fk_poses(arm, n, seed + 1)
    with torch.no_grad():
        pe, re = pose_errors(torch.from_numpy(pose), torch.from_numpy(targets))
    result = SolveResult(
        q=q,
        pose=pose,
        pos_err=pe.numpy(),
        rot_err=re.numpy(),
        iterations=np.arange(n, dtype=np.int64),
        converged=np.arange(n) % 2 == 0,
        mse_curve=np.zeros(2),
        seconds=0.5,
    )
    return targets, result


@pytest.mark.parametrize("bad", ["sol.txt", "sol", "sol.parquet.bak", "sol.xlsx"])
def test_check_solution_path_refuses_other_extensions(tmp_path: Path, bad: str) -> None:
    with pytest.raises(DcmikError, match=r"^out "):
        check_solution_path(tmp_path / bad)
    assert check_solution_path(tmp_path / "a.CSV") == "csv" and check_solution_path(tmp_path / "a.json") == "json"
    (tmp_path / "d.parquet").mkdir()
    with pytest.raises(DcmikError, match="directory"):
        check_solution_path(tmp_path / "d.parquet")


def test_solution_files_in_three_formats(panda, tmp_path: Path) -> None:
    targets, result = fake_result(panda, 12)
    meta = solution_meta(panda, SolveConfig(method="exact"), result, None)
    only = np.arange(12) % 3 == 0
    legacy, pq_out = tmp_path / "legacy.parquet", tmp_path / "s.parquet"
    csv_out, json_out = tmp_path / "s.csv", tmp_path / "s.json"
    write_solutions(legacy, targets, result, meta)
    assert set(pq.read_schema(legacy).names) == {"target", "q", "pose", "pos_err", "rot_err", "iterations", "converged"}
    for out in (pq_out, csv_out, json_out):
        assert write_solutions(out, targets, result, meta, arm=panda, position_only=only) == 12
    # Parquet: every old column unchanged, plus metres and quaternions
    sol = read_solutions(pq_out)
    np.testing.assert_array_equal(sol.q, result.q)
    table = pq.read_table(pq_out)
    pose_m = np.array(table.column("pose_m").to_pylist())
    np.testing.assert_allclose(pose_m, result.pose[:, :3] * panda.scale, atol=1e-15)
    np.testing.assert_allclose(table.column("pos_err_m").to_numpy(), result.pos_err * panda.scale, atol=1e-15)
    assert table.column("position_only").to_pylist() == only.tolist()
    quat = np.array(table.column("quat").to_pylist())
    np.testing.assert_allclose(np.stack([rodrigues(v)[:, 2] for v in quat]), result.pose[:, 3:6], atol=1e-12)
    t_quat = np.array(table.column("target_quat").to_pylist())
    np.testing.assert_allclose(np.stack([rodrigues(v)[:, 0] for v in t_quat]), targets[:, 6:9], atol=1e-12)
    # CSV and JSON: joints by name, metres, quaternions; the JSON's metadata lies beside it
    csv = pacsv.read_csv(csv_out)
    rows = json.loads(json_out.read_text())  # a list of records; the metadata beside it
    assert json.loads((tmp_path / "s.meta.json").read_text())["arm"]["joint_names"] == list(panda.joint_names)
    expected = [*panda.joint_names, "target_x", "target_y", "target_z", "target_qx", "target_qy", "target_qz"]
    expected += ["target_qw", "x", "y", "z", "qx", "qy", "qz", "qw", "pos_err_m", "rot_err", "iterations"]
    expected += ["converged", "position_only"]
    assert csv.column_names == expected and list(rows[0]) == expected
    for j, name in enumerate(panda.joint_names):
        np.testing.assert_allclose(csv.column(name).to_numpy(), result.q[:, j], rtol=1e-15)
        np.testing.assert_allclose([r[name] for r in rows], result.q[:, j], rtol=1e-15)
    np.testing.assert_allclose(csv.column("x").to_numpy(), pose_m[:, 0], rtol=1e-15)
    np.testing.assert_allclose([r["target_z"] for r in rows], targets[:, 2] * panda.scale, rtol=1e-14)
    assert csv.column("converged").to_pylist() == result.converged.tolist()
    assert [r["iterations"] for r in rows] == list(range(12))
    # any of the three works as --start, and as --targets (the achieved poses)
    for out in (pq_out, csv_out, json_out):
        np.testing.assert_allclose(read_start(out, panda, 12), result.q, rtol=1e-15)
    for out in (pq_out, csv_out):
        np.testing.assert_allclose(read_targets(out, panda).pose, result.pose, atol=1e-12)
    assert not list(tmp_path.glob(".*.tmp"))


def test_read_start_bad_input(panda, tmp_path: Path) -> None:
    targets, result = fake_result(panda, 4)
    meta = solution_meta(panda, SolveConfig(method="exact"), result, None)
    write_solutions(tmp_path / "s.csv", targets, result, meta, arm=panda)
    with pytest.raises(DcmikError, match="4 rows"):
        read_start(tmp_path / "s.csv", panda, 3)
    partial = pacsv.read_csv(tmp_path / "s.csv").drop_columns(["panda_joint3"])
    pacsv.write_csv(partial, tmp_path / "partial.csv")
    with pytest.raises(DcmikError, match="no column for joint panda_joint3"):
        read_start(tmp_path / "partial.csv", panda, 4)
    with pytest.raises(DcmikError, match="unknown extension"):
        read_start(tmp_path / "s.txt", panda, 4)
    iiwa = urdf_arm("kuka_iiwa/model.urdf")
    write_solutions(tmp_path / "iiwa.json", *fake_result(iiwa, 4), solution_meta(iiwa, SolveConfig(), result, None))
    with pytest.raises(DcmikError, match="another arm"):
        read_start(tmp_path / "iiwa.json", panda, 4)


def test_pybullet_reference_agrees_with_solution_metres(panda, tmp_path: Path) -> None:
    """The metres written for the achieved pose are where PyBullet puts the hand for the written joints."""
    targets, result = fake_result(panda, 10, seed=7)
    write_solutions(tmp_path / "s.csv", targets, result, {"arm": panda.to_json()}, arm=panda)
    csv = pacsv.read_csv(tmp_path / "s.csv")
    q = np.stack([csv.column(n).to_numpy() for n in panda.joint_names], axis=1)
    with PyBulletArm(panda) as sim:
        ref = sim.poses(q)
    xyz = np.stack([csv.column(k).to_numpy() for k in "xyz"], axis=1)
    np.testing.assert_allclose(xyz, ref[:, :3] * panda.scale, atol=1e-5)


def test_geodesic_angle_is_scipys_angle_of_the_relative_rotation() -> None:
    """``geodesic_angle(‖R₁ − R₂‖_F)`` against scipy's magnitude of ``R₁ᵀ R₂``, from a microradian to a half turn;
    a distance past the largest (rounding) is a half turn, NaN stays NaN."""
    from scipy.spatial.transform import Rotation

    from dcmik_cli.geometry.units import geodesic_angle

    rng = np.random.default_rng(5)
    angles = np.concatenate([[1e-6, 1e-3, np.pi - 1e-6, np.pi], rng.uniform(0, np.pi, 200)])
    axes = rng.normal(size=(len(angles), 3))
    R1 = Rotation.random(len(angles), random_state=6)
    R2 = R1 * Rotation.from_rotvec(axes / np.linalg.norm(axes, axis=1, keepdims=True) * angles[:, None])
    diff = np.linalg.norm(R1.as_matrix() - R2.as_matrix(), axis=(1, 2))
    np.testing.assert_allclose(geodesic_angle(diff), (R1.inv() * R2).magnitude(), rtol=1e-9, atol=1e-9)
    assert geodesic_angle(np.array([np.sqrt(8.0) * (1 + 1e-15)]))[0] == np.pi
    assert np.isnan(geodesic_angle(np.array([np.nan]))[0])
