"""URDF arms (docs/design.md §1.2): our torch forward kinematics against PyBullet and yourdfpy.

Two independent references: PyBullet (through :class:`PyBulletArm` for the shipped arms, and loaded
directly in this file for the unseen arm) and yourdfpy's own scene graph. The joint lists, limits and
scales are recomputed here from the URDF XML with the standard library.
"""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pybullet as pb
import pytest
import torch
import yourdfpy

from dcmik_cli.cli.app import main
from dcmik_cli.errors import DcmikError
from dcmik_cli.geometry.arms import Arm, resolve_urdf_path, urdf_arm, urdf_arm_from_text
from dcmik_cli.geometry.arms.pybullet import PyBulletArm

REPO = Path(__file__).resolve().parents[1]
CRUSTCRAWLER = str(REPO / "data" / "arms" / "crustcrawler4.urdf")
N_CONFIGS = 200
TOL = 1e-6  # docs/design.md §1.2: position in arm lengths, axes componentwise

# (URDF, --ee-link or None, expected ee link, expected dof)
SHIPPED = [
    ("franka_panda/panda.urdf", "panda_leftfinger", "panda_leftfinger", 8),
    ("franka_panda/panda.urdf", "panda_hand", "panda_hand", 7),
    ("kuka_iiwa/model.urdf", None, "lbr_iiwa_link_7", 7),
    ("xarm/xarm6_robot.urdf", None, "link6", 6),
    (CRUSTCRAWLER, None, "tool_link", 4),
]
SHIPPED_IDS = ["panda", "panda_hand", "iiwa", "xarm6", "crustcrawler4"]


# --- independent helpers ------------------------------------------------------------------------


def xml_path(urdf_text: str, ee: str) -> tuple[str, list[ET.Element]]:
    """(root link, joints from the root to ``ee``) read straight from the XML."""
    root = ET.fromstring(urdf_text)
    by_child = {j.find("child").get("link"): j for j in root.findall("joint")}
    links = [link.get("name") for link in root.findall("link")]
    roots = [name for name in links if name not in by_child]
    assert len(roots) == 1
    path, cur = [], ee
    while cur in by_child:
        path.append(by_child[cur])
        cur = by_child[cur].find("parent").get("link")
    assert cur == roots[0]
    return roots[0], path[::-1]


def xml_depths(urdf_text: str) -> dict[str, int]:
    root = ET.fromstring(urdf_text)
    parent = {j.find("child").get("link"): j.find("parent").get("link") for j in root.findall("joint")}
    depth = {}
    for link in root.findall("link"):
        name, d = link.get("name"), 0
        while name in parent:
            name, d = parent[name], d + 1
        depth[link.get("name")] = d
    return depth


def xml_scale(path: list[ET.Element]) -> float:
    total = 0.0
    for joint in path:
        origin = joint.find("origin")
        xyz = [0.0, 0.0, 0.0] if origin is None else [float(v) for v in origin.get("xyz", "0 0 0").split()]
        total += math.sqrt(sum(v * v for v in xyz))
    return total


def xml_movable(path: list[ET.Element]) -> list[tuple[str, float, float]]:
    """(name, lower, upper) of every movable joint on the path; continuous joints get [-pi, pi]."""
    out = []
    for joint in path:
        kind = joint.get("type")
        if kind == "fixed":
            continue
        assert kind in ("revolute", "continuous", "prismatic")
        if kind == "continuous":
            out.append((joint.get("name"), -math.pi, math.pi))
        else:
            limit = joint.find("limit")
            out.append((joint.get("name"), float(limit.get("lower")), float(limit.get("upper"))))
    return out


def quat_matrix(quat: tuple[float, float, float, float]) -> np.ndarray:
    x, y, z, w = np.asarray(quat, dtype=np.float64) / np.linalg.norm(quat)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def encode(R: np.ndarray, p: np.ndarray, scale: float) -> np.ndarray:
    return np.concatenate([p / scale, R[:, 2], R[:, 0]])


