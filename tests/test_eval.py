"""``dcmik eval``: metrics for every solver, falling curves, figures, the report, and bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from dcmik_cli.application.evaluation import METHODS, EvalConfig, evaluate
from dcmik_cli.geometry.kinematics import pose_errors
from dcmik_cli.learning.checkpoint import load_checkpoint

pytestmark = pytest.mark.slow


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "dcmik_cli.cli.app", *args], capture_output=True, text=True)


@pytest.fixture(scope="module")
def eval_dir(tiny_chain_model: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("eval") / "report"
    proc = run_cli("eval", "--model", str(tiny_chain_model), "--out", str(out), "--targets", "12", "--iterations", "60")
    assert proc.returncode == 0, proc.stderr
    return out


def test_metrics_have_every_solver_with_a_falling_curve(eval_dir: Path) -> None:
    metrics = json.loads((eval_dir / "metrics.json").read_text())
    assert set(metrics["methods"]) == set(METHODS)
    assert metrics["forward_mse"] > 0
    for name, m in metrics["methods"].items():
        curve = np.asarray(m["mse"])
        assert len(curve) == 61, name
        assert np.isfinite(curve).all()
        assert curve[-1] < 0.5 * curve[0], f"{name}: MSE {curve[0]:.3g} -> {curve[-1]:.3g}"
        assert m["targets"] == 12 and m["success"] * 12 == pytest.approx(round(m["success"] * 12)), name
        for key in ("pos_err_median", "pos_err_p95", "rot_err_median", "iterations_median", "seconds"):
            assert np.isfinite(m[key]), (name, key)
    # The exact baseline solves reachable targets of a 2-joint chain.
    assert metrics["methods"]["exact"]["success"] == 1.0


def test_figures_and_report_are_written(eval_dir: Path) -> None:
    for name in (
        "convergence.png",
        "arm.png",
        "condition-unreachable.png",
        "condition-twisted.png",
        "condition-locked.png",
    ):
        data = (eval_dir / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, name
    report = (eval_dir / "report.md").read_text()
    assert "![convergence](convergence.png)" in report and "![arm](arm.png)" in report
    for name in ("unreachable", "twisted", "locked"):
        assert f"condition-{name}.png" in report
    assert not list(eval_dir.glob(".*tmp"))


def test_first_mse_is_the_mse_of_the_start_poses(tiny_chain_model: Path) -> None:
    ckpt = load_checkpoint(tiny_chain_model)
    config = EvalConfig(targets=8, iterations=5, seed=3, methods=("gradient", "exact"), conditions=False)
    outcome = evaluate(ckpt, config)
    start_pose = ckpt.arm.forward_kinematics(torch.from_numpy(outcome.start)).numpy()
    start_mse = float(((start_pose - outcome.targets) ** 2).mean())
    for name in ("gradient", "exact"):
        assert outcome.metrics["methods"][name]["mse"][0] == pytest.approx(start_mse, rel=1e-9)
    # success is the share of targets whose joints' true pose is within the thresholds, recomputed here
    tol = outcome.metrics["success_thresholds"]
    for name, result in outcome.results.items():
        pose = ckpt.arm.forward_kinematics(torch.from_numpy(result.q))
        pe, re = pose_errors(pose, torch.from_numpy(outcome.targets))
        within = ((pe <= tol["pos"]) & (re <= tol["rot"])).double().mean().item()
        assert outcome.metrics["methods"][name]["success"] == pytest.approx(within), name
    # And the targets are reachable: the poses of joint vectors within the limits.
    q = ckpt.arm.sample_joints(8, np.random.default_rng(3))
    np.testing.assert_allclose(ckpt.arm.forward_kinematics(torch.from_numpy(q)).numpy(), outcome.targets)


def test_unreachable_condition_ends_finite_and_unconverged(tiny_chain_model: Path) -> None:
    ckpt = load_checkpoint(tiny_chain_model)
    outcome = evaluate(ckpt, EvalConfig(targets=2, iterations=30, methods=("exact",)))
    unreachable = next(s for s in outcome.conditions if s.name == "unreachable")
    assert np.isfinite(unreachable.result.q).all()
    assert not unreachable.result.converged.any()
    locked = next(s for s in outcome.conditions if s.name == "locked")
    np.testing.assert_array_equal(locked.result.q[:, list(locked.locked)], locked.start[:, list(locked.locked)])


def test_several_models_give_one_combined_plot(tiny_chain_model: Path, tmp_path: Path) -> None:
    out = tmp_path / "both"
    proc = run_cli(
        "eval",
        "--model",
        str(tiny_chain_model),
        "--model",
        str(tiny_chain_model),
        "--out",
        str(out),
        "--targets",
        "3",
        "--iterations",
        "5",
        "--no-conditions",
        "--methods",
        "exact,gradient",
    )
    assert proc.returncode == 0, proc.stderr
    assert (out / "convergence.png").is_file()
    combined = json.loads((out / "metrics.json").read_text())
    assert len(combined["models"]) == 2


@pytest.mark.parametrize(
    "args",
    [
        ["--targets", "0"],
        ["--iterations", "0"],
        ["--methods", "newton"],
        ["--restarts", "-1"],
    ],
)
def test_bad_eval_input_exits_2_with_one_line(tiny_chain_model: Path, tmp_path: Path, args: list[str]) -> None:
    out = tmp_path / "bad"
    proc = run_cli("eval", "--model", str(tiny_chain_model), "--out", str(out), *args)
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert not out.exists()


def test_eval_of_a_missing_model_exits_2(tmp_path: Path) -> None:
    proc = run_cli("eval", "--model", str(tmp_path / "none.pt"), "--out", str(tmp_path / "o"))
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()
