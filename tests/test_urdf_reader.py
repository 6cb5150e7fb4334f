"""The standard-library URDF reader (``dcmik_cli/geometry/arms/urdf_reader.py``, issue 21) against yourdfpy, the
parser it replaced and the tests' independent reference: the same robot (name, links, and every joint's
type, parent, child, origin, axis, limit and mimic, bit for bit) or the same refusal in the same words,
on every URDF the tests and the benches use (every file of PyBullet's data folder, dcmik's own arm, the
UR5 copy, the unseen arm, the generated chains) and on hostile text. That the arms built from it move
as PyBullet and yourdfpy say is ``tests/test_urdf.py``'s.
"""

from __future__ import annotations

import io
import logging
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yourdfpy
from test_hostile_pybullet import chain_urdf
from test_urdf import CRUSTCRAWLER, UNSEEN_URDF

from dcmik_cli.errors import DcmikError
from dcmik_cli.geometry.arms import pybullet_data_path, urdf_arm_from_text
from dcmik_cli.geometry.arms.urdf_reader import read_urdf
from pipelines.bench_anchors import ur5_path
from pipelines.bench_urdf import chain_urdf as bench_chain_urdf

REPO = Path(__file__).resolve().parents[1]


def reference(text: str) -> tuple[Any, ...]:
    """yourdfpy's reading of ``text`` as dcmik used it (no meshes, no scene, its log silenced):
    ``("refused", why)`` or ``("robot", name, links, joints)``."""
    logger = logging.getLogger("yourdfpy")
    saved = logger.level
    logger.setLevel(logging.CRITICAL + 1)
    try:
        robot = yourdfpy.URDF.load(
            io.BytesIO(text.encode("utf-8")),
            build_scene_graph=False,
            build_collision_scene_graph=False,
            load_meshes=False,
            load_collision_meshes=False,
        ).robot
    except Exception as exc:
        return ("refused", str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
    finally:
        logger.setLevel(saved)
    if not robot.links:
        return ("refused", "no links")
    joints = [
        (
            j.name,
            j.type,
            j.parent,
            j.child,
            np.eye(4) if j.origin is None else j.origin,
            j.axis,
            None if j.limit is None else (j.limit.lower, j.limit.upper, j.limit.effort, j.limit.velocity),
            j.mimic is not None,
        )
        for j in robot.joints
    ]
    return ("robot", robot.name, [link.name for link in robot.links], joints)


def ours(text: str) -> tuple[Any, ...]:
    try:
        robot = read_urdf(text, "SRC")
    except DcmikError as exc:
        prefix = "cannot parse URDF SRC: "
        assert str(exc).startswith(prefix), exc
        return ("refused", str(exc)[len(prefix) :])
    joints = [
        (
            j.name,
            j.type,
            j.parent,
            j.child,
            j.origin,
            j.axis,
            None if j.limit is None else (j.limit.lower, j.limit.upper, j.limit.effort, j.limit.velocity),
            j.mimic,
        )
        for j in robot.joints
    ]
    return ("robot", robot.name, list(robot.links), joints)


def assert_same(text: str) -> tuple[Any, ...]:
    expected, got = reference(text), ours(text)
    assert got[0] == expected[0], (got, expected)
    if got[0] == "refused":
        assert got == expected
        return got
    assert got[1:3] == expected[1:3]
    assert len(got[3]) == len(expected[3])
    for mine, theirs in zip(got[3], expected[3], strict=True):
        assert mine[:4] == theirs[:4] and mine[6:] == theirs[6:], (mine, theirs)
        for a, b in ((mine[4], theirs[4]), (mine[5], theirs[5])):  # origin, axis: bit for bit
            assert a.shape == b.shape and a.dtype == b.dtype == np.float64
            assert np.array_equal(a, b), (mine[0], a, b)
    return got


def _files() -> list[Path]:
    files = sorted(pybullet_data_path().rglob("*.urdf"))
    files += [Path(CRUSTCRAWLER), REPO / "tests" / "data" / "ur5.urdf"]
    ur5 = ur5_path()  # example-robot-data's UR5, which the bench uses where it is installed
    return files + ([ur5] if ur5 is not None else [])


def test_every_shipped_and_test_urdf_reads_as_yourdfpy_reads_it() -> None:
    files = _files()
    assert len(files) > 100  # PyBullet's data folder (about 1,100 files) is there
    robots = 0
    for path in files:
        text = path.read_text()
        try:
            ET.fromstring(text.encode("utf-8"))
        except ET.ParseError:  # refused before any parser (urdf_checks.py): yourdfpy would "recover" it
            continue
        robots += assert_same(text)[0] == "robot"
    assert robots > 100


@pytest.mark.parametrize(
    "text",
    [UNSEEN_URDF, chain_urdf(5), bench_chain_urdf(3)],
    ids=["unseen", "hostile-chain", "bench-chain"],
)
def test_the_tests_own_urdfs_read_as_yourdfpy_reads_them(text: str) -> None:
    assert assert_same(text)[0] == "robot"


BASE = """<?xml version="1.0" encoding="utf-8"?>
<robot name="r">
  <material name="grey"><color rgba="0.5 0.5 0.5 1"/></material>
  <link name="a">
    <inertial><origin xyz="0 0 0.1" rpy="0.1 0.2 0.3"/><mass value="1"/>
      <inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial>
    <visual><origin xyz="0 0 0.05"/><geometry><box size="0.1 0.1 0.1"/></geometry>
      <material name="m"><color rgba="1 0 0 1"/></material></visual>
    <collision><geometry><cylinder radius="0.05" length="0.1"/></geometry></collision>
  </link>
  <link name="b">
    <visual><geometry><sphere radius="0.02"/></geometry></visual>
    <collision><geometry><mesh filename="package://x/y.stl" scale="1 1 1"/></geometry></collision>
  </link>
  <joint name="j" type="revolute">
    <parent link="a"/><child link="b"/>
    <origin xyz="0.1 -0.2 0.3" rpy="0.4 -0.5 0.6"/><axis xyz="0 1 1"/>
    <limit lower="-1" upper="1" effort="10" velocity="2"/>
    <dynamics damping="0.1" friction="0"/>
    <calibration rising="0.1" falling="0.2"/>
    <safety_controller soft_lower_limit="-0.9" soft_upper_limit="0.9" k_position="1" k_velocity="1"/>
  </joint>
</robot>
"""

# (name, old, new): hostile or unusual variants of BASE, every ``old`` replaced by ``new`` (or each of
# several, given as tuples); each is well-formed XML (malformed XML is refused before any parser)
VARIANTS = [
    ("as_is", "", ""),
    ("no_robot_name", '<robot name="r">', "<robot>"),
    ("other_root_tag", "robot", "robat"),
    ("default_namespace", '<robot name="r">', '<robot xmlns="http://example.org/urdf" name="r">'),
    ("xacro_element", '<robot name="r">', '<robot xmlns:xacro="http://ros.org/wiki/xacro" name="r"><xacro:foo/>'),
    ("no_parent", '<parent link="a"/>', ""),
    ("no_child", '<child link="b"/>', ""),
    ("parent_without_link", '<parent link="a"/>', "<parent/>"),
    ("no_type", ' type="revolute"', ""),
    ("no_origin", '<origin xyz="0.1 -0.2 0.3" rpy="0.4 -0.5 0.6"/>', ""),
    ("origin_without_rpy", ' rpy="0.4 -0.5 0.6"', ""),
    ("origin_without_xyz", 'xyz="0.1 -0.2 0.3" ', ""),
    ("no_axis", '<axis xyz="0 1 1"/>', ""),
    ("axis_without_xyz", '<axis xyz="0 1 1"/>', "<axis/>"),
    ("two_origins", '<axis xyz="0 1 1"/>', '<axis xyz="0 1 1"/><origin xyz="9 9 9"/>'),
    ("no_limit", '<limit lower="-1" upper="1" effort="10" velocity="2"/>', ""),
    ("limit_without_bounds", 'lower="-1" upper="1" ', ""),
    ("limit_bad_effort", 'effort="10"', 'effort="ten"'),
    ("limit_two_efforts", 'effort="10"', 'effort="1 2"'),
    ("limit_bad_velocity", 'velocity="2"', 'velocity="fast"'),
    ("mimic", "<dynamics", '<mimic joint="x" multiplier="2" offset="0.1"/><dynamics'),
    ("mimic_bad_multiplier", "<dynamics", '<mimic joint="x" multiplier="two"/><dynamics'),
    ("mimic_bad_offset", "<dynamics", '<mimic joint="x" offset="o"/><dynamics'),
    ("calibration_bad", 'rising="0.1"', 'rising="up"'),
    ("safety_bad", 'k_velocity="1"', 'k_velocity="k"'),
    ("visual_no_geometry", '<geometry><box size="0.1 0.1 0.1"/></geometry>', ""),
    ("visual_empty_geometry", '<geometry><box size="0.1 0.1 0.1"/></geometry>', "<geometry> </geometry>"),
    ("unknown_shape", '<box size="0.1 0.1 0.1"/>', '<capsule radius="1" length="1"/>'),
    ("box_without_size", '<box size="0.1 0.1 0.1"/>', "<box/>"),
    ("box_bad_size", 'size="0.1 0.1 0.1"', 'size="0.1 x 0.1"'),
    ("box_commas", 'size="0.1 0.1 0.1"', 'size="0.1,0.1,0.1"'),
    ("cylinder_without_radius", 'radius="0.05" ', ""),
    ("cylinder_bad_length", 'length="0.1"', 'length="long"'),
    ("sphere_bad_radius", 'radius="0.02"', 'radius="r"'),
    ("sphere_without_radius", '<sphere radius="0.02"/>', "<sphere/>"),
    ("mesh_bad_scale", 'scale="1 1 1"', 'scale="1 a 1"'),
    ("mesh_one_scale", 'scale="1 1 1"', 'scale="2"'),
    ("mesh_empty_scale", 'scale="1 1 1"', 'scale=""'),
    ("mesh_no_filename", 'filename="package://x/y.stl" ', ""),
    ("namespaced_shape", '<box size="0.1 0.1 0.1"/>', '<u:box xmlns:u="http://example.org" size="1 1 1"/>'),
    ("visual_color_bad", 'rgba="1 0 0 1"', 'rgba="red"'),
    ("visual_color_no_rgba", '<color rgba="1 0 0 1"/>', "<color/>"),
    ("material_color_bad", 'rgba="0.5 0.5 0.5 1"', 'rgba="grey"'),
    ("collision_no_geometry", '<geometry><cylinder radius="0.05" length="0.1"/></geometry>', ""),
    ("inertia_defaults", 'ixx="1" ixy="0" ixz="0" ', ""),
    ("mass_without_value", '<mass value="1"/>', "<mass/>"),
    ("no_links", ("<link ", "</link>"), ("<lonk ", "</lonk>")),
    ("comment_in_geometry", "<geometry><sphere", "<geometry><!-- a comment --><sphere"),
    ("entity", '<?xml version="1.0" encoding="utf-8"?>\n<robot', '<!DOCTYPE robot [<!ENTITY L "a">]>\n<robot'),
    ("entity_used", '<parent link="a"/>', '<parent link="&#97;"/>'),
    ("cdata_and_unicode", '<link name="b">', '<link name="b\u00e9\u4e2d"><![CDATA[ text ]]>'),
    ("numbers_with_spaces", 'xyz="0.1 -0.2 0.3"', 'xyz="  0.1\t-0.2\n0.3 "'),
    ("large_angles", 'rpy="0.4 -0.5 0.6"', 'rpy="31.4 -1e3 6.02e2"'),
]


@pytest.mark.parametrize(("old", "new"), [v[1:] for v in VARIANTS], ids=[v[0] for v in VARIANTS])
def test_hostile_text_reads_or_is_refused_as_yourdfpy_does(
    old: str | tuple[str, ...], new: str | tuple[str, ...]
) -> None:
    text = BASE
    for a, b in zip((old,) if isinstance(old, str) else old, (new,) if isinstance(new, str) else new, strict=True):
        assert a in text
        text = text.replace(a, b)
    if "ENTITY" in text:  # an internal entity, expanded by both parsers
        text = text.replace('<parent link="a"/>', '<parent link="&L;"/>')
    ET.fromstring(text.encode("utf-8"))  # well-formed
    assert_same(text)


def test_a_refusal_of_the_reader_is_one_line_naming_the_file() -> None:
    with pytest.raises(DcmikError, match=r"^cannot parse URDF arm\.urdf: 'NoneType' object has no attribute 'get'$"):
        urdf_arm_from_text(BASE.replace('<parent link="a"/>', ""), source="arm.urdf")
    with pytest.raises(DcmikError, match=r"^cannot parse URDF arm\.urdf: could not convert string to float: 'ten'$"):
        urdf_arm_from_text(BASE.replace('effort="10"', 'effort="ten"'), source="arm.urdf")


def test_defaults_are_the_urdf_specs() -> None:
    """No origin is the identity, no axis (1, 0, 0), a limit's missing bound None."""
    text = '<robot name="r"><link name="a"/><link name="b"/><joint name="j" type="revolute">'
    text += '<parent link="a"/><child link="b"/><limit effort="1" velocity="1"/></joint></robot>'
    (joint,) = read_urdf(text).joints
    assert np.array_equal(joint.origin, np.eye(4)) and np.array_equal(joint.axis, [1.0, 0.0, 0.0])
    assert joint.limit is not None and (joint.limit.lower, joint.limit.upper) == (None, None)
    assert (joint.type, joint.parent, joint.child, joint.mimic) == ("revolute", "a", "b", False)


def test_a_processing_instruction_is_no_shape() -> None:
    """The one deliberate difference (urdf_reader.py's docstring): yourdfpy took ``<?x?>`` for the shape."""
    text = BASE.replace("<geometry><sphere", "<geometry><?x y?><sphere")
    assert reference(text)[0] == "refused" and "Unknown tag" in reference(text)[1]
    assert ours(text)[:3] == reference(BASE)[:3]
