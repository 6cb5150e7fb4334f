"""``--plant PLANT.json`` (issue 20): transmission error against the URDF's kinematics at the shifted
angles, gravity torques against the derivative of the potential energy (masses and centres of mass,
not PyBullet's inverse dynamics), the compliant pose, counted rows and bad files (one line)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pybullet as pb
import pytest
import torch

from dcmik_cli.errors import DcmikError
from dcmik_cli.geometry.arms import resolve_urdf_path, urdf_arm
from dcmik_cli.geometry.units import quat_to_matrix
from dcmik_cli.solving.plants import plant_from_spec

PANDA, EE = "franka_panda/panda.urdf", "panda_hand"


@pytest.fixture(scope="module")
def arm():
    return urdf_arm(PANDA, ee_link=EE)


def write(tmp_path: Path, spec: dict, name: str = "plant.json") -> str:
    path = tmp_path / name
    path.write_text(json.dumps(spec))
    return str(path)


def fk_metres(arm, theta: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        R, p = arm.end_effector(torch.from_numpy(theta))
    return np.concatenate([p.numpy() * arm.scale, R.numpy().reshape(len(theta), 9)], 1)


def plant_metres(plant, q: np.ndarray) -> np.ndarray:
    out = np.asarray(plant.measure_metres(q))
    return np.concatenate([out[:, :3], quat_to_matrix(out[:, 3:]).reshape(len(q), 9)], 1)


def test_transmission_error_is_the_urdf_at_the_shifted_angles(arm, tmp_path: Path) -> None:
    terms = {"panda_joint2": [[1, 0.002, 0.3], [3, 0.001, 1.0]], "panda_joint4": [[2, 0.003, -0.5]]}
    spec = write(tmp_path, {"urdf": str(resolve_urdf_path(PANDA)), "transmission": terms})
    q = arm.sample_joints(20, np.random.default_rng(0))
    theta = q.copy()
    theta[:, 1] += 0.002 * np.sin(q[:, 1] + 0.3) + 0.001 * np.sin(3 * q[:, 1] + 1.0)
    theta[:, 3] += 0.003 * np.sin(2 * q[:, 3] - 0.5)
    with plant_from_spec(spec, arm, EE) as plant:
        got = plant_metres(plant, q)
        assert plant.queries == 0  # measure_metres is the raw call; counting happens in poses()
        plant.poses(q[:3])
        assert plant.queries == 3
    assert np.abs(got - fk_metres(arm, theta)).max() < 1e-6
    assert np.abs(got - fk_metres(arm, q)).max() > 1e-4  # the error is there


def potential_gradient(urdf: str, theta: np.ndarray, joints: list[str], g: float = 9.81, h: float = 1e-6) -> np.ndarray:
    """∂V/∂θ by central differences, V = Σ m g z_com from PyBullet's link states and masses."""
    c = pb.connect(pb.DIRECT)
    try:
        body = pb.loadURDF(urdf, useFixedBase=True, flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=c)
        index = {
            pb.getJointInfo(body, i, physicsClientId=c)[1].decode(): i
            for i in range(pb.getNumJoints(body, physicsClientId=c))
        }
        links = range(pb.getNumJoints(body, physicsClientId=c))
        mass = [pb.getDynamicsInfo(body, i, physicsClientId=c)[0] for i in links]

        def V(values: np.ndarray) -> float:
            for name, v in zip(joints, values, strict=True):
                pb.resetJointState(body, index[name], float(v), physicsClientId=c)
            z = [pb.getLinkState(body, i, computeForwardKinematics=True, physicsClientId=c)[0][2] for i in links]
            return g * float(np.dot(mass, z))

        out = np.empty_like(theta)
        for n, row in enumerate(theta):
            for j in range(len(row)):
                e = np.zeros(len(row))
                e[j] = h
                out[n, j] = (V(row + e) - V(row - e)) / (2 * h)
        return out
    finally:
        pb.disconnect(physicsClientId=c)


def test_gravity_torque_is_the_potential_energys_gradient(arm, tmp_path: Path) -> None:
    urdf = str(resolve_urdf_path(PANDA))
    spec = write(tmp_path, {"urdf": urdf, "compliance": 1e-4})
    q = arm.sample_joints(6, np.random.default_rng(1))
    with plant_from_spec(spec, arm, EE) as plant:
        tau = plant.gravity_torque(q)
        got = plant_metres(plant, q)
    ref = potential_gradient(urdf, q, list(arm.joint_names))
    assert np.abs(tau).max() > 5.0  # N·m: the shoulder holds the arm
    assert np.abs(tau - ref).max() < 1e-4 * max(1.0, np.abs(ref).max())
    assert np.abs(got - fk_metres(arm, q - 1e-4 * ref)).max() < 1e-6  # the link sags by c·G


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ({"urdf": PANDA, "stiffness": 1}, "unknown key 'stiffness'"),
        ({"urdf": PANDA, "transmission": {"elbow": [[1, 0.001, 0]]}}, "names joint 'elbow'"),
        ({"urdf": PANDA, "transmission": {"panda_joint1": [[1, 0.001]]}}, "list of [n, amplitude, phase]"),
        ({"urdf": PANDA, "compliance": float("nan")}, "finite number"),
        ({"urdf": PANDA, "compliance": {"panda_joint9": 1e-4}}, "names joint 'panda_joint9'"),
        ({"transmission": {}}, "expected a JSON object"),
        ({"urdf": "missing.urdf"}, "not found"),
    ],
)
def test_bad_plant_files(arm, tmp_path: Path, spec: dict, message: str) -> None:
    with pytest.raises(DcmikError, match=message.replace("[", r"\[").replace("]", r"\]").replace("(", r"\(")) as exc:
        plant_from_spec(write(tmp_path, spec), arm, EE)
    assert "\n" not in str(exc.value)


def test_not_json(arm, tmp_path: Path) -> None:
    (tmp_path / "p.json").write_text("{not json")
    with pytest.raises(DcmikError, match="not a readable JSON"):
        plant_from_spec(str(tmp_path / "p.json"), arm, EE)
    with pytest.raises(DcmikError, match="file not found"):
        plant_from_spec(str(tmp_path / "none.json"), arm, EE)
