"""The compiled kinematics and exact solve (dcmik_cli/kernels/fastkin.py) against their references: the arms'
pure-torch kinematics, PyBullet, finite differences, and solvers/loop.py's pure-torch exact solve."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from kernels import need

from dcmik_cli.geometry.arms import chain_arm, urdf_arm, urdf_arm_from_text
from dcmik_cli.geometry.arms.pybullet import PyBulletArm
from dcmik_cli.kernels import fastkin
from dcmik_cli.solving.solvers import SolveConfig, solve
from dcmik_cli.solving.starts import default_start
from tests.test_urdf import CRUSTCRAWLER, UNSEEN_URDF

pytestmark = pytest.mark.kernels(fastkin.ops() is not None, f"no compiled kinematics: {fastkin.build_error()}")

ARMS = {
    "panda": lambda: urdf_arm("franka_panda/panda.urdf", ee_link="panda_hand"),
    "iiwa": lambda: urdf_arm("kuka_iiwa/model.urdf"),
    "crustcrawler4": lambda: urdf_arm(CRUSTCRAWLER),
    "ur5": lambda: urdf_arm(Path(__file__).parent / "data" / "ur5.urdf", ee_link="tool0"),
    "unseen-prismatic": lambda: urdf_arm_from_text(UNSEEN_URDF, ee_link="tool"),
    "chain5": lambda: chain_arm(5),
    "chain40": lambda: chain_arm(40),
}


@pytest.fixture(params=list(ARMS))
def arm(request: pytest.FixtureRequest):
    return ARMS[request.param]()


def pure(monkeypatch: pytest.MonkeyPatch, fn, *args):
    """``fn(*args)`` with the compiled kernels switched off (the pure-torch reference)."""
    with monkeypatch.context() as m:
        m.setenv("DCMIK_FASTKIN", "0")
        assert fastkin.ops() is None
        return fn(*args)


def test_fk_and_jacobian_match_pure_torch(arm, monkeypatch: pytest.MonkeyPatch) -> None:
    q = torch.from_numpy(arm.sample_joints(64, np.random.default_rng(0)))
    assert fastkin.fk(arm, q) is not None  # the compiled path is taken
    pose_c = arm.forward_kinematics(q)
    y_c, J_c = arm.jacobian(q)
    pose_t = pure(monkeypatch, arm.forward_kinematics, q)
    y_t, J_t = pure(monkeypatch, arm.jacobian, q)
    torch.testing.assert_close(pose_c, pose_t, rtol=0, atol=1e-12)
    torch.testing.assert_close(y_c, y_t, rtol=0, atol=1e-12)
    torch.testing.assert_close(J_c, J_t, rtol=0, atol=1e-11)
    # any batch shape; a graph to build takes pure torch
    torch.testing.assert_close(arm.forward_kinematics(q.view(8, 8, -1)), pose_c.view(8, 8, 9))
    assert fastkin.fk(arm, q.clone().requires_grad_(True)) is None
    assert fastkin.fk(arm, q.float()) is None


def test_jacobian_matches_finite_differences(arm) -> None:
    q = torch.from_numpy(arm.sample_joints(4, np.random.default_rng(1)))
    _, J = arm.jacobian(q)
    h = 1e-6
    for j in range(0, arm.dof, max(1, arm.dof // 9)):
        dq = torch.zeros_like(q)
        dq[:, j] = h
        fd = (arm.forward_kinematics(q + dq) - arm.forward_kinematics(q - dq)) / (2 * h)
        torch.testing.assert_close(J[:, :, j], fd, rtol=0, atol=1e-7)


def test_fk_matches_pybullet() -> None:
    for name in ("panda", "unseen-prismatic"):
        arm = ARMS[name]()
        q = arm.sample_joints(32, np.random.default_rng(2))
        with PyBulletArm(arm) as sim:
            ref = sim.poses(q)
        ours = arm.forward_kinematics(torch.from_numpy(q)).numpy()
        assert np.abs(ours - ref).max() < 1e-6


def _both(monkeypatch: pytest.MonkeyPatch, arm, targets, config: SolveConfig, **kw):
    fast = solve(arm, targets, config, **kw)
    with monkeypatch.context() as m:
        m.setenv("DCMIK_FASTKIN", "0")
        ref = solve(arm, targets, config, **kw)
    return fast, ref


CASES = {
    "plain": {},
    "restarts": {"restarts": 3},
    "lazy": {"restarts": 3, "lazy_restarts": True, "iterations": 150},
    "locked": {"restarts": 2, "lock": (1, 4)},
    "position_only": {"position_only": True, "restarts": 1},
    "tight": {"pos_tol": 1e-7, "rot_tol": 1e-6, "restarts": 2, "iterations": 60},
}


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("name", ["panda", "ur5", "unseen-prismatic", "chain5"])
def test_exact_solve_matches_the_loop(name: str, case: str, monkeypatch: pytest.MonkeyPatch) -> None:
    arm = ARMS[name]()
    config = SolveConfig(method="exact", **{"iterations": 100, "seed": 5, **CASES[case]})
    q = arm.sample_joints(12, np.random.default_rng(3))
    # reachable with the locked joints where they start (the default start: the middle, or near it)
    q[:, list(config.lock)] = default_start(arm)[list(config.lock)]
    targets = arm.forward_kinematics(torch.from_numpy(q))
    fast, ref = _both(monkeypatch, arm, targets, config)
    assert fast.converged.mean() > 0.5  # a real test: most targets are solved
    np.testing.assert_array_equal(fast.converged, ref.converged)
    # rounding (a different LU, the kinematics' order of operations) may send a search that fails on
    # another path; the solved ones take the same path, iteration for iteration
    ok = ref.converged
    np.testing.assert_array_equal(fast.restart[ok], ref.restart[ok])
    np.testing.assert_array_equal(fast.iterations[ok], ref.iterations[ok])
    np.testing.assert_array_equal(fast.plant_queries[ok], ref.plant_queries[ok])
    np.testing.assert_array_equal(fast.stalled[ok], ref.stalled[ok])
    np.testing.assert_allclose(fast.q[ok], ref.q[ok], rtol=0, atol=1e-7)
    np.testing.assert_allclose(fast.pose, arm.forward_kinematics(torch.from_numpy(fast.q)).numpy(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(fast.pos_err[ok], ref.pos_err[ok], rtol=1e-4, atol=1e-12)
    assert fast.mse_curve.shape == ref.mse_curve.shape and fast.trace_mse.shape == ref.trace_mse.shape
    np.testing.assert_allclose(fast.trace_mse[:, ok], ref.trace_mse[:, ok], rtol=1e-5, atol=1e-14)
    if ok.all():
        np.testing.assert_allclose(fast.mse_curve, ref.mse_curve, rtol=1e-5, atol=1e-14)


def test_unreachable_target_stalls_in_both(monkeypatch: pytest.MonkeyPatch) -> None:
    arm = ARMS["panda"]()
    _, targets = arm.random_targets(3, np.random.default_rng(4))
    targets = targets.copy()
    targets[1, :3] = [2.0, 0.0, 0.0]  # two arm lengths away: unreachable
    config = SolveConfig(method="exact", iterations=1_000_000_000, restarts=2, seed=1)
    fast, ref = _both(monkeypatch, arm, targets, config)
    for r in (fast, ref):
        assert r.converged.tolist() == [True, False, True]
        assert r.stalled.tolist() == [False, True, False]
        assert r.iterations[1] < 10_000
        assert len(r.mse_curve) == r.iterations.max() + 1  # longer than PAD_LIMIT: not padded
    np.testing.assert_array_equal(fast.iterations, ref.iterations)
    np.testing.assert_allclose(fast.q, ref.q, rtol=0, atol=1e-7)


def test_random_starts_are_the_loops(monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled restarts draw the loop's counter-based streams: a restart that wins from its first
    draw returns the same joints, and one that begins again draws what the loop draws."""
    arm = ARMS["crustcrawler4"]()
    _, targets = arm.random_targets(20, np.random.default_rng(6))
    config = SolveConfig(method="exact", iterations=80, restarts=4, patience=3, seed=9)
    fast, ref = _both(monkeypatch, arm, targets, config, first_target=7)
    assert (fast.restart > 0).any()
    np.testing.assert_array_equal(fast.restart, ref.restart)
    np.testing.assert_allclose(fast.q, ref.q, rtol=0, atol=1e-7)


