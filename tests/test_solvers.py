"""The inverse solvers (docs/design.md §6): gradients, steps, feedback, restarts, locks, limits, batching."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
import torch

from dcmik_cli.errors import DcmikError
from dcmik_cli.geometry.arms import Arm, chain_arm, urdf_arm, urdf_arm_from_text
from dcmik_cli.geometry.kinematics import pose_errors
from dcmik_cli.learning.model import ModelConfig, PoseModel
from dcmik_cli.solving.solvers import (
    SOLVERS,
    SolveConfig,
    Solver,
    SolveResult,
    damped_step,
    fast_exact,
    input_gradient,
    jacobian,
    parse_lock,
    pose_weights,
    solve,
    solve_sequence,
)

F64 = torch.float64
METHODS = ("gradient", "lm", "exact")


@pytest.fixture(scope="module")
def chain3() -> Arm:
    return chain_arm(3)


@pytest.fixture(scope="module")
def panda() -> Arm:
    return urdf_arm("franka_panda/panda.urdf", ee_link="panda_hand")


def true_model(arm: Arm) -> Callable[[torch.Tensor], torch.Tensor]:
    return lambda q: arm.forward_kinematics(q)


def targets_of(arm: Arm, n: int, seed: int, spread: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Poses of ``n`` random joint vectors (within ``spread`` of the range about the middle)."""
    q = arm.sample_joints(n, np.random.default_rng(seed))
    q = arm.middle() + spread * (q - arm.middle())
    with torch.no_grad():
        return q, arm.forward_kinematics(torch.from_numpy(q)).numpy()


def within_limits(arm: Arm, q: np.ndarray) -> bool:
    lo, hi = arm.limits()
    return bool(np.all(q >= lo) and np.all(q <= hi))


