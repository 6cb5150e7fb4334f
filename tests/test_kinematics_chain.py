"""The analytic universal-joint chain (docs/design.md §1.1), pose errors (§1.3) and joint sampling.

The reference here is a plain numpy implementation of §1.1 written in this file from the design text
alone, with 4x4 homogeneous matrices (F_j = F_{j-1} · Rot(Rz(a) Ry(b) Rx(c)) · Trans(0, 0, 1/n)), so it
shares no code with dcmik_cli.geometry.kinematics.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dcmik_cli.errors import DcmikError
from dcmik_cli.geometry.arms import chain_arm
from dcmik_cli.geometry.kinematics import pose_errors

# --- independent reference ----------------------------------------------------------------------


def np_rz(t: float) -> np.ndarray:
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def np_ry(t: float) -> np.ndarray:
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def np_rx(t: float) -> np.ndarray:
    c, s = math.cos(t), math.sin(t)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def ref_chain_frames(q: np.ndarray) -> list[np.ndarray]:
    """Homogeneous frames F_1..F_n of the chain for one joint vector ``q (3n,)``."""
    n = len(q) // 3
    F = np.eye(4)
    frames = []
    for j in range(n):
        a, b, c = q[3 * j : 3 * j + 3]
        rot = np.eye(4)
        rot[:3, :3] = np_rz(a) @ np_ry(b) @ np_rx(c)
        trans = np.eye(4)
        trans[2, 3] = 1.0 / n
        F = F @ rot @ trans
        frames.append(F.copy())
    return frames


def ref_chain_pose(q: np.ndarray) -> np.ndarray:
    F = ref_chain_frames(np.asarray(q, dtype=np.float64))[-1]
    return np.concatenate([F[:3, 3], F[:3, 2], F[:3, 0]])


def random_q(n_joints: int, count: int, seed: int, spread: float = 1.0) -> np.ndarray:
    """Joint vectors inside the paper's limits (times ``spread``; > 1 leaves them)."""
    rng = np.random.default_rng(seed)
    half = np.tile([math.pi / 4, math.pi / 2, math.pi / 2], n_joints) * spread
    return rng.uniform(-half, half, size=(count, 3 * n_joints))


def rodrigues(axis: np.ndarray, angle: float) -> np.ndarray:
    u = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    K = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)


def pose_of(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    return np.concatenate([p, R[:, 2], R[:, 0]])


# --- forward kinematics ---------------------------------------------------------------------------


@pytest.mark.parametrize("n_joints", [1, 2, 5, 10])
def test_chain_fk_matches_numpy_reference_float64(n_joints: int) -> None:
    arm = chain_arm(n_joints)
    q = random_q(n_joints, 64, seed=n_joints)
    ours = arm.forward_kinematics(torch.from_numpy(q)).numpy()
    ref = np.stack([ref_chain_pose(row) for row in q])
    assert ours.shape == (64, 9)
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-12)


def test_chain_fk_outside_the_limits_is_still_the_chain() -> None:
    """FK is a function of the angles, not of the limits: values beyond them are not clamped."""
    arm = chain_arm(4)
    q = random_q(4, 32, seed=11, spread=2.5)
    ours = arm.forward_kinematics(torch.from_numpy(q)).numpy()
    ref = np.stack([ref_chain_pose(row) for row in q])
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-12)


@pytest.mark.parametrize("n_joints", [1, 5, 20])
def test_chain_fk_float32(n_joints: int) -> None:
    arm = chain_arm(n_joints)
    q = random_q(n_joints, 64, seed=100 + n_joints)
    out = arm.forward_kinematics(torch.from_numpy(q).float())
    assert out.dtype == torch.float32
    ref = np.stack([ref_chain_pose(row) for row in q])
    np.testing.assert_allclose(out.numpy(), ref, rtol=0, atol=2e-5)


