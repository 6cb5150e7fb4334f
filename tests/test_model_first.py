"""The model-first policy with a plant (docs/design.md §6.6): the search on the model, the plant moved only to
its answers and counted by itself, the re-aim (position added, orientation composed on SO(3), damped where a
move made it worse), out of moves, batch independence, and per-step still the paper's loop."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from dcmik_cli.application.service import Rig, SolveRequest, run_solve
from dcmik_cli.data.targets import Targets
from dcmik_cli.geometry.arms import urdf_arm
from dcmik_cli.geometry.kinematics import pose_errors, pose_to_rotation
from dcmik_cli.solving.solvers import SolveConfig, solve
from dcmik_cli.solving.solvers.model_first import reaim, solve_model_first, target_keys

BIAS = np.array([0.01, -0.02, 0.015, 0.01, -0.01, 0.02, 0.01])  # rad: the "real" Panda's joints miss their command


def panda():
    return urdf_arm("franka_panda/panda.urdf", ee_link="panda_hand")


class Plant:
    """The arm with every joint off by ``bias`` (or any joint map), counting the rows it is asked for."""

    def __init__(self, arm, joints=None) -> None:
        self.arm, self.rows, self.calls = arm, 0, 0
        self.joints = joints or (lambda q: q + torch.as_tensor(BIAS, dtype=q.dtype))

    @property
    def queries(self) -> int:  # what a Plant calls its own count
        return self.rows

    def __call__(self, q: torch.Tensor) -> torch.Tensor:
        self.rows += len(q)
        self.calls += 1
        with torch.no_grad():
            return self.arm.forward_kinematics(self.joints(q))


def _targets(arm, plant, n: int, seed: int = 4) -> torch.Tensor:
    q = torch.as_tensor(arm.sample_joints(n, np.random.default_rng(seed)))
    pose = plant(q)
    plant.rows = plant.calls = 0
    return pose


CONFIG = SolveConfig(method="exact", restarts=3, pos_tol=1e-4, rot_tol=1e-3, iterations=300)


def test_model_first_moves_the_plant_to_answers_only_and_counts_what_it_moved() -> None:
    arm = panda()
    plant = Plant(arm)
    z = _targets(arm, plant, 24)
    result = solve_model_first(arm, z, CONFIG, plant)
    assert result.converged.all()
    assert plant.rows == int(result.plant_queries.sum())  # the plant's own count
    assert plant.calls == int(result.plant_queries.max())  # one batched call per round
    assert result.plant_queries.max() <= 4 and np.median(result.plant_queries) <= 3
    assert not result.out_of_moves.any()
    # the answer's pose is the plant's measurement of its joints, judged against the targets
    again = Plant(arm)(torch.as_tensor(result.q))
    assert torch.allclose(again, torch.as_tensor(result.pose), atol=1e-12)
    pe, re = pose_errors(again, z)
    assert np.allclose(pe.numpy(), result.pos_err, atol=1e-12) and np.allclose(re.numpy(), result.rot_err, atol=1e-12)
    # the paper's loop on the same plant measures at every step: far more moves for the same answers
    per_step = Plant(arm)
    old = solve(arm, z, CONFIG, pose_source=per_step)
    assert old.converged.all() and per_step.rows > 3 * plant.rows


def test_a_target_gets_the_same_joints_alone_or_in_any_batch() -> None:
    arm = panda()
    plant = Plant(arm)
    z = _targets(arm, plant, 12)
    config = SolveConfig(method="exact", restarts=2, pos_tol=1e-5, rot_tol=1e-4, iterations=40, max_moves=3)
    whole = solve_model_first(arm, z, config, plant)
    for i in (0, 5, 11):
        alone = solve_model_first(arm, z[i : i + 1], config, Plant(arm))
        # the same starts and moves; the joints to the last bits of batched float64 products (1e-15)
        assert alone.plant_queries[0] == whole.plant_queries[i] and alone.restart[0] == whole.restart[i]
        assert np.allclose(alone.q[0], whole.q[i], rtol=0, atol=1e-12)
    # per-step too: a plant's solve keys the streams by the targets (through the application layer)
    per_step = replace(config, plant_policy="per-step", restarts=3)
    goal = Targets(pose=z.numpy(), position_only=np.zeros(len(z), dtype=bool), source="test")
    batch = run_solve(Rig(arm, plant=Plant(arm), plant_spec="t"), SolveRequest(per_step, goal, pos_tol=1e-5))
    assert batch is not None
    i = int(np.argmax(batch.result.restart))  # a target a random restart solved: its draws are what is keyed
    assert batch.result.restart[i] > 0 and i > 0
    one = Targets(pose=z[i : i + 1].numpy(), position_only=np.zeros(1, dtype=bool), source="test")
    single = run_solve(Rig(arm, plant=Plant(arm), plant_spec="t"), SolveRequest(per_step, one, pos_tol=1e-5))
    assert single is not None and batch.result.plant_queries[i] == single.result.plant_queries[0]
    assert np.allclose(batch.result.q[i], single.result.q[0], rtol=0, atol=1e-12)
    reordered = solve_model_first(arm, z.flip(0), config, Plant(arm))
    assert np.array_equal(reordered.plant_queries[::-1], whole.plant_queries)
    assert np.allclose(reordered.q[::-1], whole.q, rtol=0, atol=1e-12)


def test_a_badly_wrong_model_damps_the_reaim_and_stops_out_of_moves() -> None:
    arm = panda()
    plant = Plant(arm, joints=lambda q: q.flip(1))  # not the model's arm at all
    z = _targets(arm, plant, 10)
    config = SolveConfig(method="exact", restarts=1, pos_tol=1e-4, rot_tol=1e-3, iterations=60, max_moves=4)
    result = solve_model_first(arm, z, config, plant)
    off = result.out_of_moves
    assert off.any() and not result.converged[off].any()
    assert (result.plant_queries[off] == config.max_moves).all()  # it stopped at max_moves, no more
    assert plant.rows == int(result.plant_queries.sum())
    # each answer is the best move of its target: the plant's own pose there, the smallest error it measured
    assert torch.allclose(Plant(arm, plant.joints)(torch.as_tensor(result.q)), torch.as_tensor(result.pose))


def test_reaim_adds_the_position_error_and_composes_the_orientation_on_so3() -> None:
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    n = 5

    def pose(R: np.ndarray, p: np.ndarray) -> np.ndarray:
        return np.concatenate([p, R[:, :, 2], R[:, :, 0]], 1)

    Rz, Ry = Rotation.random(n, random_state=1).as_matrix(), Rotation.random(n, random_state=2).as_matrix()
    E = Rotation.from_rotvec(rng.normal(0, 0.05, (n, 3))).as_matrix()  # the plant = E ∘ model, a world-frame error
    pz, py, d = rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), rng.normal(0, 0.01, (n, 3))
    z, y, u = pose(Rz, pz), pose(Ry, py), pose(E @ Ry, py + d)
    full = torch.from_numpy(reaim(z, u, y, y, np.ones(n)))
    assert np.allclose(full[:, :3].numpy(), pz - d, atol=1e-12)
    # the plant's orientation at the new aim, the error carried over, is the target's
    assert np.allclose(E @ pose_to_rotation(full).numpy(), Rz, atol=1e-9)
    half = torch.from_numpy(reaim(z, u, y, y, np.full(n, 0.5)))
    assert np.allclose(half[:, :3].numpy(), (py + pz - d) / 2, atol=1e-12)
    _, whole_angle = pose_errors(full, torch.from_numpy(y))
    _, half_angle = pose_errors(half, torch.from_numpy(y))
    assert np.allclose(half_angle.numpy(), whole_angle.numpy() / 2, atol=1e-9)  # half the geodesic


@pytest.mark.parametrize("policy", ["per-step", "model-first"])
def test_the_application_runs_the_policy_asked_for(policy: str) -> None:
    arm = panda()
    plant = Plant(arm)
    z = _targets(arm, plant, 8)
    config = SolveConfig(method="exact", restarts=3, rot_tol=1e-3, iterations=200, plant_policy=policy)
    goal = Targets(pose=z.numpy(), position_only=np.zeros(8, dtype=bool), source="test")
    outcome = run_solve(Rig(arm, plant=plant, plant_spec="test"), SolveRequest(config, goal, pos_tol=1e-4))
    assert outcome is not None and outcome.meta["plant_policy"] == policy
    assert outcome.meta["plant_queries"] == plant.rows == outcome.meta["plant_rows"]
    if policy == "per-step":  # the paper's loop, as it was: the loop itself with the plant at every step
        keys = target_keys(z.numpy(), config.seed)  # with a plant, each target's streams keyed by itself
        direct = solve(arm, z, outcome.config, pose_source=Plant(arm), target_keys=keys)
        assert np.array_equal(direct.q, outcome.result.q)
        assert np.array_equal(direct.plant_queries, outcome.result.plant_queries)
        assert outcome.result.out_of_moves is None
    else:
        assert outcome.result.out_of_moves is not None and outcome.result.plant_queries.max() <= 4


def test_a_path_in_order_moves_each_point_from_the_answer_before() -> None:
    from dcmik_cli.solving.solvers.model_first import model_first_sequence

    arm = panda()
    plant = Plant(arm)
    q = torch.as_tensor(arm.sample_joints(1, np.random.default_rng(9))).repeat(4, 1)
    q[:, 0] += torch.linspace(0.0, 0.06, 4, dtype=q.dtype)  # a short path: the first joint sweeps
    z = plant(q)
    plant.rows = plant.calls = 0
    result = model_first_sequence(arm, z.numpy(), CONFIG, plant)
    assert result.converged.all() and plant.rows == int(result.plant_queries.sum())
    assert np.abs(np.diff(result.q, axis=0)).max() < 0.1  # one branch of the inverse kinematics along the path
