"""The lm solve in one compiled call (``fastkin.cpp``'s ``lm_solve``, :mod:`dcmik_cli.solving.solvers.fast_exact`):
its model Jacobian against the model's own (pure torch and the compiled steps) and finite differences,
its answers against the Python loop it replaces, and where it runs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from dcmik_cli.geometry.arms import urdf_arm
from dcmik_cli.kernels import fastkin
from dcmik_cli.learning.checkpoint import load_checkpoint
from dcmik_cli.learning.model import ModelConfig, PoseModel
from dcmik_cli.solving.solvers import SolveConfig, fast_exact, solve

pytestmark = pytest.mark.kernels(fastkin.ops() is not None, f"no compiled kinematics: {fastkin.build_error()}")


def _model(cell: str, dof: int, step_width: int, dtype: torch.dtype = torch.float32) -> PoseModel:
    torch.manual_seed(0)
    model = PoseModel(ModelConfig(cell=cell, blocks=5, cells=2, step_width=step_width)).to(dtype)
    with torch.no_grad():  # a normalisation that is not the identity, as a trained model's
        w = step_width
        model.set_normalisation(torch.full((w,), 0.1), torch.full((w,), 1.7), torch.randn(9) * 0.1, torch.rand(9) + 0.5)
    return model.eval()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("cell, dof, w", [("dcm", 7, 1), ("lstm", 7, 1), ("dcm", 6, 3), ("dcm", 8, 2)])
def test_kernel_jacobian_matches_the_model(cell: str, dof: int, w: int, dtype: torch.dtype, monkeypatch) -> None:
    model = _model(cell, dof, w, dtype)
    q = torch.randn(6, dof, dtype=torch.float64)
    net = fast_exact.model_tensors(model, dof, SolveConfig(method="lm"))
    assert net is not None
    J = fastkin.ops().net_jacobian(q, net)
    _, J_model = model.jacobian(q, "forward")  # the compiled steps
    monkeypatch.setenv("DCMIK_FASTCELL", "0")
    from dcmik_cli.kernels import fastcell

    monkeypatch.setattr(fastcell, "_state", {})
    _, J_pure = model.jacobian(q, "forward")  # the pure-torch steps
    tol = 2e-5 if dtype == torch.float32 else 1e-11
    scale = J_pure.abs().max().item()
    assert scale > 1e-3
    np.testing.assert_allclose(J.numpy(), J_model.double().numpy(), rtol=0, atol=tol * scale)
    np.testing.assert_allclose(J.numpy(), J_pure.double().numpy(), rtol=0, atol=tol * scale)
    if dtype == torch.float64:  # central differences of the model's own forward pass
        eps = 1e-6
        for j in range(dof):
            dq = torch.zeros_like(q)
            dq[:, j] = eps
            fd = (model(q + dq) - model(q - dq)) / (2 * eps)
            np.testing.assert_allclose(J[:, :, j].numpy(), fd.detach().numpy(), rtol=0, atol=1e-6 * scale)


def test_kernel_jacobian_of_a_panda_sized_model() -> None:
    """The lanes' path at the bench model's shape (24 blocks of 3 cells, 7 steps of 1 joint value, float32):
    every tile of matT_lanes, the tiles skipped before their directions enter, the float32 tanh."""
    torch.manual_seed(1)
    model = PoseModel(ModelConfig(cell="dcm", blocks=24, cells=3, step_width=1)).eval()
    with torch.no_grad():
        model.set_normalisation(torch.full((1,), 0.2), torch.full((1,), 1.5), torch.randn(9) * 0.1, torch.rand(9) + 0.5)
    q = torch.rand(16, 7, dtype=torch.float64) * 5 - 2.5
    net = fast_exact.model_tensors(model, 7, SolveConfig(method="lm"))
    assert net is not None
    J = fastkin.ops().net_jacobian(q, net)
    _, J_model = model.jacobian(q, "forward")
    scale = J_model.abs().max().item()
    assert scale > 1e-3
    np.testing.assert_allclose(J.numpy(), J_model.double().numpy(), rtol=0, atol=2e-5 * scale)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize(
    "cell, dof, w, blocks, cells",
    [("dcm", 7, 1, 5, 2), ("lstm", 7, 1, 5, 2), ("dcm", 6, 3, 5, 2), ("dcm", 7, 1, 24, 3)],
)
def test_kernel_forward_matches_the_model(
    cell: str, dof: int, w: int, blocks: int, cells: int, dtype: torch.dtype
) -> None:
    """The start pool's compiled forward pass (gated_forward_rows): PoseModel.forward within float32
    rounding (its activations a rational fit), in blocks of 128 rows and a short last one."""
    torch.manual_seed(2)
    model = PoseModel(ModelConfig(cell=cell, blocks=blocks, cells=cells, step_width=w)).to(dtype).eval()
    with torch.no_grad():
        model.set_normalisation(torch.full((w,), 0.1), torch.full((w,), 1.7), torch.randn(9) * 0.1, torch.rand(9) + 0.5)
    q = torch.rand(301, dof, dtype=torch.float64) * 6 - 3
    forward = fast_exact.pool_forward(model, dof)
    assert forward is not None
    y = forward(q)
    with torch.no_grad():
        ref = model(q)
    assert y.dtype == torch.float64 and y.shape == (301, 9)
    scale = ref.abs().max().item()
    np.testing.assert_allclose(y.numpy(), ref.numpy(), rtol=0, atol=(1e-5 if dtype == torch.float32 else 1e-12) * scale)
    np.testing.assert_array_equal(forward(q).numpy(), y.numpy())  # the same pool, the same poses
    np.testing.assert_allclose(forward(q[:5]).numpy(), y[:5].numpy(), rtol=0, atol=1e-5 * scale)
    assert fast_exact.pool_forward(_model("rnn", 7, 1), 7) is None  # not a gated cell: the model's own pass


def test_lm_solve_matches_the_loop(tiny_chain_model, monkeypatch) -> None:
    ck = load_checkpoint(tiny_chain_model)
    arm, model = ck.arm, ck.model
    config = SolveConfig(method="lm", iterations=60, restarts=3, lazy_restarts=True, patience=5, seed=2)
    assert fast_exact.eligible(arm, config, torch.device("cpu"), None, model)
    _, targets = arm.random_targets(40, np.random.default_rng(0))
    fast = solve(arm, targets, config, model=model)
    monkeypatch.setattr(fast_exact, "eligible", lambda *a, **k: False)
    ref = solve(arm, targets, config, model=model)
    assert ref.converged.mean() > 0.5  # a real test: most targets are solved
    np.testing.assert_array_equal(fast.converged, ref.converged)
    # rounding (the kernel's sums in another order) may send a search elsewhere; most take the same path
    ok = ref.converged
    same = (fast.iterations == ref.iterations) & (fast.restart == ref.restart)
    assert same[ok].mean() > 0.9
    np.testing.assert_allclose(fast.q[ok & same], ref.q[ok & same], rtol=0, atol=1e-3)
    assert abs(int(fast.plant_queries.sum()) - int(ref.plant_queries.sum())) <= 0.05 * ref.plant_queries.sum()
    np.testing.assert_allclose(fast.pose, arm.forward_kinematics(torch.from_numpy(fast.q)).numpy(), rtol=0, atol=1e-12)
    assert fast.mse_curve.shape == ref.mse_curve.shape and fast.trace_mse.shape == ref.trace_mse.shape


def test_lm_with_broyden_updates_and_a_start_pool_matches_the_loop(tiny_chain_model, monkeypatch) -> None:
    # the kernel takes jacobian_every > 1 (Broyden's update from the measured pose between fresh
    # Jacobians) and the loop's ranked start pool, and past LM_MAX_TARGETS where its Jacobians are few
    ck = load_checkpoint(tiny_chain_model)
    arm, model = ck.arm, ck.model
    _, targets = arm.random_targets(40, np.random.default_rng(1))
    cpu = torch.device("cpu")
    for change in ({"jacobian_every": 3}, {"start_pool": 256}, {"jacobian_every": 6, "start_pool": 256}):
        config = SolveConfig(method="lm", iterations=60, restarts=3, lazy_restarts=True, patience=5, seed=2, **change)
        assert fast_exact.eligible(arm, config, cpu, None, model, 40), change
        fast = solve(arm, targets, config, model=model)
        with monkeypatch.context() as m:
            m.setattr(fast_exact, "eligible", lambda *a, **k: False)
            ref = solve(arm, targets, config, model=model)
        assert ref.converged.mean() > 0.5, change
        np.testing.assert_array_equal(fast.converged, ref.converged, err_msg=str(change))
        same = (fast.iterations == ref.iterations) & (fast.restart == ref.restart)
        assert same[ref.converged].mean() > 0.9, change
        np.testing.assert_allclose(fast.q[same], ref.q[same], rtol=0, atol=1e-3, err_msg=str(change))
        assert abs(int(fast.plant_queries.sum()) - int(ref.plant_queries.sum())) <= 0.05 * ref.plant_queries.sum()
    many = fast_exact.LM_MAX_TARGETS + 1
    few = SolveConfig(method="lm", jacobian_every=fast_exact.LM_KERNEL_EVERY)
    assert fast_exact.eligible(arm, few, cpu, None, model, many)
    assert not fast_exact.eligible(arm, dataclasses.replace(few, jacobian_every=1), cpu, None, model, many)


def test_lm_runs_in_the_loop_where_the_kernel_does_not_apply() -> None:
    arm = urdf_arm("franka_panda/panda.urdf", ee_link="panda_hand")
    cpu = torch.device("cpu")
    model = _model("dcm", 7, 1)
    lm = SolveConfig(method="lm")
    assert fast_exact.eligible(arm, lm, cpu, None, model)
    for change in ({"feedback": False}, {"inner_steps": 2}, {"trace": True}):
        assert not fast_exact.eligible(arm, dataclasses.replace(lm, **change), cpu, None, model), change
    assert not fast_exact.eligible(arm, lm, cpu, object(), model)  # a plant measures the pose
    assert not fast_exact.eligible(arm, lm, cpu, None, _model("rnn", 7, 1))  # not a gated cell
    assert not fast_exact.eligible(arm, lm, cpu, None, lambda q: q)  # any other callable