@pytest.mark.parametrize("n_joints", [1, 3, 7])
def test_straight_chain_pose(n_joints: int) -> None:
    arm = chain_arm(n_joints)
    pose = arm.forward_kinematics(torch.zeros(arm.dof, dtype=torch.float64))
    expected = torch.tensor([0, 0, 1, 0, 0, 1, 1, 0, 0], dtype=torch.float64)
    torch.testing.assert_close(pose, expected, rtol=0, atol=1e-15)


def test_hand_worked_single_joint_poses() -> None:
    """Poses worked out by hand from §1.1 for one joint (segment length 1)."""
    arm = chain_arm(1)
    h, r = math.pi / 2, math.sqrt(0.5)
    cases = {
        # Ry(pi/2): z -> +x, x -> -z
        (0.0, h, 0.0): [1, 0, 0, 1, 0, 0, 0, 0, -1],
        # Rx(pi/2): z -> -y, x stays
        (0.0, 0.0, h): [0, -1, 0, 0, -1, 0, 1, 0, 0],
        # Rz(pi/4) alone only spins the segment about itself
        (math.pi / 4, 0.0, 0.0): [0, 0, 1, 0, 0, 1, r, r, 0],
        # Rz(pi/4) Ry(pi/2): the tip swings to the diagonal of the xy plane
        (math.pi / 4, h, 0.0): [r, r, 0, r, r, 0, 0, 0, -1],
    }
    for q, expected in cases.items():
        pose = arm.forward_kinematics(torch.tensor(q, dtype=torch.float64))
        np.testing.assert_allclose(pose.numpy(), expected, rtol=0, atol=1e-15, err_msg=str(q))


def test_two_joint_chain_bends_at_the_middle() -> None:
    """Second joint at Ry(pi/2): first half up z, second half along x; tip at (1/2, 0, 1/2)."""
    arm = chain_arm(2)
    q = torch.tensor([0, 0, 0, 0, math.pi / 2, 0], dtype=torch.float64)
    np.testing.assert_allclose(arm.forward_kinematics(q).numpy(), [0.5, 0, 0.5, 1, 0, 0, 0, 0, -1], rtol=0, atol=1e-15)
    pts = arm.joint_positions(q).numpy()
    np.testing.assert_allclose(pts, [[0, 0, 0], [0, 0, 0.5], [0.5, 0, 0.5]], rtol=0, atol=1e-15)


def test_joint_positions_match_reference_frames() -> None:
    arm = chain_arm(6)
    q = random_q(6, 8, seed=3)
    pts = arm.joint_positions(torch.from_numpy(q)).numpy()
    assert pts.shape == (8, 7, 3)
    for row, got in zip(q, pts, strict=True):
        ref = np.stack([np.zeros(3)] + [F[:3, 3] for F in ref_chain_frames(row)])
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)
    # segments all have length 1/n
    seg = np.linalg.norm(np.diff(pts, axis=-2), axis=-1)
    np.testing.assert_allclose(seg, 1 / 6, rtol=0, atol=1e-12)


def test_jacobian_matches_central_differences() -> None:
    arm = chain_arm(4)
    q0 = random_q(4, 3, seed=7)
    h = 1e-6
    for row in q0:
        J = torch.autograd.functional.jacobian(
            lambda q: arm.forward_kinematics(q), torch.from_numpy(row.copy())
        ).numpy()
        assert J.shape == (9, arm.dof)
        fd = np.empty((9, arm.dof))
        for i in range(arm.dof):
            e = np.zeros(arm.dof)
            e[i] = h
            fd[:, i] = (ref_chain_pose(row + e) - ref_chain_pose(row - e)) / (2 * h)
        np.testing.assert_allclose(J, fd, rtol=0, atol=1e-8)
        # the check is not vacuous: the tip moves with every joint value (the last joint's included,
        # which are left out here only because they move just the last, short segment)
        assert np.linalg.norm(J[:3, :-3], axis=0).min() > 1e-3


