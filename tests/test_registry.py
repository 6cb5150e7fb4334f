"""The registries (docs/design.md §9): a solver, an arm kind and a cell are each one class registered in one
place, and everything that lists solvers (``dcmik solve --help``, ``dcmik eval``, the bench) reads it."""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from torch import Tensor

from dcmik_cli.application.figures import reach_figure
from dcmik_cli.cli.app import main
from dcmik_cli.data.datasets import read_dataset
from dcmik_cli.data.generate import GenDataConfig, generate_dataset
from dcmik_cli.errors import FieldError
from dcmik_cli.geometry.arms import ARM_KINDS, Arm, chain_arm, geometric_jacobian, register_arm_kind
from dcmik_cli.learning.checkpoint import load_checkpoint, save_checkpoint
from dcmik_cli.learning.model import ModelConfig, PoseModel, parameter_count
from dcmik_cli.learning.recurrent import CELLS, Cell, register_cell
from dcmik_cli.learning.recurrent.rnn import RNN
from dcmik_cli.learning.schedules import SCHEDULES, Schedule, register_schedule
from dcmik_cli.learning.training import TrainConfig, learning_rate, make_optimizer
from dcmik_cli.limits import MAX_STEP_WIDTH
from dcmik_cli.solving.solvers import SOLVERS, Measured, SolveConfig, Solver, eval_methods, register_solver, solve


class JacobianTransposeSolver(Solver):
    """A toy method: ``Δ = α Jᵀ W e`` on the arm's own Jacobian, kept only when it helps."""

    name = "toy-jt"
    summary = "toy Jacobian-transpose step (test suite)"
    needs_model = False
    needs_kinematics = True
    uses_feedback = False

    def reset(self, rows: Tensor, q: Tensor, measured: Measured) -> None:
        pass

    def step(self, rows: Tensor, q: Tensor, measured: Measured) -> tuple[Tensor, Measured]:
        p = self.problem
        _, J = p.arm.jacobian(q)
        e = p.targets[rows] - measured.pose
        delta = 0.5 * (J.transpose(1, 2) @ (p.weights * e)[..., None])[..., 0] * p.free
        new = p.hold_locked(p.project(q + delta), rows)
        after = p.measure(new, rows)
        better = after.objective < measured.objective
        return torch.where(better[:, None], new, q), after.where(better, measured)


@pytest.fixture
def toy_solver() -> Iterator[type[Solver]]:
    register_solver(JacobianTransposeSolver)
    try:
        yield JacobianTransposeSolver
    finally:
        SOLVERS.pop(JacobianTransposeSolver.name)


def test_builtin_order_and_eval_rows() -> None:
    assert list(SOLVERS)[:3] == ["gradient", "lm", "exact"]
    assert list(eval_methods())[:4] == ["gradient", "gradient-no-feedback", "lm", "exact"]
    assert eval_methods()["gradient-no-feedback"].feedback is False
    assert set(ARM_KINDS) >= {"chain", "urdf"}


def test_toy_solver_solves_and_counts_its_queries(toy_solver: type[Solver]) -> None:
    arm = chain_arm(2)
    _, targets = arm.random_targets(6, np.random.default_rng(4))
    r = solve(arm, targets, SolveConfig(method="toy-jt", iterations=200))
    start_pose = arm.forward_kinematics(torch.from_numpy(arm.middle())).numpy()
    start_err = np.linalg.norm(targets[:, :3] - start_pose[:3], axis=1)
    assert np.all(r.pos_err <= start_err) and np.median(r.pos_err) < 0.5 * np.median(start_err)
    assert r.plant_queries is not None
    # one pose per row at the start, then one per row and iteration it searched
    assert np.array_equal(r.plant_queries, r.iterations + 1)


def test_toy_solver_appears_in_solve_help(toy_solver: type[Solver], capsys: pytest.CaptureFixture[str]) -> None:
    main(["solve", "--help"])  # prints the help and returns (exit status 0)
    out = capsys.readouterr().out
    assert "toy-jt" in out and "Jacobian-transpose" in " ".join(out.split())


