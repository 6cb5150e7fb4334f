"""Hostile input, third probe (issue 22), case 8: the Python API refuses bad arguments by name.

``IK.fk`` accepted NaN and ``None`` joints and returned NaN poses, spoke of "poses" for a 3-D array,
and ``IK.from_model(..., device="tpu")`` raised torch's own ``RuntimeError``. Bad input to the API is a
:class:`~dcmik_cli.errors.DcmikError` (a ``ValueError`` would do too) whose message names the argument.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dcmik_cli.application.api import IK
from dcmik_cli.errors import DcmikError


@pytest.mark.parametrize(
    ("q", "words"),
    [
        ([0.1, float("nan"), 0.0, 0.0, 0.0, 0.0], "NaN"),
        ([0.1, None, 0.0, 0.0, 0.0, 0.0], "None"),
        ([[0.0] * 6, [float("inf")] * 6], "row 1"),
        (np.zeros((2, 3, 6)), "(N, 6)"),
        (np.zeros((2, 5)), "(N, 6)"),
        (np.zeros((0, 6)), "no rows"),
        ("abc", "joint values"),
        ({"a": 1}, "joint values"),
        ([1e308] * 6, "beyond"),
    ],
)
def test_fk_refuses_bad_joints_naming_q(q: Any, words: str) -> None:
    ik = IK.from_chain(2)
    with pytest.raises(DcmikError, match=r"^q\b") as info:
        ik.fk(q)
    assert words in str(info.value), str(info.value)
    xyz, quat = ik.fk([0.1] * 6)  # good joints still work, one row or many
    assert xyz.shape == (1, 3) and np.isfinite(quat).all()


@pytest.mark.parametrize("device", ["tpu", "nonsense", 3, None])
def test_devices_dcmik_cannot_run_on_are_refused_naming_the_argument(device: Any, tiny_chain_model: Path) -> None:
    for make in (
        lambda: IK.from_model(tiny_chain_model, device=device),
        lambda: IK.from_chain(2, device=device),
        lambda: IK.from_urdf("franka_panda/panda.urdf", ee_link="panda_hand", device=device),
    ):
        with pytest.raises(DcmikError, match="device"):
            make()
    assert IK.from_model(tiny_chain_model, device="cpu").model is not None


def test_solve_refuses_bad_poses_and_starts() -> None:
    ik = IK.from_chain(2)
    for poses, words in (([0.1, None, 0.2], "poses"), ([[0.1, 0.2]], "poses"), (np.zeros((1, 2, 3)), "poses")):
        with pytest.raises(DcmikError, match=words):
            ik.solve(poses, iterations=3)
    with pytest.raises(DcmikError, match="start"):
        ik.solve([0.3, 0.2, 0.1], iterations=3, start=[float("nan")] * 6)


def test_a_start_of_other_rows_than_poses_is_refused_not_cut() -> None:
    """Starts of 2 rows for 1 or 3 poses: refused as a start file of those rows is (never a row silently
    dropped), on the per-call path (few poses, exact) and on the reference path (``fd``); one row, or one
    per pose, are taken."""
    ik = IK.from_urdf("franka_panda/panda.urdf", ee_link="panda_hand")
    q = np.tile(ik.arm.sample_joints(1, np.random.default_rng(0)), (3, 1))
    xyz, quat = ik.fk(q)
    poses = np.concatenate([xyz, quat], axis=1)
    for method in ("exact", "fd"):
        for chosen in (poses[0], poses):
            with pytest.raises(DcmikError, match=r"start.*2 rows; give one per target"):
                ik.solve(chosen, method=method, iterations=3, start=q[:2])
    assert ik.solve(poses[:2], method="exact", iterations=3, start=q[:1]).q.shape == (2, 7)
    assert ik.solve(poses[:2], method="exact", iterations=3, start=q[:2]).q.shape == (2, 7)
