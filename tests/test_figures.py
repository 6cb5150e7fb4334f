"""Figures a reader believes (issue 15) and ``dcmik eval`` keyed by model file (issue 10 item 7).

The arm figures are built from real solves with the exact solver (no model needed) and read back from
the matplotlib figure: a failed panel says so in red with its errors, the axes name their unit, the
drawn solution ends where yourdfpy puts the end effector (metres for a URDF arm), and each panel's box
is equal in x, y, z and scaled to what it draws. ``dcmik eval`` with two models of one arm (a DCM and
an LSTM, in files of the same name) writes two folders, two labels and two different curves.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import matplotlib.colors as mcolors
import numpy as np
import pytest
import torch
import yourdfpy

from dcmik_cli.application.evaluation import summarise
from dcmik_cli.application.figures import FAILED, REACHED, make_convergence_figure, make_reach_figure
from dcmik_cli.application.report import model_keys
from dcmik_cli.geometry.arms import chain_arm, resolve_urdf_path, urdf_arm
from dcmik_cli.solving.solvers import SolveConfig, solve

CRUST = "data/arms/crustcrawler4.urdf"


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "dcmik_cli.cli.app", *args], capture_output=True, text=True)


def traced_solve(arm, targets: np.ndarray, iterations: int = 60):
    config = SolveConfig(method="exact", iterations=iterations, trace=True, trace_q=True)
    start = np.broadcast_to(arm.middle(), (len(targets), arm.dof)).copy()
    return solve(arm, torch.from_numpy(targets), config, start=torch.from_numpy(start))


def reachable_and_unreachable(arm, seed: int = 0) -> np.ndarray:
    """Two reachable targets and a third pushed to 1.5 arm lengths from the base (no pose reaches it)."""
    _, targets = arm.random_targets(3, np.random.default_rng(seed))
    targets[2, :3] *= 1.5 / np.linalg.norm(targets[2, :3])
    return targets


def panels(fig):
    return [ax for ax in fig.axes if ax.name == "3d"]


def test_failed_panel_is_marked_red_with_its_errors_and_reached_panels_green() -> None:
    arm = chain_arm(4)
    targets = reachable_and_unreachable(arm)
    result = traced_solve(arm, targets)
    assert result.converged.tolist() == [True, True, False]  # the scenario the test is about
    fig = make_reach_figure(arm, targets, result, "chain4")
    titles = [ax.title for ax in panels(fig)]
    assert len(titles) == 3
    for ok, title in zip(result.converged, titles, strict=True):
        text = title.get_text()
        assert ("reached" in text) == ok and ("failed" in text) == (not ok)
        assert mcolors.same_color(title.get_color(), REACHED if ok else FAILED)
    failed = titles[2].get_text()
    assert f"pos err {result.pos_err[2]:.1e} arm lengths" in failed
    assert f"rot err {result.rot_err[2]:.2g} rad" in failed
    assert f"after {result.iterations[2]} iterations" in failed


def test_chain_axes_are_in_arm_lengths_and_the_box_is_equal_and_fits_the_arm() -> None:
    arm = chain_arm(6)
    _, targets = arm.random_targets(2, np.random.default_rng(3))
    result = traced_solve(arm, targets)
    fig = make_reach_figure(arm, targets, result, "chain6")
    for i, ax in enumerate(panels(fig)):
        assert [ax.get_xlabel(), ax.get_ylabel(), ax.get_zlabel()] == [f"{c} (arm lengths)" for c in "xyz"]
        limits = np.array([ax.get_xlim(), ax.get_ylim(), ax.get_zlim()])
        widths = limits[:, 1] - limits[:, 0]
        np.testing.assert_allclose(widths, widths[0], rtol=1e-9)  # equal aspect
        # the solution (every joint, computed here with numpy) and the target inside the box ...
        solution = chain_points_numpy(result.q[i])
        inside = np.concatenate([solution, targets[i, None, :3]])
        assert np.all(inside >= limits[:, 0]) and np.all(inside <= limits[:, 1])
        # ... and the box scaled to them and the start: their largest extent plus the margin and frame axes
        start = chain_points_numpy(result.trace_q[0, i])
        assert widths[0] <= 1.3 * max(1.3 * np.ptp(inside, axis=0).max(), np.ptp(start, axis=0).max())
        assert widths[0] < 2.0  # not the fixed [-1, 1] box of old


def test_a_forty_joint_knot_fills_its_panel_rather_than_its_straight_start() -> None:
    arm = chain_arm(40)
    _, targets = arm.random_targets(1, np.random.default_rng(0))
    result = traced_solve(arm, targets)
    ax = panels(make_reach_figure(arm, targets, result, "chain40"))[0]
    limits = np.array([ax.get_xlim(), ax.get_ylim(), ax.get_zlim()])
    inside = np.concatenate([chain_points_numpy(result.q[0]), targets[:, :3]])
    assert np.all(inside >= limits[:, 0]) and np.all(inside <= limits[:, 1])
    # the straight start is one arm length tall; the box follows the knot, not the start
    assert np.ptp(chain_points_numpy(result.trace_q[0, 0]), axis=0).max() > 0.99
    assert limits[0, 1] - limits[0, 0] <= 1.6 * np.ptp(inside, axis=0).max() < 0.8


def chain_points_numpy(q: np.ndarray) -> np.ndarray:
    """Base and joint positions of the paper's chain (Rz Ry Rx, segment 1/n along z), in numpy."""

    def rz(t):
        return np.array([[np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0], [0, 0, 1]])

    def ry(t):
        return np.array([[np.cos(t), 0, np.sin(t)], [0, 1, 0], [-np.sin(t), 0, np.cos(t)]])

    def rx(t):
        return np.array([[1, 0, 0], [0, np.cos(t), -np.sin(t)], [0, np.sin(t), np.cos(t)]])

    n = len(q) // 3
    R, p, out = np.eye(3), np.zeros(3), [np.zeros(3)]
    for j in range(n):
        a, b, c = q[3 * j : 3 * j + 3]
        R = R @ rz(a) @ ry(b) @ rx(c)
        p = p + R[:, 2] / n
        out.append(p)
    return np.asarray(out)


