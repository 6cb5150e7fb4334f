"""The Python API in the loop (docs/design.md §6.6): ``IK.solve(poses, plant=CALLABLE)``, ``IK.fk`` of a model
of an arm known only by measurement, and the API's thread default (the command line's)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from dcmik_cli.application.api import IK
from dcmik_cli.errors import DcmikError
from dcmik_cli.geometry.arms import chain_arm, urdf_arm
from dcmik_cli.geometry.units import pose9_to_metres

OFFSET = np.array([0.01, -0.01, 0.02, 0.01, -0.02, 0.01, 0.01])  # rad


class RealPanda:
    """The Panda whose joints miss their command by OFFSET, in metres and quaternions; counts its rows."""

    def __init__(self) -> None:
        self.arm = urdf_arm("franka_panda/panda.urdf", ee_link="panda_hand")
        self.rows = 0

    def __call__(self, q: np.ndarray) -> np.ndarray:
        self.rows += len(q)
        with torch.no_grad():
            pose = self.arm.forward_kinematics(torch.from_numpy(q + OFFSET)).numpy()
        xyz, quat = pose9_to_metres(self.arm, pose)
        return np.concatenate([xyz, quat], 1)


@pytest.mark.parametrize("policy", ["model-first", "per-step"])
def test_the_api_solves_with_a_plant_callable(policy: str) -> None:
    real = RealPanda()
    poses = real(real.arm.sample_joints(12, np.random.default_rng(3)))
    real.rows = 0
    ik = IK.from_urdf("franka_panda/panda.urdf", ee_link="panda_hand")
    sol = ik.solve(poses, method="exact", plant=real, pos_tol_m=1e-4, rot_tol=1e-3, plant_policy=policy)
    assert sol.converged.all()
    assert real.rows == int(sol.result.plant_queries.sum())  # the plant's own count
    # the answers' poses are the plant's measurements, within the tolerance of the targets
    again = real(sol.q)
    assert np.allclose(again[:, :3], sol.xyz, atol=1e-12) and np.all(
        np.linalg.norm(again[:, :3] - poses[:, :3], axis=1) <= 1e-4
    )
    if policy == "model-first":
        assert sol.result.plant_queries.max() <= 4 and not sol.result.out_of_moves.any()
    assert sol.meta["plant"].startswith("python:") and sol.meta["plant_policy"] == policy


def test_a_plant_that_is_not_callable_or_raises_is_one_error() -> None:
    ik = IK.from_urdf("franka_panda/panda.urdf", ee_link="panda_hand")
    pose = [0.4, 0.1, 0.5, 1.0, 0.0, 0.0, 0.0]
    with pytest.raises(DcmikError, match="plant must be a callable"):
        ik.solve(pose, plant="real.py:f")  # type: ignore[arg-type]

    def broken(q: np.ndarray) -> np.ndarray:
        raise RuntimeError("the tracker lost the marker")

    with pytest.raises(DcmikError, match="the tracker lost the marker"):
        ik.solve(pose, plant=broken)


def test_fk_of_a_measured_model_is_the_models_own_pose(tmp_path: Path) -> None:
    from dcmik_cli.geometry.arms.measured import measured_arm
    from dcmik_cli.learning.checkpoint import load_checkpoint, save_checkpoint
    from dcmik_cli.learning.model import ModelConfig, PoseModel

    chain = chain_arm(2)
    arm = measured_arm(chain.joint_names, chain.lower, chain.upper, 1.0, label="real-chain")
    path = tmp_path / "m.pt"
    save_checkpoint(path, PoseModel(ModelConfig(blocks=4, cells=1, step_width=1)), arm, {}, [])
    q = chain.sample_joints(5, np.random.default_rng(0))
    xyz, quat = IK.from_model(path).fk(q)
    model = load_checkpoint(path).model
    with torch.no_grad():
        want = model(torch.from_numpy(q).float()).double().numpy()
    wxyz, wquat = pose9_to_metres(arm, want)
    assert np.allclose(xyz, wxyz, atol=1e-6) and np.allclose(np.abs(quat), np.abs(wquat), atol=1e-6)


def test_the_api_sets_the_command_lines_thread_default() -> None:
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        IK.from_chain(2)
        assert torch.get_num_threads() == 1  # as dcmik solve --threads 1
        IK.from_chain(2).__class__(chain_arm(2), threads=None)
        assert torch.get_num_threads() == 1
        with pytest.raises(DcmikError, match="threads"):
            IK(chain_arm(2), threads=0)
    finally:
        torch.set_num_threads(before)