def test_batched_extra_dims_match_a_loop() -> None:
    arm = chain_arm(3)
    q = torch.from_numpy(random_q(3, 2 * 3 * 4, seed=5)).reshape(2, 3, 4, arm.dof)
    out = arm.forward_kinematics(q)
    assert out.shape == (2, 3, 4, 9)
    for idx in np.ndindex(2, 3, 4):
        single = arm.forward_kinematics(q[idx])
        assert single.shape == (9,)
        torch.testing.assert_close(out[idx], single, rtol=0, atol=1e-14)
        np.testing.assert_allclose(single.numpy(), ref_chain_pose(q[idx].numpy()), rtol=0, atol=1e-12)


def test_empty_batch_and_wrong_width() -> None:
    arm = chain_arm(2)
    assert arm.forward_kinematics(torch.zeros(0, 6, dtype=torch.float64)).shape == (0, 9)
    with pytest.raises(DcmikError):
        arm.forward_kinematics(torch.zeros(4, 5, dtype=torch.float64))
    with pytest.raises(DcmikError):
        arm.check_q(torch.zeros(9))


# --- pose errors ----------------------------------------------------------------------------------


@pytest.mark.parametrize("angle", [1e-8, 1e-6, 1e-4, 1e-2, 0.5, 1.0, 2.0, 3.0])
def test_rotation_error_is_the_rotation_angle(angle: float) -> None:
    rng = np.random.default_rng(int(angle * 1e9) % 2**32)
    for _ in range(5):
        R0 = rodrigues(rng.normal(size=3), rng.uniform(0, math.pi))
        axis = rng.normal(size=3)
        # rotating about an axis in the world frame or the body frame: both give the same angle
        R1 = rodrigues(axis, angle) @ R0
        R2 = R0 @ rodrigues(axis, angle)
        p = rng.normal(size=3)
        target = torch.from_numpy(pose_of(R0, p))
        for R in (R1, R2):
            pos_err, rot_err = pose_errors(torch.from_numpy(pose_of(R, p)), target)
            assert float(pos_err) == pytest.approx(0.0, abs=1e-15)
            assert float(rot_err) == pytest.approx(angle, rel=1e-6, abs=1e-12)


def test_rotation_error_near_pi_and_zero() -> None:
    R0 = rodrigues(np.array([1.0, 2.0, 3.0]), 0.7)
    target = torch.from_numpy(pose_of(R0, np.zeros(3)))
    _, same = pose_errors(target.clone(), target)
    assert float(same) == 0.0
    for angle in (math.pi - 1e-3, math.pi):
        est = torch.from_numpy(pose_of(rodrigues(np.array([0.0, 1.0, 1.0]), angle) @ R0, np.zeros(3)))
        _, rot_err = pose_errors(est, target)
        assert float(rot_err) == pytest.approx(angle, abs=1e-6)


def test_position_error_and_batching() -> None:
    rng = np.random.default_rng(1)
    R = rodrigues(rng.normal(size=3), 1.2)
    p = rng.normal(size=(4, 5, 3))
    dp = rng.normal(size=(4, 5, 3))
    target = torch.from_numpy(np.stack([[pose_of(R, x) for x in row] for row in p]))
    est = torch.from_numpy(np.stack([[pose_of(R, x) for x in row] for row in p + dp]))
    pos_err, rot_err = pose_errors(est, target)
    assert pos_err.shape == rot_err.shape == (4, 5)
    np.testing.assert_allclose(pos_err.numpy(), np.linalg.norm(dp, axis=-1), rtol=1e-12)
    np.testing.assert_allclose(rot_err.numpy(), 0.0, atol=1e-7)


