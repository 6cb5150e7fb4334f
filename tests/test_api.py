"""The Python API (issue 10): the README example runs as written, and its answers put the real link
where asked — checked with PyBullet, not with dcmik's own kinematics."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from dcmik_cli.application.api import IK
from dcmik_cli.errors import DcmikError
from dcmik_cli.geometry.arms import chain_arm, urdf_arm
from dcmik_cli.geometry.arms.pybullet import PyBulletArm
from dcmik_cli.geometry.units import poses_from_metres
from dcmik_cli.learning.checkpoint import save_checkpoint
from dcmik_cli.learning.model import ModelConfig, PoseModel
from dcmik_cli.solving.solutions import solution_meta, write_solutions
from dcmik_cli.solving.solvers import SolveConfig, solve

# The README's "Python API" example, executed verbatim by test_readme_example.
README_EXAMPLE = """\
import numpy as np
from dcmik_cli import IK

ik = IK.from_urdf("franka_panda/panda.urdf", ee_link="panda_hand")  # load once
# x, y, z in metres, then the quaternion qx, qy, qz, qw: (1, 0, 0, 0) is the hand pointing down
sol = ik.solve([0.5, 0.1, 0.4, 1, 0, 0, 0], pos_tol_m=1e-4)
print("converged:", sol.converged[0], f"error {sol.pos_err_m[0] * 1000:.3f} mm {sol.rot_err[0]:.2g} rad")
for name, value in zip(sol.joint_names, sol.q[0]):
    print(f"{name:14s} {value:+.4f} rad {np.degrees(value):+8.2f} deg")

# a straight line, each point started from the answer before it: the joints move smoothly
line = np.linspace([0.5, -0.2, 0.4], [0.5, 0.2, 0.4], 20)
path, q = [], None
for point in line:
    q = ik.solve([*point, 1, 0, 0, 0], start=q, pos_tol_m=1e-4).q[0]
    path.append(q)
print("largest joint step:", np.abs(np.diff(path, axis=0)).max(), "rad")