def yourdfpy_poses(urdf_file: str, joints: list[str], base: str, ee: str, scale: float, q: np.ndarray) -> np.ndarray:
    robot = yourdfpy.URDF.load(
        urdf_file,
        build_scene_graph=True,
        build_collision_scene_graph=False,
        load_meshes=False,
        load_collision_meshes=False,
    )
    out = []
    for row in q:
        robot.update_cfg(dict(zip(joints, row, strict=True)))
        T = robot.get_transform(ee, base)
        out.append(encode(T[:3, :3], T[:3, 3], scale))
    return np.asarray(out)


def pybullet_direct_poses(urdf_file: str, joints: list[str], ee: str, scale: float, q: np.ndarray) -> np.ndarray:
    """Poses of ``ee`` in the root link's frame straight from PyBullet: loadURDF puts the root link's
    URDF frame at the world origin, and getLinkState items 4 and 5 are the link's URDF frame."""
    client = pb.connect(pb.DIRECT)
    try:
        body = pb.loadURDF(urdf_file, useFixedBase=True, physicsClientId=client)
        joint_idx, link_idx = {}, {}
        for i in range(pb.getNumJoints(body, physicsClientId=client)):
            info = pb.getJointInfo(body, i, physicsClientId=client)
            joint_idx[info[1].decode()] = i
            link_idx[info[12].decode()] = i
        out = []
        for row in q:
            for name, value in zip(joints, row, strict=True):
                pb.resetJointState(body, joint_idx[name], float(value), physicsClientId=client)
            state = pb.getLinkState(body, link_idx[ee], computeForwardKinematics=True, physicsClientId=client)
            out.append(encode(quat_matrix(state[5]), np.asarray(state[4], dtype=np.float64), scale))
        return np.asarray(out)
    finally:
        pb.disconnect(physicsClientId=client)