def test_urdf_panels_are_in_metres_and_the_solution_ends_where_yourdfpy_puts_the_hand() -> None:
    arm = urdf_arm(CRUST)
    assert arm.scale != 1.0  # otherwise metres and arm lengths could not be told apart
    _, targets = arm.random_targets(2, np.random.default_rng(1))
    result = traced_solve(arm, targets, iterations=80)
    fig = make_reach_figure(arm, targets, result, "crustcrawler4")
    robot = yourdfpy.URDF.load(
        str(resolve_urdf_path(CRUST)), build_collision_scene_graph=False, load_meshes=False, load_collision_meshes=False
    )
    for i, ax in enumerate(panels(fig)):
        assert [ax.get_xlabel(), ax.get_ylabel(), ax.get_zlabel()] == [f"{c} (m)" for c in "xyz"]
        solution = next(line for line in ax.lines if line.get_linewidth() == 2.4)  # the solution's line
        tip = np.asarray(solution.get_data_3d())[:, -1]
        robot.update_cfg(dict(zip(arm.joint_names, result.q[i], strict=True)))
        expected = robot.get_transform(arm.ee_link, arm.base_link)[:3, 3]
        np.testing.assert_allclose(tip, expected, atol=1e-6)
        limits = np.array([ax.get_xlim(), ax.get_ylim(), ax.get_zlim()])
        assert np.all(limits[:, 0] <= expected) and np.all(expected <= limits[:, 1])
        assert "mm" in ax.get_title()
    error_axes = [ax for ax in fig.axes if ax.name != "3d"]
    assert [ax.get_ylabel() for ax in error_axes] == ["pos err (m)", "rot err (rad)"]