# a tool frame fixed to the hand (0.105 m along its z axis: the Panda's grasp target), and the
# Jacobian (N, 6, dof): linear rows in metres per radian, then angular rows
grip = IK.from_urdf("franka_panda/panda.urdf", ee_link="panda_hand", tool=[0, 0, 0.105])
J = grip.jacobian(sol.q)
print("tool at", np.round(grip.fk(sol.q)[0][0], 4), "m; Jacobian", J.shape)
"""

DOWN = np.array([0.0, 0.0, -1.0])
TARGET = [0.5, 0.1, 0.4, 1.0, 0.0, 0.0, 0.0]


def test_readme_example(capsys: pytest.CaptureFixture[str]) -> None:
    namespace: dict = {}
    exec(compile(README_EXAMPLE, "README example", "exec"), namespace)
    out = capsys.readouterr().out
    assert "converged: True" in out and "panda_joint7" in out and "largest joint step" in out
    sol, ik = namespace["sol"], namespace["ik"]
    with PyBulletArm(ik.arm) as sim:
        ref = sim.poses(np.asarray(namespace["path"]))
    line = namespace["line"]
    np.testing.assert_allclose(ref[:, :3] * ik.arm.scale, line, atol=1e-3)
    assert np.arccos(np.clip(ref[:, 3:6] @ DOWN, -1, 1)).max() < 0.01
    assert np.abs(np.diff(namespace["path"], axis=0)).max() < 0.2
    assert sol.q.shape == (1, 7) and sol.joint_names[0] == "panda_joint1"
    # the tool frame is where PyBullet puts the hand's grasp target, 0.105 m along its z axis
    grasp = urdf_arm("franka_panda/panda.urdf", ee_link="panda_grasptarget")
    with PyBulletArm(grasp) as sim:
        np.testing.assert_allclose(namespace["grip"].fk(sol.q)[0], sim.poses(sol.q)[:, :3] * grasp.scale, atol=1e-5)
    assert namespace["J"].shape == (1, 6, 7) and "Jacobian (1, 6, 7)" in out


@pytest.mark.parametrize(
    ("urdf", "ee"), [("franka_panda/panda.urdf", "panda_hand"), ("kuka_iiwa/model.urdf", "lbr_iiwa_link_7")]
)
@pytest.mark.parametrize("tol", [None, 1e-4])
def test_gripper_down_at_half_a_metre_checked_by_pybullet(urdf: str, ee: str, tol: float | None) -> None:
    ik = IK.from_urdf(urdf, ee_link=ee)
    sol = ik.solve(TARGET, pos_tol_m=tol)
    assert sol.converged.all()
    with PyBulletArm(ik.arm) as sim:
        ref = sim.poses(sol.q)
    xyz_ref = ref[0, :3] * ik.arm.scale
    assert np.linalg.norm(xyz_ref - TARGET[:3]) < 1e-3  # within 1 mm, by PyBullet
    assert math.acos(min(1.0, float(ref[0, 3:6] @ DOWN))) < 0.01  # z axis down within 0.01 rad
    assert abs(float(ref[0, 6:9] @ [1.0, 0, 0]) - 1.0) < 1e-3  # and the x axis along the base's x
    np.testing.assert_allclose(sol.xyz[0], xyz_ref, atol=1e-5)
    assert sol.pos_err_m[0] == pytest.approx(np.linalg.norm(sol.xyz[0] - TARGET[:3]), abs=1e-9)
    lo, hi = ik.arm.limits()
    assert ((sol.q >= lo) & (sol.q <= hi)).all()


def test_many_poses_are_one_batch_like_single_calls() -> None:
    """Rows are independent: a batch gives what the same poses give one at a time."""
    ik = IK.from_chain(3)
    q = np.random.default_rng(1).uniform(-0.5, 0.5, (6, 9))
    xyz, quat = ik.fk(q)
    poses = np.concatenate([xyz, quat], axis=1)
    batch = ik.solve(poses, iterations=60)
    singles = [ik.solve(p, iterations=60) for p in poses]
    np.testing.assert_allclose(batch.q, np.concatenate([s.q for s in singles]), atol=1e-10)
    assert batch.converged.all() and len(batch) == 6
    np.testing.assert_allclose(batch.xyz, xyz, atol=2e-3)


def test_start_from_a_solution_file_and_from_a_model(tmp_path: Path) -> None:
    arm = chain_arm(2)
    torch.manual_seed(0)
    save_checkpoint(tmp_path / "m.pt", PoseModel(ModelConfig(blocks=2, cells=2, step_width=3)), arm, {}, [])
    ik = IK.from_model(tmp_path / "m.pt")
    assert ik.arm == arm and ik.model is not None
    xyz, quat = ik.fk(np.full(6, 0.2))
    pose = np.concatenate([xyz, quat], axis=1)
    sol = ik.solve(pose, method="lm", iterations=3)  # an untrained model: the plumbing is checked
    assert sol.q.shape == (1, 6) and sol.iterations[0] <= 3
    # the same steps as the solver core's lm on the same model (not the default method, nor exact)
    pose9, _ = poses_from_metres(arm, xyz, quat, "poses")
    core = solve(arm, torch.from_numpy(pose9), SolveConfig(method="lm", iterations=3), model=ik.model)
    np.testing.assert_array_equal(sol.q, core.q)
    assert not np.array_equal(sol.q, solve(arm, torch.from_numpy(pose9), SolveConfig(method="exact", iterations=3)).q)
    np.testing.assert_allclose(sol.xyz, ik.fk(sol.q)[0], atol=1e-12)  # the pose of its own joints
    exact = ik.solve(pose, method="exact", iterations=100)
    out = tmp_path / "s.json"
    write_solutions(out, exact.result.pose, exact.result, solution_meta(arm, SolveConfig(), exact.result, None))
    assert exact.converged.all()
    again = ik.solve(pose, method="exact", start=out, iterations=5)
    np.testing.assert_allclose(again.q, exact.q, atol=1e-12)  # started at the answer: it stays there
    assert again.iterations[0] == 0


@pytest.mark.parametrize(
    ("poses", "kw", "match"),
    [
        ([0.5, 0.1, 0.4, 1, 0], {}, "poses must be"),
        ([[0.5, 0.1, 0.4, 0, 0, 0, 0]], {}, "zero quaternion"),
        ([0.5, 0.1, np.nan], {}, "NaN"),
        ([0.5, 0.1, 0.4], {"position_only": False}, "no orientation"),
        (TARGET, {"method": "gradient"}, "^method gradient needs a model$"),  # a field, not a flag
        (TARGET, {"method": "newton"}, "method 'newton' is unknown"),
        (TARGET, {"bogus": 1}, "unknown solve option"),
        (TARGET, {"pos_tol": 1e-3, "pos_tol_m": 1e-3}, "^give pos_tol .arm lengths. or pos_tol_m .metres., not both$"),
        (TARGET, {"pos_tol_m": -1e-3}, "^pos_tol_m must be positive"),
    ],
)
def test_bad_input(poses, kw: dict, match: str) -> None:
    ik = IK.from_chain(2)
    with pytest.raises(DcmikError, match=match):
        ik.solve(poses, **kw)


def test_success_tolerance_is_one_mm_unless_given() -> None:
    """The API's default tolerance is the command line's, resolved once (application.success_pos_tol):
    1 mm on a URDF arm (metres), 1e-3 arm lengths on a chain; ``pos_tol`` in arm lengths as given. The
    per-call path and the application layer's (``_reference_solve``) finish the settings alike."""
    ik = IK.from_urdf("kuka_iiwa/model.urdf", ee_link="lbr_iiwa_link_7")
    for kw, metres in (({}, 1e-3), ({"pos_tol_m": 2e-4}, 2e-4), ({"pos_tol": 0.01}, 0.01 * ik.arm.scale)):
        for ik_solve in (ik.solve, ik._reference_solve):
            meta = ik_solve([0.5, 0.1, 0.4], method="exact", iterations=1, **kw).meta
            assert meta["solver"]["pos_tol"] * ik.arm.scale == pytest.approx(metres, rel=1e-12)
    chain = IK.from_chain(2)
    for chain_solve in (chain.solve, chain._reference_solve):
        assert chain_solve([0.4, 0.1, 0.3], iterations=1).meta["solver"]["pos_tol"] == pytest.approx(1e-3, rel=1e-12)


