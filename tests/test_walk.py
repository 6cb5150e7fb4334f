"""The serial-chain walk (dcmik_cli.geometry.walk) under the URDF arm and the calibration chain: the URDF
arm's frames bit for bit those of the walk it had before the primitive (a copy of that code below), the
calibration chain at zero parameters the URDF arm's frames, its derivatives in the parameters central
differences, per-row constants the rows walked one by one, and the SO(3) helpers' inverses."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from test_urdf import CRUSTCRAWLER, UNSEEN_URDF

from dcmik_cli.calibration.calibrate import calibration_chain
from dcmik_cli.geometry.arms import resolve_urdf_path, urdf_arm_from_text
from dcmik_cli.geometry.arms.urdf import UrdfArm
from dcmik_cli.geometry.kinematics import axis_angle_rotation, exp_so3, exp_so3_left_jacobian, skew, skew_vector
from dcmik_cli.geometry.units import matrix_to_rpy, rpy_to_matrix
from dcmik_cli.geometry.walk import fold_revolute

# (URDF file or text, ee link): fixed joints before, between and after movable ones, a prismatic joint, a
# movable last joint (no tail), a path ending on a fixed joint
CASES = [
    ("franka_panda/panda.urdf", "panda_leftfinger"),
    ("franka_panda/panda.urdf", "panda_hand"),
    ("kuka_iiwa/model.urdf", None),
    ("xarm/xarm6_robot.urdf", None),
    (CRUSTCRAWLER, None),
    (UNSEEN_URDF, "tool"),
    (UNSEEN_URDF, "side_tip"),
    (UNSEEN_URDF, "l2b"),
]
IDS = ["panda", "panda_hand", "iiwa", "xarm6", "crustcrawler4", "unseen_tool", "unseen_side", "unseen_fixed_end"]


def _text(source: str) -> str:
    return source if source.lstrip().startswith("<") else resolve_urdf_path(source).read_text()


def _arm(source: str, ee: str | None) -> UrdfArm:
    return urdf_arm_from_text(_text(source), ee_link=ee)


def walk_before(arm: UrdfArm, q: torch.Tensor, keep: bool) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """``UrdfArm._walk`` as it was before the walk became dcmik_cli.geometry.walk's (constants included),
    operation for operation: the reference the arm must still match to the last bit."""
    T_prev, axes, T_tail = arm._constants(q.dtype, q.device)
    x, y, z = axes.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).view(-1, 3, 3)
    A = T_prev[:, :3, :3]
    B = A @ K
    folded = torch.stack([A, B, B @ K], 1)
    batch = q.shape[:-1]
    R = torch.eye(3, dtype=q.dtype, device=q.device).expand(*batch, 3, 3)
    p = torch.zeros(*batch, 3, dtype=q.dtype, device=q.device)
    rotations, positions = [], []
    for i, spec in enumerate(arm.joint_specs):
        p = p + (R @ T_prev[i, :3, 3, None])[..., 0]
        if spec.type == "prismatic":
            R = R @ T_prev[i, :3, :3]
            p = p + q[..., i, None] * (R @ axes[i, :, None])[..., 0]
        else:
            A, B, C = folded[i]
            angle = q[..., i, None, None]
            R = R @ (A + torch.sin(angle) * B + (1.0 - torch.cos(angle)) * C)
        if keep:
            rotations.append(R)
            positions.append(p)
    p = p + (R @ T_tail[:3, 3, None])[..., 0]
    R = R @ T_tail[:3, :3]
    rotations.append(R)
    positions.append(p)
    return rotations, positions


@pytest.mark.parametrize(("source", "ee"), CASES, ids=IDS)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
def test_urdf_arm_walk_is_bit_for_bit_the_walk_before(source: str, ee: str | None, dtype: torch.dtype) -> None:
    arm = _arm(source, ee)
    q = torch.from_numpy(arm.sample_joints(96, np.random.default_rng(7))).to(dtype)
    for batch in (q, q.reshape(8, 12, arm.dof), q[0]):
        R_want, p_want = walk_before(arm, batch, keep=True)
        R, p = arm.frames(batch)
        assert torch.equal(R, torch.stack(R_want, -3))
        assert torch.equal(p, torch.stack(p_want, -2))
        R_want, p_want = walk_before(arm, batch, keep=False)
        R, p = arm.end_effector(batch)
        assert torch.equal(R, R_want[-1])
        assert torch.equal(p, p_want[-1] / arm.scale)


@pytest.mark.parametrize(("source", "ee"), CASES, ids=IDS)
def test_calibration_chain_at_zero_is_the_urdf_arm(source: str, ee: str | None) -> None:
    arm = _arm(source, ee)
    chain = calibration_chain(_text(source), ee, None, "test")
    q = torch.from_numpy(arm.sample_joints(64, np.random.default_rng(3)))
    zero = torch.zeros(chain.n_params, dtype=torch.float64)
    R_arm, p_arm = arm.frames(q)
    R, p = chain.end_effector(zero, q)
    assert (R - R_arm[:, -1]).abs().max() < 1e-12
    assert (p - p_arm[:, -1]).abs().max() < 1e-12
    R, p = chain.walk(chain.fold(chain.origins(zero)), q, movable_frames=True)
    assert R.shape == (64, arm.dof, 3, 3)
    assert (R - R_arm[:, :-1]).abs().max() < 1e-12
    assert (p - p_arm[:, :-1]).abs().max() < 1e-12


@pytest.mark.parametrize(("source", "ee"), [CASES[0], CASES[5]], ids=["panda", "unseen_tool"])
def test_calibration_chain_derivatives_are_central_differences(source: str, ee: str | None) -> None:
    """d (end-effector R, p) / d theta by autograd through the fold and the walk, against central
    differences of the same walk (every parameter kind: fixed, revolute and prismatic joints' six)."""
    chain = calibration_chain(_text(source), ee, None, "test")
    arm = _arm(source, ee)
    q = torch.from_numpy(arm.sample_joints(5, np.random.default_rng(4)))
    theta = torch.from_numpy(np.random.default_rng(5).normal(size=chain.n_params) * 0.05)

    def pose(th: torch.Tensor) -> torch.Tensor:
        R, p = chain.end_effector(th, q)
        return torch.cat([R.reshape(5, 9), p], 1)

    J = torch.func.jacrev(pose)(theta)  # (5, 12, P)
    h = 1e-6
    step = torch.eye(chain.n_params, dtype=torch.float64) * h
    fd = torch.stack([(pose(theta + e) - pose(theta - e)) / (2 * h) for e in step], -1)
    assert J.abs().max() > 0.1
    assert (J - fd).abs().max() < 1e-8


def test_per_row_constants_are_the_rows_walked_one_by_one() -> None:
    """Parameters one per row (the fit's per-row copy) give, row by row, the walk of that row's own
    shared constants."""
    chain = calibration_chain(UNSEEN_URDF, "tool", None, "test")
    arm = _arm(UNSEEN_URDF, "tool")
    q = torch.from_numpy(arm.sample_joints(6, np.random.default_rng(8)))
    theta = torch.from_numpy(np.random.default_rng(9).normal(size=(6, chain.n_params)) * 0.03)
    R, p = chain.end_effector(theta, q)
    Rf, pf = chain.walk(chain.fold(chain.origins(theta)), q, movable_frames=True)
    assert not torch.allclose(R[0], R[1])
    for i in range(6):
        R_i, p_i = chain.end_effector(theta[i], q[i : i + 1])
        assert (R[i] - R_i[0]).abs().max() < 1e-14
        assert (p[i] - p_i[0]).abs().max() < 1e-14
        Rf_i, pf_i = chain.walk(chain.fold(chain.origins(theta[i])), q[i : i + 1], movable_frames=True)
        assert (Rf[i] - Rf_i[0]).abs().max() < 1e-14
        assert (pf[i] - pf_i[0]).abs().max() < 1e-14


def test_fold_revolute_is_the_origin_times_rodrigues() -> None:
    rng = np.random.default_rng(10)
    axes = torch.nn.functional.normalize(torch.from_numpy(rng.normal(size=(4, 3))), dim=-1)
    R0 = exp_so3(torch.from_numpy(rng.normal(size=(4, 3))))
    angle = torch.from_numpy(rng.uniform(-math.pi, math.pi, size=4))
    A, B, C = fold_revolute(R0, axes).unbind(-3)
    got = A + torch.sin(angle)[:, None, None] * B + (1 - torch.cos(angle))[:, None, None] * C
    want = torch.stack([R0[k] @ axis_angle_rotation(axes[k], angle[k]) for k in range(4)])
    assert (got - want).abs().max() < 1e-14


def test_so3_helpers_invert() -> None:
    rng = np.random.default_rng(11)
    w = torch.from_numpy(rng.normal(size=(20, 3)))
    assert torch.equal(skew_vector(skew(w)), w)
    v = torch.from_numpy(rng.normal(size=(20, 3)))
    assert (skew(w) @ v[..., None])[..., 0].sub(torch.linalg.cross(w, v)).abs().max() < 1e-14
    # a rotation's skew part is sin θ times its axis
    small = w / w.norm(dim=-1, keepdim=True) * 0.7
    assert (skew_vector(exp_so3(small)) - math.sin(0.7) * small / 0.7).abs().max() < 1e-14
    rpy = rng.uniform([-3, -1.5, -3], [3, 1.5, 3], size=(20, 3))
    back = np.stack([matrix_to_rpy(R) for R in rpy_to_matrix(rpy)])
    assert np.abs(back - rpy).max() < 1e-12


def test_left_jacobian_is_the_integral_of_the_exponential() -> None:
    """``V(ω) = ∫₀¹ Exp(s ω) ds`` (Simpson's rule on 2001 points), and ``Exp`` is the same as exp_so3's,
    across the Taylor branch (θ below 1e-4) and far from it."""
    rng = np.random.default_rng(12)
    w = torch.from_numpy(rng.normal(size=(6, 3)))
    w[:2] *= 1e-6
    w[2] *= 0.0
    R, V = exp_so3_left_jacobian(w)
    assert torch.equal(R, exp_so3(w))
    s = torch.linspace(0.0, 1.0, 2001, dtype=torch.float64)
    E = exp_so3(s[:, None, None] * w[None])  # (2001, 6, 3, 3)
    weights = torch.ones(2001, dtype=torch.float64)
    weights[1:-1:2], weights[2:-1:2] = 4.0, 2.0
    integral = (weights[:, None, None, None] * E).sum(0) / (3.0 * 2000)
    assert (V - integral).abs().max() < 1e-12
