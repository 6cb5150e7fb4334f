"""The API's per-call path (issue 21): ``IK.solve`` of a few poses with the exact method makes one
compiled call (``fastkin.cpp``'s ``dcmik_exact_solve_metres``) with the settings' fixed work done once per
:class:`~dcmik_cli.application.api.IK`. Its reference is the application layer's path (``IK._reference_solve``,
:func:`~dcmik_cli.application.service.run_solve`), which every other call takes: the same answers, the same
refusals and warnings in the same words, the same metadata.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dcmik_cli.application import api
from dcmik_cli.application.api import IK, ReachWarning
from dcmik_cli.errors import DcmikError
from dcmik_cli.kernels import fastkin

pytestmark = pytest.mark.kernels(fastkin.ops() is not None, "the compiled kernels did not build")

UR5 = Path(__file__).parent / "data" / "ur5.urdf"
FIELDS = ("q", "converged", "pos_err_m", "rot_err", "xyz", "quat", "iterations")
RESULT = ("restart", "plant_queries", "stalled", "mse_curve", "trace_mse", "pose")


@pytest.fixture(scope="module")
def panda() -> IK:
    return IK.from_urdf("franka_panda/panda.urdf", ee_link="panda_hand")


def _near(ik: IK, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``(poses (n, 7) m and quaternions, starts (n, dof))``: poses of random joints and starts 0.05 rad off."""
    rng = np.random.default_rng(seed)
    q = ik.arm.sample_joints(n, rng)
    xyz, quat = ik.fk(q)
    lo, hi = ik.arm.limits()
    return np.concatenate([xyz, quat], axis=1), np.clip(q + rng.normal(0.0, 0.05, q.shape), lo, hi)


def _same(ik: IK, poses: Any, fast_path: bool = True, **kw: Any) -> api.IKSolution:
    """The per-call path's answer, checked against the application layer's for the same call; the call
    must have taken the per-call path (a declined call would be compared with itself), or, with
    ``fast_path=False``, must have declined it."""
    real, calls = api.run_solve, []

    def counted(*args: Any, **kwargs: Any) -> Any:
        calls.append(1)
        return real(*args, **kwargs)

    api.run_solve = counted
    try:
        fast = ik.solve(poses, **kw)
    finally:
        api.run_solve = real
    assert (calls == []) == fast_path, f"per-call path {'declined' if calls else 'taken'}: {sorted(kw)}"
    ref = ik._reference_solve(poses, **kw)
    for name in FIELDS:
        np.testing.assert_allclose(getattr(fast, name), getattr(ref, name), rtol=0, atol=1e-9, err_msg=name)
    for name in RESULT:
        np.testing.assert_allclose(getattr(fast.result, name), getattr(ref.result, name), atol=1e-9, err_msg=name)
    assert fast.position_only == ref.position_only and fast.joint_names == ref.joint_names
    meta, meta_ref = dict(fast.meta), dict(ref.meta)
    assert meta.pop("seconds") >= 0 and meta_ref.pop("seconds") >= 0
    assert meta == meta_ref
    return fast


