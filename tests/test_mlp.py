"""``--cell mlp`` (issue 25): the feed-forward baseline's derivatives against central finite differences,
batched against a loop, its size matched to a DCM's, training, checkpoints and the solvers that take it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from cli_run import dcmik_in_process

from dcmik_cli.data.datasets import read_dataset, write_parquet
from dcmik_cli.data.generate import GenDataConfig, generate_dataset
from dcmik_cli.errors import DcmikError, FieldError
from dcmik_cli.geometry.arms import chain_arm
from dcmik_cli.learning.checkpoint import load_checkpoint, read_checkpoint_dict
from dcmik_cli.learning.model import ModelConfig, PoseModel, parameter_count
from dcmik_cli.learning.recurrent.mlp import angle_mask, matched_width, mlp_parameter_count
from dcmik_cli.learning.training import TrainConfig, _resolve_architecture, train_model
from dcmik_cli.solving.solutions import read_solutions
from dcmik_cli.solving.solvers.ops import input_gradient

# mixed joints: angles (sin/cos) and plain values; step widths 1 and 3
CASES = [((True, False, True, True, True, False), 3), ((True,) * 7, 1), ((False, True, False), 1)]


def _model(angles: tuple[bool, ...], step_width: int, depth: int = 2, seed: int = 0) -> PoseModel:
    torch.manual_seed(seed)
    model = PoseModel(ModelConfig(cell="mlp", width=9, depth=depth, angles=angles, step_width=step_width)).double()
    w = step_width
    model.set_normalisation(torch.rand(w) + 0.1, torch.rand(w) + 0.5, torch.randn(9), torch.rand(9) + 0.5)
    return model.eval()


def _central_differences(fn, q: torch.Tensor, h: float = 1e-6) -> torch.Tensor:
    """``(N, out, dof)`` of ``fn (N, dof) -> (N, out)`` by central differences, float64."""
    cols = []
    for j in range(q.shape[1]):
        e = torch.zeros_like(q)
        e[:, j] = h
        cols.append((fn(q + e) - fn(q - e)) / (2 * h))
    return torch.stack(cols, dim=-1)


@pytest.mark.parametrize(("angles", "step_width"), CASES)
@pytest.mark.parametrize("depth", [1, 3])
def test_jacobian_both_modes_against_central_differences(angles: tuple[bool, ...], step_width: int, depth: int) -> None:
    model = _model(angles, step_width, depth)
    q = 2.0 * torch.randn(5, len(angles), dtype=torch.float64)  # angles beyond ±π too
    with torch.no_grad():
        fd = _central_differences(model, q)
    for mode in ("forward", "reverse"):
        y, J = model.jacobian(q, mode)
        torch.testing.assert_close(J, fd, rtol=1e-6, atol=1e-8)
        torch.testing.assert_close(y, model(q))
    assert model.jacobian_mode(len(angles)) == ("forward" if len(angles) <= 5 else "reverse")


@pytest.mark.parametrize(("angles", "step_width"), CASES)
def test_input_gradient_against_central_differences(angles: tuple[bool, ...], step_width: int) -> None:
    model = _model(angles, step_width)
    q = torch.randn(4, len(angles), dtype=torch.float64)
    target = torch.randn(4, 9, dtype=torch.float64)

    def loss(x: torch.Tensor) -> torch.Tensor:  # per row: ½|y - target|², as the gradient solver's
        return 0.5 * ((model(x) - target) ** 2).sum(1, keepdim=True)

    _, g = input_gradient(model, q, lambda y: y - target, torch.float64)
    with torch.no_grad():
        fd = _central_differences(loss, q)[:, 0]
    torch.testing.assert_close(g, fd, rtol=1e-6, atol=1e-8)


def test_batched_equals_a_loop_over_rows() -> None:
    model = _model(*CASES[0])
    q = torch.randn(6, 6, dtype=torch.float64)
    y, J = model.jacobian(q)
    for i in range(len(q)):
        yi, Ji = model.jacobian(q[i : i + 1])
        torch.testing.assert_close(y[i : i + 1], yi)
        torch.testing.assert_close(J[i : i + 1], Ji)
        torch.testing.assert_close(model(q[i]), y[i])  # a single joint vector (no batch) as well


def test_sin_cos_features_make_angles_periodic_and_values_not() -> None:
    model = _model(*CASES[0])
    q = torch.randn(3, 6, dtype=torch.float64)
    turn = torch.zeros(6, dtype=torch.float64)
    turn[[0, 2]] = 2 * torch.pi  # two angles, a full turn
    torch.testing.assert_close(model(q + turn), model(q))
    turn[1] = 2 * torch.pi  # a plain value: the pose moves
    assert not torch.allclose(model(q + turn), model(q))
    assert angle_mask(("revolute", "continuous", "prismatic", "?", "universal (z)")) == (
        True,
        True,
        False,
        False,
        True,
    )


def test_parameter_count_and_the_dcm_matched_width() -> None:
    for angles, w in CASES:
        config = ModelConfig(cell="mlp", width=13, depth=3, angles=angles, step_width=w)
        assert PoseModel(config).parameter_count() == parameter_count(config)
    for features, step_width in ((14, 1), (30, 3), (240, 3)):  # Panda, chain5, chain40
        target = parameter_count(ModelConfig(step_width=step_width))  # the paper's DCM, 24 x 3
        for depth in (1, 2, 4):
            width = matched_width(target, features, depth)
            best = min(range(1, 2000), key=lambda k: abs(mlp_parameter_count(features, k, depth) - target))
            assert width == best
    arm = chain_arm(3)
    mc = _resolve_architecture(TrainConfig(cell="mlp"), arm, None, None)  # training's own path: --width auto
    dcm = parameter_count(ModelConfig(step_width=3))
    assert abs(parameter_count(mc) - dcm) <= 2 * mc.depth * mc.width + 60  # nearest integer width
    assert mc.angles == (True,) * 9 and mc.depth == 2
    assert _resolve_architecture(TrainConfig(cell="mlp", width="40", depth=1), arm, None, None).width == 40


def test_bad_settings_are_refused_by_field() -> None:
    with pytest.raises(FieldError, match="width"):
        TrainConfig(cell="mlp", width="wide")
    with pytest.raises(FieldError, match="width"):
        TrainConfig(cell="mlp", width=0)
    with pytest.raises(FieldError, match="depth"):
        TrainConfig(cell="mlp", depth=0)
    with pytest.raises(FieldError, match="angles"):
        PoseModel(ModelConfig(cell="mlp", width=4, depth=1))  # no joints: an mlp has a fixed joint count
    model = _model(*CASES[0])
    with pytest.raises(DcmikError, match="6 values"):
        model(torch.zeros(2, 9, dtype=torch.float64))


@pytest.fixture(scope="module")
def chains(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("mlp")
    paths = {}
    for n in (2, 3):
        paths[f"data{n}"] = folder / f"chain{n}.parquet"
        generate_dataset(chain_arm(n), GenDataConfig(samples=2000, seed=n), paths[f"data{n}"])
    return paths


@pytest.fixture(scope="module")
def trained(chains: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """mlp models trained for a few epochs on chain2 and chain3 (a few seconds)."""
    folder = tmp_path_factory.mktemp("mlp-models")
    out = {}
    for n in (2, 3):
        out[f"model{n}"] = folder / f"chain{n}-mlp.pt"
        train_model(chains[f"data{n}"], out[f"model{n}"], TrainConfig(cell="mlp", epochs=6, batch_size=64, seed=0))
    return out


@pytest.mark.parametrize("n", [2, 3])
def test_training_reduces_the_loss(trained: dict[str, Path], chains: dict[str, Path], n: int) -> None:
    ck = load_checkpoint(trained[f"model{n}"])
    hist = ck.history
    assert len(hist) == 6 and ck.config.cell == "mlp"
    assert hist[-1]["train_loss"] < 0.5 * hist[0]["train_loss"]
    assert hist[-1]["val_mse"] < 0.5 * hist[0]["val_mse"]
    # below the pose MSE of the best constant guess (the poses' mean): it learned the arm
    pose = read_dataset(chains[f"data{n}"]).pose
    assert hist[-1]["val_mse"] < 0.5 * float(pose.var(axis=0).mean())


def test_checkpoint_round_trip_weights_only_and_info(
    trained: dict[str, Path], chains: dict[str, Path], capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    path = trained["model3"]
    raw = torch.load(path, weights_only=True)  # plain data: no code runs when it is read
    assert raw["model_config"]["cell"] == "mlp" and raw["model_config"]["angles"] == (True,) * 9
    assert read_checkpoint_dict(path)["parameters"] == raw["parameters"]
    ck = load_checkpoint(path)
    assert ck.config == ModelConfig.from_json(raw["model_config"])
    assert parameter_count(ck.config) == raw["parameters"] == sum(p.numel() for p in ck.model.parameters())
    q = torch.from_numpy(chain_arm(3).sample_joints(5, np.random.default_rng(1))).float()
    again = load_checkpoint(path)
    torch.testing.assert_close(again.model(q), ck.model(q))
    code, out, err = dcmik_in_process(capsys, "info", str(path))
    assert code == 0, err
    assert f"mlp 2x{ck.config.width}" in out and "9 as sin/cos" in out
    # a recurrent model's configuration is written as before (no mlp fields)
    assert set(ModelConfig().to_json()) == {"cell", "blocks", "cells", "step_width"}
    # curriculum across joint counts is refused for a feed-forward model
    with pytest.raises(DcmikError, match="feed-forward"):
        train_model(chains["data3"], tmp_path / "y.pt", TrainConfig(init_from=str(trained["model2"]), epochs=1))
    assert not (tmp_path / "y.pt").exists()


@pytest.mark.parametrize("method", ["lm", "gradient"])
def test_solve_with_an_mlp_model_improves_on_the_start(
    trained: dict[str, Path], capsys: pytest.CaptureFixture[str], tmp_path: Path, method: str
) -> None:
    arm = chain_arm(2)
    rng = np.random.default_rng(7)
    q_true = arm.sample_joints(8, rng)
    with torch.no_grad():
        pose = arm.forward_kinematics(torch.from_numpy(q_true)).numpy()
    targets, start = tmp_path / "targets.parquet", tmp_path / "start.parquet"
    write_parquet(targets, [{"pose": pose}], {"format": 1})
    q0 = np.zeros((1, arm.dof))
    write_parquet(start, [{"q": q0}], {"format": 1})
    out = tmp_path / f"{method}.parquet"
    code, _, err = dcmik_in_process(
        capsys,
        "solve",
        "--model",
        str(trained["model2"]),
        "--targets",
        str(targets),
        "--start",
        str(start),
        "--method",
        method,
        "--iterations",
        "30",
        "--out",
        str(out),
    )
    assert code == 0, err
    sol = read_solutions(out)
    with torch.no_grad():
        start_pose = arm.forward_kinematics(torch.from_numpy(q0)).numpy()
    start_err = np.linalg.norm(pose[:, :3] - start_pose[:, :3], axis=1)
    assert sol.meta["model"] == str(trained["model2"])
    assert np.all(np.isfinite(sol.q)) and np.median(sol.pos_err) < 0.5 * np.median(start_err)
