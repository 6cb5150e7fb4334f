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
    # Broyden updates between fresh Jacobians: the per-call path as well (the kernel reads jacobian_every)
    _same(ik, poses, method="lm", start=starts, jacobian_every=3, iterations=10)
    _same(ik, poses[0], method="lm", start=starts[0], jacobian_every=6, restarts=2, lazy_restarts=False)
    # settings the kernel does not run take the application layer: the same answers still
    _same(ik, poses, False, method="lm", start=starts, start_pool=16, iterations=10)


def test_strided_and_other_typed_inputs_are_copied_in(panda: IK) -> None:
    """The call copies poses and starts into its own buffer: a column slice, a Fortran-ordered array, a
    read-only array, float32 or a list give the answers of the same numbers in a C-contiguous array."""
    poses, starts = _near(panda, 4, 8)
    kw = {"restarts": 2, "iterations": 30}
    ref = _same(panda, poses, start=starts, **kw)
    wide = np.zeros((4, 14))
    wide[:, ::2] = poses
    frozen = starts.copy()
    frozen.setflags(write=False)
    for p, s in ((wide[:, ::2], np.asfortranarray(starts)), (np.asfortranarray(poses), frozen)):
        sol = _same(panda, p, start=s, **kw)
        np.testing.assert_array_equal(sol.q, ref.q)
    one = _same(panda, poses[1].tolist(), start=starts[1].tolist(), **kw)
    np.testing.assert_array_equal(one.q[0], _same(panda, poses[1], start=starts[1], **kw).q[0])


def test_answers_are_whole_and_their_own(panda: IK) -> None:
    """An answer of the per-call path has every field of IKSolution (it is made without ``__init__``),
    and its arrays are not overwritten by the next call (each call has its own buffer)."""
    import dataclasses

    poses, starts = _near(panda, 2, 9)
    first = _same(panda, poses[0], start=starts[0])
    assert set(vars(first)) == {f.name for f in dataclasses.fields(api.IKSolution)}
    kept = {name: np.array(getattr(first, name), copy=True) for name in FIELDS}
    curve = first.result.mse_curve.copy()
    panda.solve(poses[1], start=starts[1])
    for name, value in kept.items():
        np.testing.assert_array_equal(getattr(first, name), value, err_msg=name)
    np.testing.assert_array_equal(first.result.mse_curve, curve)


def test_options_in_another_order_and_calls_in_threads_agree(panda: IK, monkeypatch: pytest.MonkeyPatch) -> None:
    """The settings' fixed work is keyed by the options in the order given (another order: the same
    settings again), and calls from several threads at once (the kernel runs without the GIL, each call
    with its own argument struct) give the answers of the calls one by one."""
    from concurrent.futures import ThreadPoolExecutor

    poses, starts = _near(panda, 16, 10)
    kw = {"restarts": 3, "patience": 5, "rot_tol": 0.01, "iterations": 100}
    alone = [panda.solve(poses[i], start=starts[i], **kw) for i in range(16)]
    turned = panda.solve(poses[0], start=starts[0], **dict(reversed(list(kw.items()))))
    np.testing.assert_array_equal(turned.q, alone[0].q)
    assert turned.meta["solver"] == alone[0].meta["solver"]
    _takes_fast_path(monkeypatch)
    with ThreadPoolExecutor(4) as pool:
        together = list(pool.map(lambda i: panda.solve(poses[i], start=starts[i], **kw), range(16)))
    for a, b in zip(alone, together, strict=True):
        np.testing.assert_array_equal(a.q, b.q)
        np.testing.assert_array_equal(a.result.trace_mse, b.result.trace_mse)


@pytest.mark.parametrize("rows", [1, 3])
def test_the_answer_is_cut_as_buffers_result_cuts_it(panda: IK, rows: int) -> None:
    """The per-call path cuts its answer out of the call's buffer with fewer numpy calls than
    :func:`fast_exact.buffers_result` and makes the SolveResult without its ``__init__``: every field the
    same (values, shapes, dtypes), none missing."""
    import dataclasses

    from dcmik_cli.solving.solvers import fast_exact
    from dcmik_cli.solving.solvers.config import SolveResult

    poses, starts = _near(panda, rows, 11)
    panda.solve(poses, start=starts, iterations=40)
    plan = next(p for p in panda._plans.values() if p is not None and p.config.iterations == 40)
    lay = plan._layouts[rows, 7, rows]
    v = np.frombuffer(lay.kind())
    v[:] = np.random.default_rng(0).integers(0, 3, v.size)  # any numbers: the cut, not the solve
    ours, xq, p9 = lay.answer(v, 0.0)
    theirs = fast_exact.buffers_result(v, v[lay.o_n : lay.o_t].view(np.int64), v[lay.o_t : lay.o_p], rows, 7, 41, 0.0)
    assert set(vars(ours)) == {f.name for f in dataclasses.fields(SolveResult)}
    for f in dataclasses.fields(SolveResult):
        a, b = getattr(ours, f.name), getattr(theirs, f.name)
        if f.name == "seconds" or b is None:
            assert (a is None) == (b is None), f.name
            continue
        assert a.shape == b.shape and a.dtype == b.dtype, f.name
        np.testing.assert_array_equal(a, b, err_msg=f.name)
    c = rows * (7 + 11)
    np.testing.assert_array_equal(xq, v[c : c + 7 * rows].reshape(rows, 7))
    np.testing.assert_array_equal(p9, v[c + 7 * rows : lay.o_n].reshape(rows, 9))


def test_a_field_but_q_is_made_when_first_read_and_then_all_are() -> None:
    """The per-call path hands out ``q`` and makes the other fields (the answer's views) when one is first
    read: every field then equals the eagerly made answer's (the same call's ``MetresSolve``), ``meta`` and
    ``dataclasses`` see them too, and no other attribute is invented."""
    import dataclasses

    panda = IK.from_urdf("franka_panda/panda.urdf", ee_link="panda_hand")  # its one plan: the calls' settings
    poses, starts = _near(panda, 3, 21)
    for i, read in enumerate(("converged", "meta", "result")):
        sol = panda.solve(poses[i], start=starts[i])
        assert set(vars(sol)) == {"q", "_values"}  # the rest not made yet
        q = sol.q
        getattr(sol, read)
        assert set(vars(sol)) == {f.name for f in dataclasses.fields(api.IKSolution)} and sol.q is q
        plan = next(p for p in panda._plans.values() if p is not None)
        eager = panda._solution(plan(poses[i], starts[i]), False, plan.config)
        for name in FIELDS:
            np.testing.assert_array_equal(getattr(sol, name), getattr(eager, name), err_msg=name)
        assert sol.meta["solver"] == eager.meta["solver"] and dataclasses.asdict(sol)["converged"] == sol.converged
    fresh = panda.solve(poses[0], start=starts[0])
    assert not hasattr(fresh, "no_such_field") and set(vars(fresh)) == {"q", "_values"}