def torch_poses(arm: Arm, q: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return arm.forward_kinematics(torch.from_numpy(q)).numpy()


# --- shipped arms ---------------------------------------------------------------------------------


@pytest.fixture(scope="module", params=SHIPPED, ids=SHIPPED_IDS)
def shipped(request: pytest.FixtureRequest) -> dict:
    urdf, ee_arg, ee, dof = request.param
    arm = urdf_arm(urdf, ee_link=ee_arg)
    q = arm.sample_joints(N_CONFIGS, np.random.default_rng(2016))
    file = str(resolve_urdf_path(urdf))
    with PyBulletArm(arm) as sim:
        ref_pb = sim.poses(q)
    ref_yd = yourdfpy_poses(file, list(arm.joint_names), arm.base_link, arm.ee_link, arm.scale, q)
    return {
        "urdf": urdf,
        "ee_arg": ee_arg,
        "file": file,
        "ee": ee,
        "dof": dof,
        "arm": arm,
        "q": q,
        "pb": ref_pb,
        "yd": ref_yd,
    }


def test_shipped_arm_structure(shipped: dict) -> None:
    arm: Arm = shipped["arm"]
    text = Path(shipped["file"]).read_text()
    root, path = xml_path(text, shipped["ee"])
    movable = xml_movable(path)
    assert arm.kind == "urdf" and arm.base_link == root and arm.ee_link == shipped["ee"]
    assert arm.dof == shipped["dof"] == len(movable)
    assert list(arm.joint_names) == [m[0] for m in movable]
    np.testing.assert_array_equal(arm.lower, [m[1] for m in movable])
    np.testing.assert_array_equal(arm.upper, [m[2] for m in movable])
    assert arm.scale == pytest.approx(xml_scale(path), rel=1e-12)
    assert arm.urdf == text
    if shipped["ee_arg"] is None:  # the default end effector is a deepest link
        depths = xml_depths(text)
        assert depths[arm.ee_link] == max(depths.values())


def test_shipped_arm_fk_matches_pybullet(shipped: dict) -> None:
    ours = torch_poses(shipped["arm"], shipped["q"])
    err = np.abs(ours - shipped["pb"]).max()
    print(f"{shipped['urdf']} -> {shipped['ee']}: max |torch - pybullet| = {err:.3g}")
    assert err < TOL


def test_shipped_arm_fk_matches_yourdfpy(shipped: dict) -> None:
    ours = torch_poses(shipped["arm"], shipped["q"])
    err = np.abs(ours - shipped["yd"]).max()
    print(f"{shipped['urdf']} -> {shipped['ee']}: max |torch - yourdfpy| = {err:.3g}")
    assert err < TOL
    # both are double precision through and through, so they agree far better than the contract asks
    assert err < 1e-12


def test_shipped_arm_fk_float32(shipped: dict) -> None:
    ours = shipped["arm"].forward_kinematics(torch.from_numpy(shipped["q"]).float())
    assert ours.dtype == torch.float32
    np.testing.assert_allclose(ours.numpy(), shipped["yd"], rtol=0, atol=2e-5)


def test_shipped_arm_json_round_trip(shipped: dict) -> None:
    arm: Arm = shipped["arm"]
    again = Arm.from_json(json.loads(json.dumps(arm.to_json())))
    assert again == arm
    q = torch.from_numpy(shipped["q"])
    assert torch.equal(again.forward_kinematics(q), arm.forward_kinematics(q))
    narrow = arm.with_angle_scale(0.5)
    narrow_again = Arm.from_json(json.loads(json.dumps(narrow.to_json())))
    assert narrow_again.lower == narrow.lower and narrow_again.upper == narrow.upper
    assert narrow_again.angle_scale == 0.5


@pytest.mark.parametrize(
    ("urdf", "base", "ee", "joints"),
    [
        ("kuka_iiwa/model.urdf", "lbr_iiwa_link_2", None, 5),
        ("franka_panda/panda.urdf", "panda_link3", "panda_grasptarget", 4),
    ],
)
def test_base_link_below_the_root(urdf: str, base: str, ee: str | None, joints: int) -> None:
    """--base-link: poses in a link frame part-way up the arm; the joints below it are not in q."""
    arm = urdf_arm(urdf, base_link=base, ee_link=ee)
    assert arm.base_link == base and arm.dof == joints
    _, path = xml_path(Path(resolve_urdf_path(urdf)).read_text(), arm.ee_link)
    below = [j for j in path if j.find("parent").get("link") == base]
    assert below, "the base link must be on the root -> ee path"
    assert arm.scale == pytest.approx(xml_scale(path[path.index(below[0]) :]), rel=1e-12)
    q = arm.sample_joints(50, np.random.default_rng(5))
    ours = torch_poses(arm, q)
    with PyBulletArm(arm) as sim:
        assert np.abs(ours - sim.poses(q)).max() < TOL
    yd = yourdfpy_poses(str(resolve_urdf_path(urdf)), list(arm.joint_names), base, arm.ee_link, arm.scale, q)
    assert np.abs(ours - yd).max() < 1e-12


def test_crustcrawler_straight_up() -> None:
    arm = urdf_arm(CRUSTCRAWLER)
    assert arm.joint_names == ("base_yaw", "shoulder_pitch", "elbow_pitch", "wrist_pitch")
    assert arm.scale == pytest.approx(0.57)
    pose = torch_poses(arm, np.zeros((1, 4)))[0]
    np.testing.assert_allclose(pose, [0, 0, 1, 0, 0, 1, 1, 0, 0], atol=1e-15)
    # realistic limits: +-150 deg yaw, pitch ranges within +-125 deg
    assert math.degrees(arm.upper[0]) == pytest.approx(150, abs=0.1)
    assert all(90 < math.degrees(u) < 125 for u in arm.upper[1:])
    assert arm.lower == tuple(-u for u in arm.upper)


# --- an unseen arm --------------------------------------------------------------------------------

UNSEEN_URDF = """<?xml version="1.0"?>
<robot name="unseen">
  <!-- side branch links first in the file, main path links out of order -->
  <link name="side_tip"/>
  <link name="side1">
    <inertial>
      <mass value="0.2"/>
      <inertia ixx="1e-3" iyy="1e-3" izz="1e-3" ixy="0" ixz="0" iyz="0"/>
    </inertial>
  </link>
  <link name="base_link">
    <inertial>
      <origin xyz="0.03 -0.02 0.05" rpy="0.3 0.1 -0.2"/>
      <mass value="2.0"/>
      <inertia ixx="1e-2" iyy="2e-2" izz="3e-2" ixy="0" ixz="0" iyz="0"/>
    </inertial>
  </link>
  <link name="l3">
    <inertial>
      <mass value="0.5"/>
      <inertia ixx="1e-3" iyy="1e-3" izz="1e-3" ixy="0" ixz="0" iyz="0"/>
    </inertial>
  </link>
  <link name="l1">
    <inertial>
      <mass value="1.0"/>
      <inertia ixx="1e-3" iyy="1e-3" izz="1e-3" ixy="0" ixz="0" iyz="0"/>
    </inertial>
  </link>
  <link name="l2">
    <inertial>
      <origin xyz="0 0 0.1"/>
      <mass value="1.0"/>
      <inertia ixx="1e-3" iyy="1e-3" izz="1e-3" ixy="0" ixz="0" iyz="0"/>
    </inertial>
  </link>
  <link name="l2b"/>
  <link name="l4">
    <inertial>
      <mass value="0.3"/>
      <inertia ixx="1e-3" iyy="1e-3" izz="1e-3" ixy="0" ixz="0" iyz="0"/>
    </inertial>
  </link>
  <link name="l5">
    <inertial>
      <mass value="0.2"/>
      <inertia ixx="1e-3" iyy="1e-3" izz="1e-3" ixy="0" ixz="0" iyz="0"/>
    </inertial>
  </link>
  <link name="tool"/>
  <link name="sensor"/>

  <joint name="j1" type="revolute">
    <parent link="base_link"/><child link="l1"/>
    <origin xyz="0.01 0.02 0.10" rpy="0.1 -0.2 0.3"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.5" upper="2.5" effort="10" velocity="1"/>
  </joint>
  <joint name="sensor_mount" type="fixed">
    <parent link="base_link"/><child link="sensor"/>
    <origin xyz="0.1 0 0" rpy="0 0 1.2"/>
  </joint>
  <joint name="j2" type="revolute">
    <parent link="l1"/><child link="l2"/>
    <origin xyz="0.05 0 0.20" rpy="0 0.4 0"/>
    <axis xyz="0.3 -0.5 1.2"/>
    <limit lower="-2.0" upper="1.5" effort="10" velocity="1"/>
  </joint>
  <joint name="j_side" type="revolute">
    <parent link="l2"/><child link="side1"/>
    <origin xyz="0 0.1 0" rpy="0.2 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-1" upper="1" effort="10" velocity="1"/>
  </joint>
  <joint name="side_fixed" type="fixed">
    <parent link="side1"/><child link="side_tip"/>
    <origin xyz="0 0.05 0.02" rpy="0 0 -0.5"/>
  </joint>
  <joint name="f_mid" type="fixed">
    <parent link="l2"/><child link="l2b"/>
    <origin xyz="0.02 0.03 0.15" rpy="0.5 0 -0.25"/>
  </joint>
  <joint name="j3" type="continuous">
    <parent link="l2b"/><child link="l3"/>
    <origin xyz="0 0.1 0.05" rpy="-0.3 0.2 0.1"/>
    <axis xyz="1 0 0"/>
  </joint>
  <joint name="j4" type="prismatic">
    <parent link="l3"/><child link="l4"/>
    <origin xyz="0 0 0.12" rpy="0 0 0.7"/>
    <axis xyz="0 1.2 1.6"/>
    <limit lower="-0.05" upper="0.1" effort="10" velocity="1"/>
  </joint>
  <joint name="j5" type="revolute">
    <parent link="l4"/><child link="l5"/>
    <origin xyz="0.08 0 0.03"/>
    <limit lower="-1" upper="1" effort="10" velocity="1"/>
  </joint>
  <joint name="f_tool" type="fixed">
    <parent link="l5"/><child link="tool"/>
    <origin xyz="0 0 0.07" rpy="0.2 0.3 0.4"/>
  </joint>
</robot>
"""

UNSEEN_CASES = {
    # --ee-link: (expected ee, expected joints, expected limits); the arm has a side branch, so the
    # end effector must be named (issue 10: several leaves without --ee-link are refused)
    "tool": (
        "tool",
        ["j1", "j2", "j3", "j4", "j5"],
        [(-2.5, 2.5), (-2.0, 1.5), (-math.pi, math.pi), (-0.05, 0.1), (-1, 1)],
    ),
    "side_tip": ("side_tip", ["j1", "j2", "j_side"], [(-2.5, 2.5), (-2.0, 1.5), (-1, 1)]),
    "l2b": ("l2b", ["j1", "j2"], [(-2.5, 2.5), (-2.0, 1.5)]),
}


@pytest.fixture(scope="module")
def unseen_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("unseen") / "unseen.urdf"
    path.write_text(UNSEEN_URDF)
    return path


@pytest.mark.parametrize("ee_arg", list(UNSEEN_CASES), ids=["tool_ee", "side_branch_ee", "fixed_mid_ee"])
def test_unseen_arm_gen_data_matches_pybullet(unseen_file: Path, tmp_path: Path, ee_arg: str | None) -> None:
    ee, joints, limits = UNSEEN_CASES[ee_arg]
    out = tmp_path / "x.parquet"
    argv = ["gen-data", "--urdf", str(unseen_file), "--samples", "500", "--seed", "3", "--out", str(out)]
    if ee_arg is not None:
        argv += ["--ee-link", ee_arg]
    main(argv)

    table = pq.read_table(out)
    q = np.array(table.column("q").combine_chunks().flatten()).reshape(-1, len(joints))
    pose = np.array(table.column("pose").combine_chunks().flatten()).reshape(-1, 9)
    assert q.shape == (500, len(joints))
    meta = json.loads(table.schema.metadata[b"dcmik"])
    assert meta["arm"]["ee_link"] == ee and meta["arm"]["joint_names"] == joints
    lo, hi = np.array(limits).T
    np.testing.assert_array_equal(meta["arm"]["lower"], lo)
    np.testing.assert_array_equal(meta["arm"]["upper"], hi)
    assert (q >= lo).all() and (q <= hi).all()
    # the samples really use the ranges (the continuous joint all of [-pi, pi])
    assert (q.min(axis=0) < lo + 0.05 * (hi - lo)).all() and (q.max(axis=0) > hi - 0.05 * (hi - lo)).all()

    _, path = xml_path(UNSEEN_URDF, ee)
    scale = xml_scale(path)
    assert meta["arm"]["scale"] == pytest.approx(scale, rel=1e-12)

    ref = pybullet_direct_poses(str(unseen_file), joints, ee, scale, q)
    err_data = np.abs(pose - ref).max()
    assert err_data < 1e-5

    arm = urdf_arm(unseen_file, ee_link=ee_arg)
    ours = torch_poses(arm, q)
    err_torch = np.abs(ours - ref).max()
    assert err_torch < 1e-5
    yd = yourdfpy_poses(str(unseen_file), joints, "base_link", ee, scale, q)
    assert np.abs(ours - yd).max() < 1e-12
    print(f"unseen -> {ee}: dataset vs pybullet {err_data:.3g}, torch vs pybullet {err_torch:.3g}")


def test_unseen_arm_structure(unseen_file: Path) -> None:
    arm = urdf_arm(unseen_file, ee_link="tool")
    assert arm.base_link == "base_link" and arm.ee_link == "tool" and arm.dof == 5
    assert arm.joint_names == ("j1", "j2", "j3", "j4", "j5")
    again = Arm.from_json(json.loads(json.dumps(arm.to_json())))
    q = torch.from_numpy(arm.sample_joints(50, np.random.default_rng(0)))
    assert torch.equal(again.forward_kinematics(q), arm.forward_kinematics(q))


def test_unseen_arm_prismatic_moves_by_q_times_axis(unseen_file: Path) -> None:
    """j4's axis (0, 1.2, 1.6) has norm 2: PyBullet and yourdfpy move the child by q * axis."""
    arm = urdf_arm(unseen_file, ee_link="l4")
    q0 = np.zeros((1, 4))
    q1 = q0.copy()
    q1[0, 3] = 0.05
    p0, p1 = torch_poses(arm, q0)[0, :3], torch_poses(arm, q1)[0, :3]
    assert np.linalg.norm(p1 - p0) * arm.scale == pytest.approx(0.1, rel=1e-12)


def test_unseen_arm_fixed_only_path_is_refused(unseen_file: Path) -> None:
    with pytest.raises(DcmikError, match="no movable joint"):
        urdf_arm(unseen_file, ee_link="sensor")


# --- malformed URDFs ------------------------------------------------------------------------------

_TWO_LINKS = '<robot name="r"><link name="a"/><link name="b"/>{joints}</robot>'
_JOINT = '<joint name="{name}" type="{type}"><parent link="{parent}"/><child link="{child}"/>{body}</joint>'
_LIM = '<origin xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1"/>'


def _one(type_: str = "revolute", body: str = _LIM, parent: str = "a", child: str = "b") -> str:
    joint = _JOINT.format(name="j", type=type_, parent=parent, child=child, body=body)
    return _TWO_LINKS.format(joints=joint)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "cannot parse"),
        ("<robot", "cannot parse"),
        ("not xml", "cannot parse"),
        (_one(child="zz"), "unknown child link 'zz'"),
        (_one(parent="zz"), "unknown parent link 'zz'"),
        (
            _TWO_LINKS.format(
                joints=_JOINT.format(name="j1", type="revolute", parent="a", child="b", body=_LIM)
                + _JOINT.format(name="j2", type="revolute", parent="a", child="b", body=_LIM)
            ),
            "child of several joints",
        ),
        (_one(body='<origin xyz="0 0 1"/>'), "no <limit>"),
        (_one(type_="prismatic", body='<origin xyz="0 0 1"/>'), "no <limit>"),
        (_one(body=_LIM.replace('lower="-1" upper="1"', 'lower="1" upper="-1"')), "lower limit above upper"),
        (_one(body=_LIM + '<axis xyz="0 0 0"/>'), "zero axis"),
        (_one(type_="floating"), "unsupported type"),
        (_one(type_="fixed", body='<origin xyz="0 0 1"/>'), "no movable joint"),
        (_one(body=_LIM.replace("0 0 1", "0 0 0")), "zero length"),
        ('<robot name="r"><link name="a"/><link name="b"/></robot>', "one root link"),
    ],
)
def test_malformed_urdf_is_refused(text: str, message: str) -> None:
    with pytest.raises(DcmikError, match=message):
        urdf_arm_from_text(text)