def test_position_only() -> None:
    ik = IK.from_urdf("kuka_iiwa/model.urdf", ee_link="lbr_iiwa_link_7")
    sol = ik.solve([0.5, 0.1, 0.4], pos_tol_m=1e-4)
    assert sol.position_only and sol.converged.all()
    with PyBulletArm(ik.arm) as sim:
        ref = sim.poses(sol.q)
    assert np.linalg.norm(ref[0, :3] * ik.arm.scale - [0.5, 0.1, 0.4]) < 1e-3


def test_fd_without_a_model_measures_the_arms_own_kinematics() -> None:
    """A model-free method on an arm with kinematics: the arm is its own plant (the API refused fd
    without a model when it tested ``method == "exact"``); the answer is checked by PyBullet."""
    ik = IK.from_urdf("franka_panda/panda.urdf", ee_link="panda_hand")
    q_goal = ik.arm.middle() + 0.3
    xyz, quat = ik.fk(q_goal)
    sol = ik.solve(np.concatenate([xyz, quat], axis=1), method="fd", iterations=100, pos_tol_m=1e-4)
    assert sol.converged.all() and sol.result.plant_queries is not None and sol.result.plant_queries[0] > 7
    with PyBulletArm(ik.arm) as sim:
        ref = sim.poses(sol.q)
    assert np.linalg.norm(ref[0, :3] * ik.arm.scale - xyz[0]) < 2e-4