def test_convergence_plot_says_what_it_averages_and_draws_mean_and_median() -> None:
    arm = chain_arm(3)
    targets = reachable_and_unreachable(arm, seed=2)
    result = traced_solve(arm, targets, iterations=40)
    summary = summarise(result)
    # independent of the solver's own reduction: the median of the per-target curves, here with numpy
    per_target = result.trace_mse
    assert per_target is not None and per_target.shape == (len(result.mse_curve), 3)
    np.testing.assert_allclose(per_target.mean(axis=1), result.mse_curve, rtol=1e-12)
    np.testing.assert_allclose(summary["mse_median"], np.sort(per_target, axis=1)[:, 1], rtol=1e-12)
    # the per-target MSE of the returned pose is the 9-vector's squared error to its target
    np.testing.assert_allclose(per_target[-1], ((result.pose - targets) ** 2).mean(axis=1), rtol=1e-9, atol=1e-15)
    fig = make_convergence_figure({"exact": summary}, "chain3")
    ax = fig.axes[0]
    assert "mean over 3 targets" in ax.get_title() and "median" in ax.get_title()
    assert len(ax.lines) == 2 and ax.lines[1].get_linestyle() == "--"
    assert any(
        "67 % reached" in t.get_text()
        for legend in ax.findobj(lambda o: hasattr(o, "get_texts"))
        for t in legend.get_texts()
    )
    assert ax.get_yscale() == "log" and ax.get_xlabel() == "iteration"


def test_model_keys_keep_every_model_apart() -> None:
    keys = model_keys(
        [Path("a/model.pt"), Path("b/model.pt"), Path("c/lstm.pt"), Path("c/lstm.pt")],
        ["chain5"] * 4,
        ["dcm", "dcm", "lstm", "lstm"],
    )
    labels, folders = zip(*keys, strict=True)
    assert labels == (
        "chain5 (dcm, a/model.pt)",
        "chain5 (dcm, b/model.pt)",
        "chain5 (lstm, c/lstm.pt)",
        "chain5 (lstm, c/lstm.pt) #2",
    )
    assert folders == ("model", "model-2", "lstm", "lstm-2")