def _takes_fast_path(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("the application layer ran: the per-call path was not taken")

    monkeypatch.setattr(api, "run_solve", refuse)


def test_one_pose_near_a_solution_takes_one_compiled_call(panda: IK, monkeypatch: pytest.MonkeyPatch) -> None:
    poses, starts = _near(panda, 3, 1)
    for i in range(3):
        sol = _same(panda, poses[i], start=starts[i], restarts=7, patience=5, iterations=200, seed=1, rot_tol=0.01)
        assert sol.converged[0] and sol.pos_err_m[0] <= 1e-3
    _takes_fast_path(monkeypatch)
    sol = panda.solve(poses[0], start=starts[0])
    assert sol.converged[0] and sol.q.shape == (1, panda.dof) and sol.quat.shape == (1, 4)


@pytest.mark.parametrize(
    "kw",
    [
        {},  # the default start, three lazy restarts
        {"position_only": True},
        {"lock": "0,6", "restarts": 2, "seed": 3},
        {"lazy_restarts": False, "restarts": 2, "iterations": 30},
        {"pos_tol_m": 1e-5, "rot_tol": 1e-4, "iterations": 50},
        {"pos_tol": 2e-3},  # arm lengths
        {"damping": 1e-2, "iterations": 4},  # a few iterations: most rows do not converge
    ],
)
def test_a_batch_equals_the_application_layer(panda: IK, kw: dict[str, Any]) -> None:
    poses, starts = _near(panda, 5, 2)
    _same(panda, poses, **kw)
    _same(panda, poses, start=starts, **kw)  # a start per pose
    _same(panda, poses, start=starts[0], **kw)  # one start for all
    _same(panda, poses[:, :3], **kw)  # positions only


def test_full_turn_joints_and_a_tool_come_back_as_the_reference_says() -> None:
    ur5 = IK.from_urdf(UR5, ee_link="tool0")
    poses, starts = _near(ur5, 4, 3)
    sol = _same(ur5, poses, start=starts, restarts=3)
    lo, hi = ur5.arm.limits()
    assert ((sol.q >= lo) & (sol.q <= hi)).all()
    tooled = IK.from_urdf("franka_panda/panda.urdf", ee_link="panda_hand", tool=[0, 0, 0.1])
    poses, starts = _near(tooled, 3, 4)
    _same(tooled, poses, start=starts)


def test_settings_are_not_mixed_between_calls(panda: IK) -> None:
    poses, starts = _near(panda, 1, 5)
    loose = panda.solve(poses, start=starts, iterations=1, pos_tol_m=0.5, rot_tol=3.0)
    tight = panda.solve(poses, start=starts, iterations=1, pos_tol_m=1e-9, rot_tol=1e-9, restarts=0)
    assert loose.converged[0] and not tight.converged[0]
    assert loose.meta["solver"]["pos_tol"] != tight.meta["solver"]["pos_tol"]
    assert panda.solve(poses, start=starts, iterations=1, pos_tol_m=0.5, rot_tol=3.0).converged[0]


def test_a_value_of_another_type_is_checked_again(panda: IK) -> None:
    """1 and 1.0 hash alike: the settings' fixed work is keyed by type too, so what the reference path
    refuses (a float seed) is refused after a call that used the integer."""
    assert panda.solve([0.5, 0.1, 0.4], iterations=5, seed=1).q.shape == (1, panda.dof)
    with pytest.raises(DcmikError, match="seed"):
        panda.solve([0.5, 0.1, 0.4], iterations=5, seed=1.0)
    with pytest.raises(DcmikError, match="iterations"):
        panda.solve([0.5, 0.1, 0.4], iterations=5.0, seed=1)


def _error(call: Any) -> str:
    with pytest.raises(DcmikError) as info:
        call()
    return str(info.value)


@pytest.mark.parametrize(
    ("poses", "kw"),
    [
        ([0.5, float("nan"), 0.4, 0, 0, 0, 1], {}),
        ([0.5, 0.1, 0.4, 0, 0, 0, 0], {}),  # a zero quaternion
        ([0.5, 0.1, 0.4, float("inf"), 0, 0, 1], {}),
        ([5e6, 0.1, 0.4], {}),
        ([50.0, 0.1, 0.4], {}),  # ten reaches away: a unit slip
        ([0.5, 0.1, 0.4], {"start": [0.0] * 6}),
        ([0.5, 0.1, 0.4], {"start": [90.0] * 7}),  # degrees
        ([0.5, 0.1, 0.4], {"start": [float("nan")] * 7}),
        ([0.5, 0.1, 0.4], {"start": [None] * 7}),
        ([0.5, 0.1, 0.4], {"iterations": 0}),
        ([0.5, 0.1, 0.4], {"restarts": -1}),
        ([0.5, 0.1, 0.4], {"lock": "0,1,2,3,4,5,6"}),
        ([0.5, 0.1, 0.4], {"lock": "9"}),
        ([0.5, 0.1, 0.4], {"method": "nonsense"}),
        ([0.5, 0.1, 0.4], {"pos_tol": 1e-3, "pos_tol_m": 1e-3}),
        ([0.5, 0.1, 0.4], {"pos_tol_m": -1.0}),
        ([0.5, 0.1, 0.4], {"no_such_option": 1}),
        ([0.5, 0.1, 0.4], {"position_only": False}),
        ([[0.5, 0.1]], {}),
        ("abc", {}),
    ],
)
def test_bad_input_is_refused_in_the_reference_words(panda: IK, poses: Any, kw: dict[str, Any]) -> None:
    assert _error(lambda: panda.solve(poses, **kw)) == _error(lambda: panda._reference_solve(poses, **kw))
    # and the next good call is unharmed
    assert panda.solve([0.5, 0.1, 0.4], iterations=5).q.shape == (1, panda.dof)


def test_a_target_beyond_the_reach_still_warns(panda: IK) -> None:
    with pytest.warns(ReachWarning, match="beyond the reach"):
        sol = panda.solve([2.0, 0.0, 0.3], iterations=5)
    assert not sol.converged[0]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a reachable target: not a word
        panda.solve([0.5, 0.1, 0.4], iterations=5)


def test_lm_with_a_gated_model_takes_one_compiled_call(monkeypatch: pytest.MonkeyPatch) -> None:
    """``lm_solve_metres``: the same answers as the application layer (whose solve of a few targets is
    the lm kernel, tests/test_fast_lm.py holds it to the Python loop) and the per-call path taken."""
    import torch

    from dcmik_cli.learning.model import ModelConfig, PoseModel

    torch.manual_seed(0)
    arm = IK.from_urdf("franka_panda/panda.urdf", ee_link="panda_hand").arm
    for cell in ("dcm", "lstm"):
        ik = IK(arm, PoseModel(ModelConfig(cell=cell, blocks=5, cells=2, step_width=1)).eval())
        poses, starts = _near(ik, 4, 6)
        for kw in ({}, {"restarts": 2, "lazy_restarts": False, "iterations": 20}, {"position_only": True}):
            _same(ik, poses, method="lm", start=starts, **kw)
            _same(ik, poses[0], method="lm", start=starts[0], **kw)
    with monkeypatch.context() as m:
        _takes_fast_path(m)
        sol = ik.solve(poses[0], method="lm", start=starts[0], iterations=5)
        assert sol.q.shape == (1, arm.dof)
    # settings the kernel does not run take the application layer: the same answers still
    _same(ik, poses, False, method="lm", start=starts, jacobian_every=3, iterations=10)