def np_rot_err(pose: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Geodesic angle ``(...,)`` between the orientations of two pose arrays ``(..., 9)`` (z axis at 3:6,
    x axis at 6:9), from the rotation matrices' skew part and trace (no dcmik code)."""

    def rotation(p: np.ndarray) -> np.ndarray:
        zax, xax = p[..., 3:6], p[..., 6:9]
        return np.stack([xax, np.cross(zax, xax), zax], axis=-1)  # columns x, y, z

    R = np.swapaxes(rotation(pose), -1, -2) @ rotation(target)
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    skew = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    return np.arctan2(np.linalg.norm(skew, axis=-1) / 2.0, cos)


def score(r: SolveResult) -> np.ndarray:
    return np.where(r.converged, 0.0, 1e6) + r.pos_err + r.rot_err


# --- derivatives ------------------------------------------------------------------------------
def test_bptt_input_gradient_matches_finite_differences() -> None:
    torch.manual_seed(0)
    model = PoseModel(ModelConfig(blocks=3, cells=2, step_width=3)).double().eval()
    with torch.no_grad():  # make the tiny untrained model's outputs depend clearly on the inputs
        for p in model.parameters():
            p.mul_(3.0)
    q = torch.randn(4, 9, dtype=F64)
    target = torch.randn(4, 9, dtype=F64)
    W = torch.diag(pose_weights(0.5))

    def loss(qq: torch.Tensor) -> torch.Tensor:  # per target: ½ (y − z)ᵀ W (y − z)
        d = model(qq) - target
        return 0.5 * ((d @ W) * d).sum(-1)

    _, g = input_gradient(model, q, lambda y: (y - target) @ W, F64)
    eps = 1e-6
    fd = torch.stack([(loss(q + eps * e) - loss(q - eps * e)) / (2 * eps) for e in torch.eye(9, dtype=F64)], -1)
    assert torch.allclose(g, fd, atol=1e-8, rtol=1e-6), (g - fd).abs().max()
    assert g.abs().max() > 1e-3  # not trivially zero
    # and the nine-VJP Jacobian agrees with the same finite differences, on the fused BPTT path
    y, J = jacobian(model, q, F64)
    Jfd = torch.stack([(model(q + eps * e) - model(q - eps * e)) / (2 * eps) for e in torch.eye(9, dtype=F64)], -1)
    assert torch.allclose(J, Jfd, atol=1e-8)
    assert torch.allclose(y, model(q).detach())


PRISMATIC_URDF = """<robot name="slide">
  <link name="base"/><link name="a"/><link name="b"/><link name="tip"/>
  <joint name="j0" type="revolute"><parent link="base"/><child link="a"/>
    <origin xyz="0 0 0.3" rpy="0.1 0 0"/><axis xyz="0 0 1"/><limit lower="-2" upper="2"/></joint>
  <joint name="j1" type="prismatic"><parent link="a"/><child link="b"/>
    <origin xyz="0.2 0 0" rpy="0 0.3 0"/><axis xyz="1 0 0"/><limit lower="-0.1" upper="0.2"/></joint>
  <joint name="j2" type="revolute"><parent link="b"/><child link="tip"/>
    <origin xyz="0 0.1 0.2" rpy="0 0 0.2"/><axis xyz="0 1 1"/><limit lower="-2" upper="2"/></joint>
</robot>"""


@pytest.mark.parametrize("which", ["chain3", "chain4", "panda", "prismatic"])
def test_analytic_jacobian_equals_autograd(which: str, panda: Arm) -> None:
    arm = {"chain3": chain_arm(3), "chain4": chain_arm(4), "panda": panda}.get(which) or urdf_arm_from_text(
        PRISMATIC_URDF
    )
    q = torch.from_numpy(arm.sample_joints(16, np.random.default_rng(1)))
    pose, J = arm.jacobian(q)
    y_ref, J_ref = jacobian(true_model(arm), q)
    assert torch.allclose(pose, y_ref, atol=1e-12)
    assert torch.allclose(J, J_ref, atol=1e-12)


# --- one exact step against a numpy reference ---------------------------------------------------
@pytest.mark.parametrize("which", ["chain3", "chain4", "panda"])
def test_one_exact_step_matches_numpy_reference(which: str, panda: Arm) -> None:
    arm = {"chain3": chain_arm(3), "chain4": chain_arm(4), "panda": panda}[which]
    rng = np.random.default_rng(3)
    q0 = arm.middle() + 0.3 * (arm.sample_joints(1, rng)[0] - arm.middle())
    q_goal = q0 + 0.05 * rng.standard_normal(arm.dof)  # near q0: the first step is accepted

    def fk(q: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return arm.forward_kinematics(torch.from_numpy(q)).numpy()

    z = fk(q_goal)
    lam, rot_weight, gamma = 0.03, 0.5, np.array([0.9] * 3 + [0.7] * 6)
    h = 1e-6
    J = np.stack([(fk(q0 + h * e) - fk(q0 - h * e)) / (2 * h) for e in np.eye(arm.dof)], axis=1)  # (9, dof)
    W = np.diag([1.0] * 3 + [rot_weight] * 6)
    e = gamma * (z - fk(q0))
    delta = np.linalg.solve(J.T @ W @ J + lam * np.eye(arm.dof), J.T @ W @ e)
    config = SolveConfig(
        method="exact",
        iterations=1,
        damping=lam,
        rot_weight=rot_weight,
        gamma_pos=0.9,
        gamma_rot=0.7,
        pos_tol=1e-12,
        rot_tol=1e-12,
    )
    r = solve(arm, z[None], config, start=q0)
    assert r.iterations[0] == 1
    np.testing.assert_allclose(r.q[0], q0 + delta, atol=1e-7)


def test_damped_step_dual_form_equals_primal() -> None:
    gen = torch.Generator().manual_seed(0)
    J = torch.randn(5, 9, 14, dtype=F64, generator=gen)
    e = torch.randn(5, 9, dtype=F64, generator=gen)
    w, lam = pose_weights(0.5), torch.full((5,), 0.05, dtype=F64)
    free = torch.ones(14, dtype=torch.bool)
    free[[2, 7]] = False
    d = damped_step(J, e, w, lam, free)
    Jw = torch.sqrt(w)[:, None] * J * free
    ref = torch.linalg.solve(Jw.mT @ Jw + 0.05 * torch.eye(14, dtype=F64), Jw.mT @ (torch.sqrt(w) * e)[..., None])
    assert torch.allclose(d, ref[..., 0], atol=1e-10)
    assert torch.all(d[:, [2, 7]] == 0)


# --- feedback ------------------------------------------------------------------------------------
OFFSET = torch.tensor([0.04, -0.03, 0.02, 0, 0, 0, 0, 0, 0], dtype=F64)


def biased_models(arm: Arm) -> dict[str, Callable[[torch.Tensor], torch.Tensor]]:
    scale = torch.tensor([1.08] * 3 + [1.0] * 6, dtype=F64)
    return {
        "offset": lambda q: arm.forward_kinematics(q) + OFFSET,
        "scaled": lambda q: arm.forward_kinematics(q) * scale,
    }


@pytest.mark.parametrize("bias", ["offset", "scaled"])
@pytest.mark.parametrize("method", ["gradient", "lm"])
def test_feedback_reaches_the_true_target_with_a_biased_model(chain3: Arm, method: str, bias: str) -> None:
    q_goal, z = targets_of(chain3, 6, seed=5, spread=0.4)
    model = biased_models(chain3)[bias]
    start = chain3.middle() + 0.2 * (q_goal - chain3.middle())  # a start in the goal's basin
    its = 300 if method == "gradient" else 100
    fb = solve(chain3, z, SolveConfig(method=method, iterations=its), model=model, start=start)
    assert fb.converged.all() and (fb.pos_err < 1e-3).all(), (fb.pos_err, fb.rot_err)
    nofb = solve(chain3, z, SolveConfig(method=method, iterations=its, feedback=False), model=model, start=start)
    assert not nofb.converged.any()
    # pure network inversion stops where the *model* meets the target: the biased answer
    with torch.no_grad():
        y = model(torch.from_numpy(nofb.q))
    model_pos_err, _ = pose_errors(y, torch.from_numpy(z))
    assert (model_pos_err.numpy() < 2e-3).all()
    assert (nofb.pos_err > 0.02).all()


# --- restarts, locks, limits ---------------------------------------------------------------------
@pytest.mark.parametrize("method", METHODS)
def test_restarts_return_the_best_start_and_ties_go_to_the_lowest_index(chain3: Arm, method: str) -> None:
    _, z = targets_of(chain3, 30, seed=11)
    model = true_model(chain3)
    its = 60
    one = solve(chain3, z, SolveConfig(method=method, iterations=its), model=model)
    many = solve(chain3, z, SolveConfig(method=method, iterations=its, restarts=3, seed=4), model=model)
    assert many.restart is not None and many.restart.shape == (30,)
    assert set(np.unique(many.restart)) <= {0, 1, 2, 3}
    base = many.restart == 0
    assert base.any() and not base.all()  # both cases occur on these targets
    # start 0 runs as it would alone until its target is solved (docs/design.md §6.1), so where it wins
    # the answer is the lone solve's: to rounding, since a row's last bits depend on whether a vector
    # kernel's body or its scalar tail computed it (its place in the batch; seen on AVX2, not AVX-512)
    np.testing.assert_allclose(many.q[base], one.q[base], rtol=0, atol=1e-12)
    np.testing.assert_allclose(many.pos_err[base], one.pos_err[base], rtol=0, atol=1e-12)
    # a random start wins only with a success (which stops the target's rows) or by beating start 0
    # strictly: argmin gives a tie to the lowest index
    assert np.all(many.converged[~base] | (score(many)[~base] < score(one)[~base]))
    assert np.all(many.converged >= one.converged)  # restarts never lose a success
    assert np.all(many.converged | (score(many) <= score(one)))
    assert many.converged.sum() > one.converged.sum()  # these targets include some the middle misses
    # locking every joint leaves nothing to solve: refused (issue 13)
    with pytest.raises(DcmikError, match="locks all 9"):
        solve(chain3, z, SolveConfig(method=method, iterations=3, restarts=3, lock=tuple(range(9))), model=model)


@pytest.mark.parametrize("method", METHODS)
def test_locked_joints_keep_their_start_exactly_and_limits_hold(chain3: Arm, method: str) -> None:
    _, z = targets_of(chain3, 8, seed=2)
    lo, hi = chain3.limits()
    start = chain3.sample_joints(8, np.random.default_rng(9))
    start[0] = hi + 0.5  # outside the limits: projected first
    lock = (0, 4, 8)
    config = SolveConfig(method=method, iterations=40, lock=lock, restarts=2, trace_q=True)
    r = solve(chain3, z, config, model=true_model(chain3), start=start)
    start_in = np.clip(start, lo, hi)
    assert np.array_equal(r.q[:, list(lock)], start_in[:, list(lock)])
    assert r.trace_q is not None
    assert np.array_equal(r.trace_q[:, :, list(lock)], np.broadcast_to(start_in[:, list(lock)], (41, 8, 3)))
    assert within_limits(chain3, r.q) and within_limits(chain3, r.trace_q)
    # the free joints did move, and the solution's pose is its true forward kinematics
    assert not np.allclose(r.q, start_in)
    with torch.no_grad():
        np.testing.assert_allclose(r.pose, chain3.forward_kinematics(torch.from_numpy(r.q)).numpy(), atol=1e-12)


@pytest.mark.parametrize("method", METHODS)
def test_solutions_stay_within_limits_when_the_target_pulls_outwards(panda: Arm, method: str) -> None:
    _, z = targets_of(panda, 10, seed=8)
    z[:, :3] *= 1.3  # partly beyond the workspace: the joints press against their limits
    r = solve(panda, z, SolveConfig(method=method, iterations=40, restarts=1, trace_q=True), model=true_model(panda))
    assert within_limits(panda, r.q)
    assert r.trace_q is not None and within_limits(panda, r.trace_q)


@pytest.mark.parametrize("method", METHODS)
def test_unreachable_target_ends_finite_and_not_converged(chain3: Arm, method: str) -> None:
    _, z = targets_of(chain3, 3, seed=4)
    z[:, :3] = 2.0 * z[:, :3] / np.linalg.norm(z[:, :3], axis=1, keepdims=True)  # 2 arm lengths away
    r = solve(chain3, z, SolveConfig(method=method, iterations=60, restarts=2, trace=True), model=true_model(chain3))
    assert not r.converged.any()
    for value in (r.q, r.pose, r.pos_err, r.rot_err, r.mse_curve, r.trace_pos_err, r.trace_rot_err):
        assert np.all(np.isfinite(value))
    assert np.all(r.pos_err >= 1.0 - 1e-9)  # the arm has length 1
    start_pe, start_re = pose_errors(chain3.forward_kinematics(torch.from_numpy(chain3.middle())), torch.from_numpy(z))
    assert np.all(r.pos_err + r.rot_err < 0.9 * (start_pe + start_re).numpy())  # it did get closer
    assert np.all(r.pos_err < 1.6)
    assert within_limits(chain3, r.q)


# --- batching ------------------------------------------------------------------------------------
@pytest.mark.parametrize("method", METHODS)
def test_batched_solve_equals_one_target_at_a_time(chain3: Arm, method: str) -> None:
    _, z = targets_of(chain3, 5, seed=21)
    start = chain3.sample_joints(5, np.random.default_rng(22))
    config = SolveConfig(method=method, iterations=50)
    model = true_model(chain3)
    batch = solve(chain3, z, config, model=model, start=start)
    for i in range(5):
        one = solve(chain3, z[i : i + 1], config, model=model, start=start[i])
        np.testing.assert_allclose(one.q[0], batch.q[i], atol=1e-10, rtol=0)
        assert one.iterations[0] == batch.iterations[i]
        assert one.converged[0] == batch.converged[i]


def test_a_solve_split_in_parts_and_concatenated_is_the_whole(chain3: Arm) -> None:
    """SolveResult.concat of the parts of a split solve (as processes split it, with first_target) is
    the whole call's result in every field, the per-target MSE trace included; select is its inverse."""
    from dataclasses import fields

    _, z = targets_of(chain3, 7, seed=5)
    config = SolveConfig(method="exact", iterations=25, restarts=2, trace_q=True, seed=3)
    whole = solve(chain3, z, config)
    parts = [solve(chain3, z[a:b], config, first_target=a) for a, b in ((0, 3), (3, 7))]
    joined = SolveResult.concat(parts)
    for f in fields(SolveResult):
        if f.name == "seconds":
            assert joined.seconds == max(p.seconds for p in parts)
            continue
        a, b = getattr(whole, f.name), getattr(joined, f.name)
        if f.name == "out_of_moves":  # a plant's model-first rounds only (test_model_first.py)
            assert a is None and b is None
            continue
        assert a is not None and b is not None, f.name
        if f.name == "mse_curve":  # a weighted mean of the parts' means: equal to rounding
            np.testing.assert_allclose(b, a, rtol=1e-12, atol=0)
            np.testing.assert_allclose(b, whole.trace_mse.mean(axis=1), rtol=1e-12, atol=0)
        elif np.asarray(a).dtype.kind == "f":
            # batched BLAS may round by batch size (MKL's bmm on an AMD host differs by 4e-15 between a
            # batch of 7 and one of 3): the parts' joint values equal the whole's to rounding
            assert np.asarray(b).shape == np.asarray(a).shape, f.name
            np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-12, err_msg=f.name)
        else:  # which rows converged, stalled, how long they ran: exactly the whole's
            np.testing.assert_array_equal(b, a, err_msg=f.name)
    assert joined.trace_mse is not None and joined.trace_mse.shape == (26, 7)
    back = joined.select(slice(3, 7))
    for f in fields(SolveResult):
        if f.name not in ("seconds", "mse_curve"):
            np.testing.assert_array_equal(getattr(back, f.name), getattr(parts[1], f.name), err_msg=f.name)
    np.testing.assert_allclose(back.mse_curve, parts[1].mse_curve, rtol=1e-12, atol=0)
    # a sequence keeps every target's trace too (it dropped trace_mse when its fields were listed by hand)
    seq = solve_sequence(chain3, z[:3], SolveConfig(method="exact", iterations=10))
    assert seq.trace_mse is not None and seq.trace_mse.shape == (11, 3)
    np.testing.assert_allclose(seq.trace_mse.mean(axis=1), seq.mse_curve, rtol=1e-12, atol=0)


@pytest.mark.parametrize("method", METHODS)
def test_curves_and_traces_follow_the_best_pose_so_far(chain3: Arm, method: str) -> None:
    _, z = targets_of(chain3, 4, seed=1)
    r = solve(chain3, z, SolveConfig(method=method, iterations=30, trace_q=True), model=true_model(chain3))
    assert r.mse_curve.shape == (31,)
    assert r.trace_pos_err is not None and r.trace_pos_err.shape == (31, 4)
    assert r.trace_rot_err is not None and r.trace_rot_err.shape == (31, 4)
    assert r.trace_q is not None and r.trace_q.shape == (31, 4, 9)
    assert np.all(r.trace_q[0] == chain3.middle())
    np.testing.assert_array_equal(r.trace_q[-1], r.q)
    # the curves are the true errors of the traced joints (forward kinematics of trace_q, errors in numpy)
    with torch.no_grad():
        poses = chain3.forward_kinematics(torch.from_numpy(r.trace_q.reshape(-1, 9))).numpy().reshape(31, 4, 9)
    np.testing.assert_allclose(r.mse_curve, ((poses - z) ** 2).mean(axis=(1, 2)), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(r.trace_pos_err, np.linalg.norm(poses[..., :3] - z[:, :3], axis=-1), atol=1e-12)
    np.testing.assert_allclose(r.trace_rot_err, np_rot_err(poses, z), atol=1e-7)
    # each row's best pose so far never gets worse: its score (success first, then pos_err + rot_err) —
    # the order restarts are chosen by — is non-increasing, for every method, momentum or not
    ok = (r.trace_pos_err <= 1e-3) & (r.trace_rot_err <= 0.01)
    trace_score = np.where(ok, 0.0, 1e6) + r.trace_pos_err + r.trace_rot_err
    assert np.all(np.diff(trace_score, axis=0) <= 0), np.diff(trace_score, axis=0).max()
    assert np.all(trace_score[-1] < trace_score[0])  # and every row did improve


# --- success ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("which", ["chain3", "panda"])
def test_exact_solves_99_percent_of_random_targets(which: str, chain3: Arm, panda: Arm) -> None:
    arm = chain3 if which == "chain3" else panda
    _, z = targets_of(arm, 200, seed=100)
    r = solve(arm, z, SolveConfig(method="exact", iterations=100, restarts=4))
    assert np.all(r.iterations <= 100)
    # success judged on the returned joints alone, not on the solver's own flags or errors: their true
    # pose (PyBullet for the Panda), the errors in numpy, the thresholds of docs/design.md §4
    if which == "panda":
        from dcmik_cli.geometry.arms.pybullet import PyBulletArm

        with PyBulletArm(arm) as sim:
            pose = sim.poses(r.q)
    else:
        with torch.no_grad():
            pose = arm.forward_kinematics(torch.from_numpy(r.q)).numpy()
    pos_err = np.linalg.norm(pose[:, :3] - z[:, :3], axis=1)
    rot_err = np_rot_err(pose, z)
    success = (pos_err <= 1e-3) & (rot_err <= 0.01)
    assert success.mean() >= 0.99, success.mean()
    # and the solver's report agrees with that judgement (dcmik's kinematics and PyBullet's differ by
    # < 1e-6: a flag may differ only that close to a threshold)
    tol = 1e-6 if which == "panda" else 1e-9
    np.testing.assert_allclose(r.pos_err, pos_err, atol=tol)
    np.testing.assert_allclose(r.rot_err, rot_err, atol=tol)
    margin = np.minimum(np.abs(pos_err - 1e-3), np.abs(rot_err - 0.01))
    assert np.all((r.converged == success) | (margin <= tol))
    assert abs(r.success_rate - success.mean()) <= np.mean(margin <= tol)


def test_gradient_with_an_exact_model_converges(chain3: Arm) -> None:
    _, z = targets_of(chain3, 40, seed=31)
    r = solve(chain3, z, SolveConfig(method="gradient", iterations=300, restarts=2), model=true_model(chain3))
    assert r.success_rate >= 0.9, r.success_rate
    plain = solve(chain3, z, SolveConfig(method="gradient", iterations=60, metric_every=0), model=true_model(chain3))
    assert plain.mse_curve[-1] < 0.1 * plain.mse_curve[0]  # the paper's plain loss descends too


@pytest.mark.parametrize("every", [1, 3])
def test_gradient_read_off_the_refresh_jacobian_equals_back_propagation(
    chain3: Arm, every: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """After a metric refresh the step's gradient is ``Jᵀ M (y − z̃)`` from the refresh; it must be the
    gradient a forward and backward pass gives at the same joints (float64: to rounding)."""
    from dcmik_cli.solving.solvers import gradient as gradient_module

    model = true_model(chain3)  # float64 and well conditioned: the steps stay below the step cap
    _, z = targets_of(chain3, 12, seed=8)
    config = SolveConfig(method="gradient", iterations=12, restarts=1, metric_every=every, inner_steps=2)
    passes: list[int] = []
    real = gradient_module.input_gradient

    def counted(*args: object, **kwargs: object) -> tuple[torch.Tensor, torch.Tensor]:
        passes.append(args[1].shape[0])  # type: ignore[union-attr]
        return real(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(gradient_module, "input_gradient", counted)
    read_off = solve(chain3, z, config, model=model)
    reused = sum(passes)
    refresh = gradient_module.GradientSolver.refresh_metric

    def stale(self: gradient_module.GradientSolver, rows: torch.Tensor, q: torch.Tensor) -> None:
        refresh(self, rows, q)
        self.fresh[rows] = False  # force a forward and backward pass for every gradient

    monkeypatch.setattr(gradient_module.GradientSolver, "refresh_metric", stale)
    passes.clear()
    backprop = solve(chain3, z, config, model=model)
    assert sum(passes) > reused  # the refresh's Jacobian did save passes
    np.testing.assert_allclose(read_off.q, backprop.q, atol=1e-10)
    np.testing.assert_allclose(read_off.mse_curve, backprop.mse_curve, rtol=1e-8, atol=1e-14)


def test_a_float32_pose_model_runs_every_method(chain3: Arm) -> None:
    torch.manual_seed(0)
    model = PoseModel(ModelConfig(blocks=2, cells=2, step_width=3)).eval()
    _, z = targets_of(chain3, 3, seed=3)
    for method in ("gradient", "lm"):
        r = solve(chain3, z, SolveConfig(method=method, iterations=5, restarts=1), model=model)
        assert r.q.dtype == np.float64 and np.all(np.isfinite(r.q)) and within_limits(chain3, r.q)


# --- bad input -------------------------------------------------------------------------------------
def test_bad_settings_and_inputs_raise_dcmik_errors(chain3: Arm) -> None:
    for kwargs in (
        {"method": "newton"},
        {"iterations": 0},
        {"restarts": -1},
        {"eta": 0.0},
        {"momentum": 1.0},
        {"lock": (1, 1)},
        {"damping": float("nan")},
        {"step_cap": 0.0},
        {"step_cap": 1.5},
        {"step_cap": float("inf")},
    ):
        with pytest.raises(DcmikError):
            SolveConfig(**kwargs)  # type: ignore[arg-type]
    assert SolveConfig(step_cap=1.0).step_cap == 1.0  # the whole range in one step is allowed
    _, z = targets_of(chain3, 2, seed=0)
    model = true_model(chain3)
    with pytest.raises(DcmikError, match="out of range"):
        solve(chain3, z, SolveConfig(lock=(9,)), model=model)
    with pytest.raises(DcmikError, match="needs a model"):
        solve(chain3, z, SolveConfig(method="lm"))
    with pytest.raises(DcmikError, match="9 values"):
        solve(chain3, z[:, :8], SolveConfig(method="exact"))
    bad = z.copy()
    bad[1, 4] = np.nan
    with pytest.raises(DcmikError, match="NaN"):
        solve(chain3, bad, SolveConfig(method="exact"))
    with pytest.raises(DcmikError, match="rows"):
        solve(chain3, z, SolveConfig(method="exact"), start=np.zeros((3, 9)))
    assert parse_lock("0, 3,8", 9) == (0, 3, 8)
    assert parse_lock(None, 9) == ()
    for text in ("a,b", "1,,2", "9", "-1", "2,2"):
        with pytest.raises(DcmikError):
            parse_lock(text, 9)


@pytest.mark.parametrize("method", ["lm", "gradient"])
def test_restarts_and_refreshes_share_one_jacobian_call_per_iteration(
    chain3: Arm, method: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    # restarted rows and rows due their Jacobian are served together when they next step: at most one
    # call of the model's Jacobian per iteration (before: one for the moved rows, one for the restarts)
    torch.manual_seed(0)
    model = PoseModel(ModelConfig(step_width=3)).double()  # untrained: many rows stall and restart
    events: list[str] = []  # "J": a call of the model's Jacobian; "|": the end of an iteration
    jacobian = PoseModel.jacobian
    solver = SOLVERS[method]
    after = solver.after_iteration

    def counted(self: PoseModel, q: torch.Tensor, mode: str = "auto") -> tuple[torch.Tensor, torch.Tensor]:
        events.append("J")
        return jacobian(self, q, mode)

    def ended(self: Solver, tau: int, rows: torch.Tensor, q: torch.Tensor) -> None:
        events.append("|")
        after(self, tau, rows, q)

    monkeypatch.setattr(PoseModel, "jacobian", counted)
    monkeypatch.setattr(solver, "after_iteration", ended)
    monkeypatch.setattr(fast_exact, "eligible", lambda *a, **k: False)  # the Python loop's batching
    _, z = targets_of(chain3, 12, seed=5)
    config = SolveConfig(method=method, iterations=20, restarts=3, patience=2, metric_every=1, seed=2)
    result = solve(chain3, z, config, model=model)
    assert result.restart is not None and (result.restart > 0).any()  # restarts did happen
    per_iteration = [len(part) for part in "".join(events).split("|")]
    assert events.count("|") == int(result.iterations.max())  # every iteration was seen
    assert events.count("J") > 0 and max(per_iteration) <= 1, per_iteration