def test_pose_to_xyzquat_matches_numpy() -> None:
    """units.pose9_to_metres' compiled path for a few rows against its numpy path, half turns included."""
    from dcmik_cli.geometry.units import HALF_TURN_W, axes_to_rotation, matrix_to_quat

    arm = ARMS["panda"]()
    _, poses = arm.random_targets(40, np.random.default_rng(8))
    half = np.array([[0.1, 0.2, 0.3, 0, 0, -1, 1, 0, 0], [0.1, 0.2, 0.3, 0, 0, 1, -1, 0, 0]], dtype=np.float64)
    poses = np.concatenate([poses, half])
    out = fastkin.pose_to_xyzquat(poses, arm.scale, HALF_TURN_W)
    np.testing.assert_allclose(out[:, :3], poses[:, :3] * arm.scale, rtol=0, atol=1e-15)
    np.testing.assert_allclose(out[:, 3:], matrix_to_quat(axes_to_rotation(poses)), rtol=0, atol=1e-12)


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("name", ["panda", "ur5", "unseen-prismatic", "chain5"])
def test_the_plain_library_solves_as_the_extension_bit_for_bit(name: str, case: str) -> None:
    """The torch-free exact solve (solvers/plain.py, the plain library) against the loop's compiled call
    (the torch extension): the same source and flags, so every field equal, whole turns (the UR5's ±2π
    joints) and a per-target start included."""
    from dcmik_cli.solving.solvers.plain import solve_plain

    need(fastkin.plain_library() is not None, f"the plain library did not build: {fastkin.plain_error()}")
    arm = ARMS[name]()
    config = SolveConfig(method="exact", **{"iterations": 100, "seed": 5, **CASES[case]})
    rng = np.random.default_rng(4)
    q = arm.sample_joints(12, rng)
    q[:, list(config.lock)] = default_start(arm)[list(config.lock)]
    targets = arm.forward_kinematics(torch.from_numpy(q)).numpy()
    for start in (None, arm.sample_joints(12, rng)):
        kernel = solve(arm, torch.from_numpy(targets), config, start=start, first_target=3)
        plain = solve_plain(arm, targets, config, start=start, first_target=3)
        assert plain is not None
        for field in ("q", "pose", "pos_err", "rot_err", "iterations", "converged", "restart", "plant_queries"):
            np.testing.assert_array_equal(getattr(plain, field), getattr(kernel, field), err_msg=field)
        for field in ("stalled", "mse_curve", "trace_mse"):
            np.testing.assert_array_equal(getattr(plain, field), getattr(kernel, field), err_msg=field)
            assert getattr(plain, field).dtype == getattr(kernel, field).dtype


def test_the_plain_librarys_kinematics_and_default_start_are_the_extensions() -> None:
    from dcmik_cli.solving.starts import manipulability, manipulability_array

    need(fastkin.plain_library() is not None, f"the plain library did not build: {fastkin.plain_error()}")
    for name in ("panda", "ur5", "chain5"):
        arm = ARMS[name]()
        q = arm.sample_joints(50, np.random.default_rng(6))
        pose, J = fastkin.plain_fk_jac(arm, q)
        ext_pose, ext_J = fastkin.ops().fk_jac(torch.from_numpy(q), fastkin.chain_tensor(arm))
        np.testing.assert_array_equal(pose, ext_pose.numpy())
        np.testing.assert_array_equal(J, ext_J.numpy())
        m = manipulability(arm, torch.from_numpy(q)).numpy()
        np.testing.assert_allclose(manipulability_array(arm, q), m, rtol=1e-10, atol=1e-14)