def test_rotation_error_between_two_chain_poses() -> None:
    """The geodesic angle between two FK poses equals the angle of R_a^T R_b from its trace."""
    arm = chain_arm(3)
    q = torch.from_numpy(random_q(3, 50, seed=9))
    poses = arm.forward_kinematics(q)
    _, rot_err = pose_errors(poses[:25], poses[25:])
    for k in range(25):
        Ra = ref_chain_frames(q[k].numpy())[-1][:3, :3]
        Rb = ref_chain_frames(q[25 + k].numpy())[-1][:3, :3]
        cos = np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1)
        assert float(rot_err[k]) == pytest.approx(math.acos(cos), abs=1e-7)


# --- limits and sampling --------------------------------------------------------------------------


def test_default_limits_are_the_papers() -> None:
    arm = chain_arm(3)
    assert arm.dof == 9 and arm.scale == 1.0 and arm.joints == 3
    lo, hi = arm.limits()
    np.testing.assert_array_equal(lo, np.tile([-math.pi / 4, -math.pi / 2, -math.pi / 2], 3))
    np.testing.assert_array_equal(hi, np.tile([math.pi / 4, math.pi / 2, math.pi / 2], 3))
    np.testing.assert_array_equal(arm.middle(), np.zeros(9))


@pytest.mark.parametrize("s", [0.1, 0.25, 0.5, 1.0])
def test_angle_scale_shrinks_every_range(s: float) -> None:
    arm = chain_arm(2, angle_scale=s)
    lo, hi = arm.limits()
    full = np.tile([math.pi / 2, math.pi, math.pi], 2)
    np.testing.assert_allclose(hi - lo, s * full, rtol=1e-14)
    np.testing.assert_allclose(lo + hi, 0.0, atol=1e-15)  # still centred
    assert arm.angle_scale == pytest.approx(s)
    same = chain_arm(2).with_angle_scale(s)
    assert same.lower == arm.lower and same.upper == arm.upper


def test_angle_scales_compose() -> None:
    arm = chain_arm(1).with_angle_scale(0.5).with_angle_scale(0.5)
    assert arm.angle_scale == pytest.approx(0.25)
    np.testing.assert_allclose(arm.upper, [math.pi / 16, math.pi / 8, math.pi / 8], rtol=1e-14)


@pytest.mark.parametrize("s", [0.0, -0.5, 1.5, 1.0000001, math.nan, math.inf])
def test_bad_angle_scale_is_refused(s: float) -> None:
    with pytest.raises(DcmikError):
        chain_arm(2, angle_scale=s)
    with pytest.raises(DcmikError):
        chain_arm(2).with_angle_scale(s)


@pytest.mark.parametrize("n", [0, -1])
def test_bad_chain_size_is_refused(n: int) -> None:
    with pytest.raises(DcmikError):
        chain_arm(n)


def test_sample_joints_within_limits_and_deterministic() -> None:
    arm = chain_arm(4, angle_scale=0.3)
    lo, hi = arm.limits()
    q = arm.sample_joints(5000, np.random.default_rng(42))
    assert q.shape == (5000, 12) and q.dtype == np.float64
    assert (q >= lo).all() and (q <= hi).all()
    # uniform: it fills the ranges (within 1% of each end) and is centred
    width = hi - lo
    assert (q.min(axis=0) < lo + 0.01 * width).all() and (q.max(axis=0) > hi - 0.01 * width).all()
    np.testing.assert_allclose(q.mean(axis=0), 0.5 * (lo + hi), atol=0.03 * width.max())
    again = arm.sample_joints(5000, np.random.default_rng(42))
    assert again.tobytes() == q.tobytes()
    other = arm.sample_joints(5000, np.random.default_rng(43))
    assert not np.array_equal(other, q)


def test_sample_joints_chunked_stream_equals_one_draw() -> None:
    arm = chain_arm(3)
    whole = arm.sample_joints(1000, np.random.default_rng(0))
    rng = np.random.default_rng(0)
    parts = [arm.sample_joints(n, rng) for n in (1, 299, 300, 400)]
    assert np.concatenate(parts).tobytes() == whole.tobytes()