def test_toy_solver_runs_in_solve_and_eval(
    toy_solver: type[Solver], tiny_chain_model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "sol.parquet"
    main(
        [
            "solve",
            "--model",
            str(tiny_chain_model),
            "--random",
            "4",
            "--method",
            "toy-jt",
            "--iterations",
            "20",
            "--out",
            str(out),
        ]
    )
    assert out.is_file() and "toy-jt" in capsys.readouterr().out
    folder = tmp_path / "eval"
    main(
        [
            "eval",
            "--model",
            str(tiny_chain_model),
            "--out",
            str(folder),
            "--targets",
            "4",
            "--iterations",
            "10",
            "--no-conditions",
        ]
    )
    metrics: dict[str, Any] = json.loads((folder / "metrics.json").read_text())
    assert list(metrics["methods"]) == ["gradient", "gradient-no-feedback", "lm", "exact", "fd", "toy-jt"]


def test_arm_kinds_round_trip_through_their_registry() -> None:
    arm = chain_arm(3)
    again = Arm.from_json(json.loads(json.dumps(arm.to_json())))
    assert type(again) is ARM_KINDS["chain"] and again == arm
    with pytest.raises(Exception, match="unknown arm kind"):
        Arm.from_json({**arm.to_json(), "kind": "hexapod"})


@dataclass(frozen=True, kw_only=True)
class PlanarArm(Arm):
    """A toy kind: ``links`` revolute joints about z in a plane, total length 1."""

    kind = "toy-planar"
    links: int

    @property
    def name(self) -> str:
        return f"planar{self.links}"

    def frames(self, q: Tensor) -> tuple[Tensor, Tensor]:
        angle = torch.cumsum(q, dim=-1)  # (..., n)
        c, s, o, z = torch.cos(angle), torch.sin(angle), torch.ones_like(angle), torch.zeros_like(angle)
        R = torch.stack([c, -s, z, s, c, z, z, z, o], dim=-1).unflatten(-1, (3, 3))
        step = torch.stack([c, s, z], dim=-1) / self.links
        return R, torch.cumsum(step, dim=-2)

    def jacobian(self, q: Tensor) -> tuple[Tensor, Tensor]:
        q = q.to(torch.float64)
        R, p = self.frames(q)
        omega = torch.zeros_like(p)
        omega[..., 2] = 1.0
        origin = torch.cat([torch.zeros_like(p[:, :1]), p[:, :-1]], dim=1)
        prismatic = torch.zeros(self.dof, dtype=torch.bool)
        return geometric_jacobian(omega, origin, prismatic, R[:, -1], p[:, -1], self.scale)

    def json_fields(self) -> dict[str, Any]:
        return {"links": self.links}

    @classmethod
    def from_json_fields(cls, d: dict[str, Any]) -> Arm:
        return planar(int(d["links"]))


def planar(links: int) -> PlanarArm:
    return PlanarArm(
        dof=links,
        joint_names=tuple(f"q{i}" for i in range(links)),
        lower=(-2.0,) * links,
        upper=(2.0,) * links,
        scale=1.0,
        links=links,
    )


@pytest.fixture
def toy_arm_kind() -> Iterator[type[Arm]]:
    register_arm_kind(PlanarArm)
    try:
        yield PlanarArm
    finally:
        ARM_KINDS.pop(PlanarArm.kind)


def test_a_new_arm_kind_is_one_class(toy_arm_kind: type[Arm], tmp_path: Path) -> None:
    """Datasets, artefact round trips, the Jacobian the exact solver uses, and figures all just ask the arm."""
    arm = planar(4)
    data = tmp_path / "planar.parquet"
    generate_dataset(arm, GenDataConfig(samples=300, seed=0), data)
    ds = read_dataset(data)
    assert ds.arm == arm and type(ds.arm) is PlanarArm
    # independent reference: the planar chain's tip by a numpy loop
    q = ds.q[:5]
    tip = np.stack([np.cos(np.cumsum(q, 1)).sum(1), np.sin(np.cumsum(q, 1)).sum(1)], 1) / 4
    np.testing.assert_allclose(ds.pose[:5, :2], tip, atol=1e-12)
    # its analytic Jacobian against finite differences of its own FK
    q0 = torch.from_numpy(q[:2])
    _, J = arm.jacobian(q0)
    eps = 1e-6
    fd = torch.stack(
        [
            (arm.forward_kinematics(q0 + eps * e) - arm.forward_kinematics(q0 - eps * e)) / (2 * eps)
            for e in torch.eye(4, dtype=torch.float64)
        ],
        dim=-1,
    )
    torch.testing.assert_close(J, fd, atol=1e-6, rtol=0)
    # the exact solver on it: position-reachable targets in the plane with their own orientation
    r = solve(arm, ds.pose[:20], SolveConfig(method="exact", iterations=100, restarts=2))
    assert r.success_rate >= 0.9
    traced = solve(arm, ds.pose[:1], SolveConfig(method="exact", iterations=100, trace_q=True))
    reach_figure(arm, np.asarray(ds.pose[:1]), traced, tmp_path / "arm.png", "planar")
    assert (tmp_path / "arm.png").stat().st_size > 0


def test_toy_solver_appears_in_the_bench(toy_solver: type[Solver]) -> None:
    from pipelines.bench_ik import bench_solver, dcmik_solver, dcmik_solvers, make_targets
    from pipelines.bench_settings import dcmik_settings

    assert dcmik_solvers()[-1] == "toy-jt"
    settings = dcmik_settings({}, iterations=30)
    assert "dcmik-toy-jt" in settings
    arm = chain_arm(2)
    _, targets = make_targets(arm, 5, 0)
    solver = dcmik_solver("dcmik-toy-jt", arm, settings["dcmik-toy-jt"])
    assert solver.note == JacobianTransposeSolver.summary
    row, check = bench_solver(solver, arm, targets, runs=1, warmup=0)
    assert row["solver"] == "dcmik-toy-jt" and 0.0 <= row["success"] <= 1.0 and len(check.pos_err) == 5


class ToyCell(RNN):
    """A toy cell: the rnn's equations under another name (what registering a cell takes)."""

    name = "toy-tanh"
    rank = 50


@pytest.fixture
def toy_cell() -> Iterator[type[Cell]]:
    register_cell(ToyCell)
    try:
        yield ToyCell
    finally:
        CELLS.pop(ToyCell.name)


def test_builtin_cells_and_schedules_come_from_their_registries() -> None:
    assert list(CELLS) == ["dcm", "lstm", "rnn", "mlp"]
    assert list(SCHEDULES) == ["default", "paper"]
    with pytest.raises(FieldError, match="use one of dcm, lstm, rnn, mlp"):
        ModelConfig(cell="gru")


def test_a_new_cell_is_one_class(toy_cell: type[Cell], tmp_path: Path) -> None:
    assert list(CELLS) == ["dcm", "lstm", "rnn", "mlp", "toy-tanh"]  # ordered by rank
    config = ModelConfig(cell="toy-tanh", blocks=3, cells=2, step_width=3)
    torch.manual_seed(0)
    model = PoseModel(config)
    assert isinstance(model.cell, ToyCell)
    assert model.parameter_count() == parameter_count(config)
    q = torch.randn(4, 6, dtype=torch.float64)
    model = model.double()
    _, J = model.jacobian(q)
    auto = torch.func.vmap(torch.func.jacrev(model))(q)  # autograd through the layers' own steps
    torch.testing.assert_close(J, auto)
    assert TrainConfig(cell="toy-tanh").cell == "toy-tanh"  # `dcmik train --cell` takes it
    path = tmp_path / "toy.pt"
    save_checkpoint(path, model.float(), chain_arm(2), {}, [])
    again = load_checkpoint(path)
    assert again.config == config and isinstance(again.model.cell, ToyCell)
    torch.testing.assert_close(again.model(q.float()), model(q.float()))


def test_the_feed_forward_cell_is_one_registered_class(tmp_path: Path) -> None:
    # the same pattern as a new cell: registry, config, Jacobian against autograd, checkpoint, --cell
    from dcmik_cli.learning.recurrent.mlp import MLP

    assert CELLS["mlp"] is MLP
    config = ModelConfig(cell="mlp", width=5, depth=2, angles=(True, False, True, True, True, True), step_width=3)
    torch.manual_seed(0)
    model = PoseModel(config).double()
    assert isinstance(model.cell, MLP) and model.parameter_count() == parameter_count(config)
    q = torch.randn(4, 6, dtype=torch.float64)
    _, J = model.jacobian(q)
    torch.testing.assert_close(J, torch.func.vmap(torch.func.jacrev(model))(q))
    assert TrainConfig(cell="mlp").cell == "mlp"
    path = tmp_path / "mlp.pt"
    save_checkpoint(path, model.float(), chain_arm(2), {}, [])
    again = load_checkpoint(path)
    assert again.config == config and isinstance(again.model.cell, MLP)
    torch.testing.assert_close(again.model(q.float()), model(q.float()))


def test_every_arm_kinds_step_fits_the_models_one_bound() -> None:
    # ModelConfig and the checkpoint check read the same bound (limits.MAX_STEP_WIDTH)
    # a kind whose step width is each arm's (a soft arm's tendons per segment) states its largest
    assert max(getattr(cls, "max_step_width", cls.step_width) for cls in ARM_KINDS.values()) <= MAX_STEP_WIDTH
    assert ModelConfig(step_width=MAX_STEP_WIDTH).step_width == MAX_STEP_WIDTH
    with pytest.raises(FieldError, match="step_width"):
        ModelConfig(step_width=MAX_STEP_WIDTH + 1)


class ConstantSchedule(Schedule):
    """A toy schedule: SGD at one learning rate for five epochs, the batch's mean gradient."""

    name = "toy-constant"

    @staticmethod
    def epochs(config: TrainConfig) -> int:
        return 5

    @staticmethod
    def learning_rate(config: TrainConfig, epoch: int, step: int, steps_per_epoch: int) -> float:
        return 0.25 if config.lr is None else config.lr

    @staticmethod
    def optimizer(config: TrainConfig, params: list[torch.nn.Parameter], fused: bool) -> torch.optim.Optimizer:
        return torch.optim.SGD(params, lr=0.25)


def test_a_new_schedule_is_one_class() -> None:
    register_schedule(ConstantSchedule)
    try:
        config = TrainConfig(schedule="toy-constant")
        assert config.total_epochs == 5 and config.schedule_rules is ConstantSchedule
        assert {learning_rate(config, e, s, 10) for e in range(5) for s in range(10)} == {0.25}
        assert learning_rate(TrainConfig(schedule="toy-constant", lr=0.5), 0, 0, 10) == 0.5
        optimizer = make_optimizer(config, PoseModel(ModelConfig(blocks=2, cells=2)))
        assert isinstance(optimizer, torch.optim.SGD)
    finally:
        SCHEDULES.pop(ConstantSchedule.name)
    with pytest.raises(FieldError, match="use one of default, paper"):
        TrainConfig(schedule="toy-constant")


# --- one Registry class; every help that lists a registry is written from it when shown (issue 24) ---
def _help(capsys: pytest.CaptureFixture[str], command: str) -> str:
    main([command, "--help"])
    return " ".join(capsys.readouterr().out.replace("│", " ").split())


def test_every_registry_is_one_registry_class() -> None:
    from dcmik_cli.registry import Registry
    from dcmik_cli.solving.plants import PLANT_KINDS

    for registry in (SOLVERS, CELLS, SCHEDULES, ARM_KINDS, PLANT_KINDS):
        assert isinstance(registry, Registry), registry
    assert SCHEDULES.choices(lambda cls: cls.summary) == "default (Adam, cosine) | paper (SGD, stages)"
    # by rank: help and plant_from_spec's order
    assert list(PLANT_KINDS) == ["urdf", "soft", "joint-errors", "function"]


def test_a_new_cell_and_schedule_appear_in_train_help(toy_cell: type[Cell], capsys: pytest.CaptureFixture[str]) -> None:
    register_schedule(ConstantSchedule)
    try:
        page = _help(capsys, "train")
    finally:
        SCHEDULES.pop(ConstantSchedule.name)
    assert "dcm | lstm | rnn | mlp | toy-tanh (default dcm, or --init-from's)" in page
    assert "default (Adam, cosine) | paper (SGD, stages) | toy-constant" in page  # no summary: the name alone
    assert "toy-constant" not in _help(capsys, "train")  # written when shown: gone with the entry


def test_a_new_plant_kind_appears_in_the_plant_help(capsys: pytest.CaptureFixture[str]) -> None:
    from dcmik_cli.solving.plants import PLANT_KINDS, Plant, plant_forms, register_plant_kind

    class CsvPlant(Plant):
        kind, form, summary = "toy-csv", "POSES.csv", "recorded poses"

        @classmethod
        def accepts(cls, spec: str) -> bool:
            return spec.endswith(".csv")

        def measure_metres(self, q: np.ndarray) -> Any:
            raise NotImplementedError

    register_plant_kind(CsvPlant)
    try:
        assert plant_forms().endswith("FILE.py:FUNCTION (your code) or POSES.csv (recorded poses)")
        assert "POSES.csv (recorded poses)" in _help(capsys, "solve")
        assert "judge on PATH.urdf (simulated in PyBullet), SPEC.json (a soft arm's Cosserat rod), PLANT.json" in _help(
            capsys, "eval"
        )
    finally:
        PLANT_KINDS.pop(CsvPlant.kind)