@pytest.fixture(scope="module")
def tiny_lstm_model(tiny_chain_model: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An LSTM of the same 2-joint chain as ``tiny_chain_model``, in a file of the same name."""
    from dcmik_cli.learning.training import TrainConfig, train_model

    folder = tmp_path_factory.mktemp("tiny-lstm")
    model = folder / "model.pt"
    train_model(
        tiny_chain_model.parent / "data.parquet",
        model,
        TrainConfig(cell="lstm", blocks=8, cells=3, epochs=3, batch_size=64, seed=0),
    )
    return model


@pytest.mark.slow
def test_eval_of_two_models_of_one_arm_writes_two_folders_and_two_curves(
    tiny_chain_model: Path, tiny_lstm_model: Path, tmp_path: Path
) -> None:
    out = tmp_path / "two"
    proc = run_cli(
        "eval",
        "--model",
        str(tiny_chain_model),
        "--model",
        str(tiny_lstm_model),
        "--out",
        str(out),
        "--targets",
        "4",
        "--iterations",
        "8",
        "--no-conditions",
        "--methods",
        "gradient",
    )
    assert proc.returncode == 0, proc.stderr
    models = json.loads((out / "metrics.json").read_text())["models"]
    assert [m["cell"] for m in models] == ["dcm", "lstm"]
    assert [m["folder"] for m in models] == ["model", "model-2"]
    labels = [m["label"] for m in models]
    assert labels == [f"chain2 (dcm, {tiny_chain_model})", f"chain2 (lstm, {tiny_lstm_model})"]
    for m in models:
        own = json.loads((out / m["folder"] / "metrics.json").read_text())
        assert own["cell"] == m["cell"] and own["model"] == m["model"]
        assert (out / m["folder"] / "convergence.png").is_file() and (out / m["folder"] / "arm.png").is_file()
    curves = [m["methods"]["gradient"]["mse"] for m in models]
    assert curves[0] != curves[1]  # two models, two curves (the targets and starts are the same)
    report = (out / "report.md").read_text()
    for label in labels:
        assert f"| {label} | gradient |" in report
    assert "(model/report.md)" in report and "(model-2/report.md)" in report
    assert (out / "convergence.png").is_file()


def test_report_sections_are_replaced_in_place_and_kept_by_the_paper_report(tmp_path: Path) -> None:
    from pipelines.cells_common import replace_section
    from pipelines.paper_report import KEPT_SECTION

    readme = tmp_path / "README.md"
    readme.write_text("# paper\n\ntable\n")
    replace_section(readme, "cells", "## cells\nfirst")
    replace_section(readme, "schedule", "## schedule\nonly")
    replace_section(readme, "cells", "## cells\nsecond")
    text = readme.read_text()
    assert text.startswith("# paper\n\ntable\n")
    assert "first" not in text and text.count("<!-- cells:begin -->") == 1
    assert text.index("second") < text.index("## schedule")  # replaced where it was, not appended again
    kept = [m.group(0) for m in KEPT_SECTION.finditer(text)]
    assert kept == [
        "<!-- cells:begin -->\n## cells\nsecond\n<!-- cells:end -->\n",
        "<!-- schedule:begin -->\n## schedule\nonly\n<!-- schedule:end -->\n",
    ]


def test_an_rnn_that_did_not_learn_is_named_with_the_learning_rate_check() -> None:
    from pipelines.cells_report import learning_rate_check

    cell = {"val_mse": 1e-3, "train_loss": 0.01}
    learnt = {"chain5": {"dcm": cell, "rnn": {**cell, "train_loss": 0.2}}}
    assert learning_rate_check(learnt, None) == []
    stuck = {"chain5": {"dcm": cell, "rnn": {**cell, "train_loss": 1.02}}, "chain10": {"dcm": cell}}
    text = " ".join(learning_rate_check(stuck, None))
    assert "did not learn at all on chain5 (final training loss 1.02)" in text and "chain10" not in text


def _ik(g1: float, l1: float, gr: float = 1.0, lr: float = 1.0) -> dict:
    keys = (("gradient", "one"), ("lm", "one"), ("gradient", "restarts"), ("lm", "restarts"))
    return dict(zip(keys, (g1, l1, gr, lr), strict=True))


def test_recurrence_pays_only_beyond_the_margin_and_without_losing_ik() -> None:
    from pipelines.cells_recurrence import MARGIN, recurrence_verdict

    dcm = {"val_mse": 1e-3, "success": _ik(0.96, 0.90)}
    ok, why = recurrence_verdict(dcm, {"val_mse": 3e-3, "success": _ik(0.95, 0.91)})
    assert ok and "3.0x lower" in why  # lm one point below the MLP's: within the slack
    ok, why = recurrence_verdict(dcm, {"val_mse": 0.9 * MARGIN * 1e-3, "success": _ik(0.5, 0.5)})
    assert not ok and "within" in why
    ok, why = recurrence_verdict(dcm, {"val_mse": 2e-4, "success": _ik(0.5, 0.5)})
    assert not ok and "MLP's validation MSE is 5.0x lower" in why
    ok, why = recurrence_verdict(dcm, {"val_mse": 1e-2, "success": _ik(0.99, 0.90)})
    assert not ok and "`gradient` from one start" in why and "`lm`" not in why


def test_the_earlier_dcm_rows_are_read_from_the_cells_section(tmp_path: Path) -> None:
    from pipelines.cells_common import replace_section
    from pipelines.cells_recurrence import earlier_dcm_rows

    readme = tmp_path / "README.md"
    table = [
        "Generated by `make paper-cells CELLS_EPOCHS=60 CELLS_SAMPLES=20000` on 2026-12-14 06:05 UTC. Machine: x.",
        "| arm | cell | parameters | val MSE | fresh-sample MSE | train minutes | g | i | l | i | g+ | l+ |",
        "| chain5 | dcm | 22,977 | 8.43e-04 | 8.89e-04 | 2.5 | 96 % | 44 | 90 % | 9 | 100 % | 100 % |",
        "| chain5 | lstm | 22,545 | 9.72e-04 | 1.03e-03 | 2.3 | 97 % | 43 | 89 % | 9 | 100 % | 100 % |",
        "| chain10 | dcm | 22,977 | 1.55e-03 | 1.60e-03 | 8.6 | 99 % | 44 | 100 % | 9 | 100 % | 99 % |",
        "| chain20 | dcm | 22,977 | 2.22e-03 | 2.26e-03 | 13.0 | 100 % | 44 | 100 % | 10 | 100 % | 100 % |",
    ]
    replace_section(readme, "cells", "\n".join(table))
    replace_section(readme, "schedule", "## schedule")
    replace_section(readme, "recurrence", "## recurrence", after="cells")  # next to the cells section
    text = readme.read_text()
    assert text.index("recurrence:begin") < text.index("schedule:begin")
    rows, made = earlier_dcm_rows(readme)
    assert made == "`make paper-cells CELLS_EPOCHS=60 CELLS_SAMPLES=20000` on 2026-12-14 06:05 UTC"
    assert set(rows) == {"chain5", "chain10", "chain20"} and rows["chain5"]["val_mse"] == 8.43e-4
    assert rows["chain10"]["success"][("lm", "restarts")] == 0.99 and rows["chain10"]["iters"]["gradient"] == "44"
    # a chain's minutes include its curriculum parent's: an epoch's time is its own minutes over the epochs
    assert rows["chain5"]["per_epoch"] == pytest.approx(2.5) and rows["chain20"]["per_epoch"] == pytest.approx(4.4)


def test_the_mlp_check_says_whether_the_rows_use_its_best_setting(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import pipelines.cells_recurrence as report

    def facts(lr: float | None, depth: int, mse: float) -> dict:
        return {"lr": lr, "val_mse": mse, "train_loss": 0.1, "train_config": {"depth": depth, "width": 99}}

    made = {
        "chain5-mlp-a.pt": facts(None, 2, 0.11),
        "chain5-mlp-b.pt": facts(3e-3, 2, 0.07),
        "chain5-mlp-c.pt": facts(3e-3, 4, 0.03),
    }
    for name in made:
        (tmp_path / name).write_bytes(b"")
    monkeypatch.setattr(report, "training_facts", lambda path: made[Path(path).name])
    models = [tmp_path / n for n in made]
    row = {"lr": 3e-3, "depth": 4, "val_mse": 0.03, "epochs": 60}
    text = " ".join(report.mlp_learning_rate_check({"chain5": {"mlp": row}}, models))
    assert "peak 0.03, depth 2 (width 99): validation MSE 1.10e-01" in text  # the schedule's default rate
    assert "the best of these settings" in text
    worse = {"chain5": {"mlp": {**row, "depth": 2, "val_mse": 0.07}}}
    assert "peak 0.003, depth 4 reaches a lower one (3.00e-02), so on chain5" in " ".join(
        report.mlp_learning_rate_check(worse, models)
    )
    assert report.mlp_learning_rate_check({"chain10": {"mlp": row}}, models) == []


def test_the_curriculum_section_counts_the_ancestors_epochs_and_names_a_model_that_did_not_learn(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import argparse

    import pipelines.cells_report as report

    made = {  # model -> (epochs with its ancestors, val MSE, final training loss)
        "chain20-scratch.pt": (60, 1.1e-2, 0.03),
        "chain20-init.pt": (60, 5.3e-3, 0.02),
        "chain40-scratch.pt": (90, 2.28e-1, 0.98),
        "chain40-init.pt": (60, 4.0e-3, 0.02),  # a parent left out of the count: not the same epochs
    }

    def facts(path: str) -> dict:
        epochs, mse, loss = made[Path(path).name]
        return {"epochs_with_parents": epochs, "val_mse": mse, "train_loss": loss, "seconds_with_parents": 60.0}

    def models(path: Path) -> list[dict]:
        arm = path.parent.name
        return [{"model": f"{arm}-{k}.pt", "label": k, "forward_mse": 0.0, "methods": {}} for k in ("scratch", "init")]

    monkeypatch.setattr(report, "training_facts", facts)
    monkeypatch.setattr(report, "load_models", models)
    args = argparse.Namespace(chains=["20", "40"], root=tmp_path, epochs=60, command="make paper-curriculum")
    text = report.pair_section(args, "curriculum")
    assert "| chain40 | scratch | 90 | 2.28e-01 |" in text and "| 0.980 |" in text
    assert "On chain40, `chain40-scratch` did not learn" in text and "On chain20" not in text
    assert "Not the same total epochs on chain40: 90 from scratch against 60" in text
    assert "2.1x on chain20, 57.0x on chain40" in text and "**Confirmed**" in text
