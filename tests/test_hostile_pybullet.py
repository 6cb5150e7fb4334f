"""Hostile input, third probe (issue 22), case 2: URDFs that dcmik accepts but PyBullet does not survive.

Bisected in their own processes (PyBullet 3.2.7): a serial chain of 122 joints agrees with dcmik's
kinematics (and yourdfpy's) to 1e-7, 123 to 127 joints give silently wrong poses (0.46 arm lengths off),
128 end in ``pybullet.error: getLinkState failed`` (200 and 1,000 were tracebacks, 10,000 a
segfault), a joint name of 2,047 bytes or a link name of 4,096 bytes segfaults. Those are refused
before PyBullet sees the file; what PyBullet does survive still works, and its poses there agree with
dcmik's own URDF kinematics (the independent reference).
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
from cli_run import dcmik_spawn

from dcmik_cli.errors import DcmikError
from dcmik_cli.geometry.arms import urdf_arm_from_text
from dcmik_cli.geometry.arms.pybullet import PyBulletArm
from dcmik_cli.geometry.urdf_checks import PYBULLET_MAX_JOINTS, PYBULLET_MAX_NAME, check_pybullet_limits

INERTIAL = '<inertial><mass value="1"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>'


def chain_urdf(joints: int, joint_name: str = "j") -> str:
    """A serial chain of ``joints`` revolute joints about alternating axes, 2 cm apart."""
    links = [f'<link name="l{i}">{INERTIAL}</link>' for i in range(joints + 1)]
    body = [
        f'<joint name="{joint_name}{i}" type="revolute"><parent link="l{i - 1}"/><child link="l{i}"/>'
        f'<origin xyz="0 0 0.02"/><axis xyz="{"0 1 0" if i % 2 else "1 0 0"}"/>'
        '<limit lower="-1" upper="1" effort="1" velocity="1"/></joint>'
        for i in range(1, joints + 1)
    ]
    return '<robot name="chain">\n' + "\n".join(links + body) + "\n</robot>\n"


def test_what_pybullet_survives_still_works_and_agrees_with_dcmik() -> None:
    arm = urdf_arm_from_text(chain_urdf(PYBULLET_MAX_JOINTS), source="chain122.urdf")
    q = arm.sample_joints(3, np.random.default_rng(0))
    with PyBulletArm(arm) as sim:
        pose = sim.poses(q)
    expected = arm.forward_kinematics(torch.from_numpy(q)).numpy()
    np.testing.assert_allclose(pose, expected, atol=1e-6)  # PyBullet works in float32 here and there
    long_name = "n" * (PYBULLET_MAX_NAME - 8)
    check_pybullet_limits(chain_urdf(3, joint_name=long_name))


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[subprocess.CompletedProcess[str], Path]]:
    """``gen-data --urdf`` of each case in its own process (a crash must not take pytest with it)."""
    cases = {
        "123_joints": chain_urdf(PYBULLET_MAX_JOINTS + 1),
        "1000_joints": chain_urdf(1000),
        "long_joint_name": chain_urdf(2, joint_name="n" * 2047),
        "long_link_name": chain_urdf(2).replace('"l1"', '"' + "m" * 4096 + '"'),
    }
    started = {}
    for case, text in cases.items():
        folder = tmp_path_factory.mktemp(case)
        (folder / "arm.urdf").write_text(text)
        args = ["gen-data", "--urdf", str(folder / "arm.urdf"), "--samples", "5", "--out", str(folder / "d.parquet")]
        started[case] = (dcmik_spawn(*args), args, folder)
    out = {}
    for case, (proc, args, folder) in started.items():
        stdout, stderr = proc.communicate(timeout=300)
        out[case] = (subprocess.CompletedProcess(args, proc.returncode, stdout, stderr), folder)
    return out


@pytest.mark.parametrize(
    ("case", "words"),
    [
        ("123_joints", "123 joints; PyBullet"),
        ("1000_joints", "1,000 joints; PyBullet"),
        ("long_joint_name", "<joint name> of 2,048 bytes"),
        ("long_link_name", "of 4,096 bytes"),
    ],
)
def test_urdfs_beyond_pybullet_are_refused_before_it_sees_them(case: str, words: str, runs: dict) -> None:
    r, folder = runs[case]
    assert r.returncode == 2, (r.returncode, r.stderr[-1500:])
    lines = r.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and words in lines[0], r.stderr[-1500:]
    assert "Traceback" not in r.stderr and len(lines[0]) < 400
    assert sorted(p.name for p in folder.iterdir()) == ["arm.urdf"]


def test_the_plant_checks_too() -> None:
    arm = urdf_arm_from_text(chain_urdf(PYBULLET_MAX_JOINTS + 1), source="chain123.urdf")
    with pytest.raises(DcmikError, match="at most 122"):
        PyBulletArm(arm)