def test_revolute_with_limit_but_no_bounds_gets_pi() -> None:
    arm = urdf_arm_from_text(_one(body='<origin xyz="0 0 1"/><limit effort="1" velocity="1"/>'))
    assert (arm.lower, arm.upper) == ((-math.pi,), (math.pi,))


def test_pybullet_load_error_says_why() -> None:
    """A side-branch joint that PyBullet refuses: the message carries PyBullet's own reason."""
    text = _TWO_LINKS.replace('<link name="b"/>', '<link name="b"/><link name="c"/>').format(
        joints=_JOINT.format(name="j", type="revolute", parent="a", child="b", body=_LIM)
        + _JOINT.format(name="side", type="revolute", parent="a", child="c", body="")
    )
    arm = urdf_arm_from_text(text, ee_link="b")
    with pytest.raises(DcmikError, match=r"PyBullet cannot load the URDF: .*does not specify limits"):
        PyBulletArm(arm)


def test_several_end_links_need_an_ee_link() -> None:
    """Without --ee-link a tree with several leaves is refused, listing them (no silent finger)."""
    with pytest.raises(DcmikError, match="choose one with ee_link") as info:
        urdf_arm("franka_panda/panda.urdf")
    root = ET.fromstring(resolve_urdf_path("franka_panda/panda.urdf").read_text())
    parents = {j.find("parent").get("link") for j in root.findall("joint")}
    leaves = [link.get("name") for link in root.findall("link") if link.get("name") not in parents]
    assert len(leaves) > 1 and all(leaf in str(info.value) for leaf in leaves)
