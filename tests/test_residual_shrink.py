"""A residual's start and its pull toward it (learning/stopping.py): a new residual starts at the zero correction
(the prior's pose), the first step moves the output layer only and the next ones every layer, the decoupled pull
toward it is ``θ ← θ − lr·λ·(θ − θ₀)`` after each step with ``λ = K / n_train`` as recorded, a residual trained
on few noisy poses of an arm its prior already is adds a smaller correction with ``K > 0`` than with ``K = 0``,
a run resumed takes its anchor from the checkpoint, and the log and ``dcmik info`` name K, n and λ;
``--residual-shrink`` without a prior is refused."""

from __future__ import annotations

import re

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pytest
import torch
from cli_run import dcmik_in_process as cli
from test_residual import EE, _run
from test_urdf import UNSEEN_URDF

from dcmik_cli.geometry.arms import urdf_arm_from_text
from dcmik_cli.geometry.units import matrix_to_quat
from dcmik_cli.learning import stopping, training
from dcmik_cli.learning.checkpoint import load_checkpoint, read_checkpoint_dict
from dcmik_cli.learning.residual import ResidualModel
from dcmik_cli.learning.training import TrainConfig, TrainingInterrupted, train_model

ROWS = 120  # few poses: 108 to train on
NOISE_M = 2e-4  # tracker noise per axis: the only difference between the arm and its prior


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Noisy poses of the arm its prior is (a zero residual), as a measured dataset."""
    folder = tmp_path_factory.mktemp("residual-shrink")
    urdf = folder / "arm.urdf"
    urdf.write_text(UNSEEN_URDF)
    arm = urdf_arm_from_text(UNSEEN_URDF, ee_link=EE)
    q = arm.sample_joints(ROWS, np.random.default_rng(3))
    with torch.no_grad():
        R, p = arm.end_effector(torch.from_numpy(q))
    xyz = p.numpy() * arm.scale + np.random.default_rng(4).normal(0.0, NOISE_M, (ROWS, 3))
    pose = np.concatenate([xyz, matrix_to_quat(R.numpy())], 1)
    cols = {n: q[:, j] for j, n in enumerate(arm.joint_names)}
    cols.update({c: pose[:, k] for k, c in enumerate(("x", "y", "z", "qx", "qy", "qz", "qw"))})
    pacsv.write_csv(pa.table(cols), folder / "log.csv")
    data = folder / "m.parquet"
    _run("gen-data", "--measurements", str(folder / "log.csv"), "--out", str(data))
    return {"folder": folder, "urdf": urdf, "arm": arm, "data": data}


def _config(files: dict, shrink: float | None, **kw: object) -> TrainConfig:
    small = {"blocks": 4, "cells": 1, "batch_size": 16, "lr": 1e-2, **kw}
    return TrainConfig(prior=str(files["urdf"]), prior_ee_link=EE, residual_shrink=shrink, **small)  # type: ignore[arg-type]


def _prepare(files: dict, shrink: float | None, **kw: object) -> training._Run:
    return training._prepare(
        files["data"], files["folder"] / "unused.pt", _config(files, shrink, **kw), torch.device("cpu"), False
    )


def test_a_new_residual_starts_at_the_priors_pose(files: dict) -> None:
    default = _prepare(files, None)
    assert default.config.residual_shrink == stopping.RESIDUAL_SHRINK  # the default, resolved and recorded
    assert default.shrink is not None and default.shrink.active == (stopping.RESIDUAL_SHRINK > 0)
    run = _prepare(files, 1.0)
    assert torch.count_nonzero(run.model.out.weight) == 0
    q = torch.from_numpy(files["arm"].sample_joints(64, np.random.default_rng(9)))
    with torch.no_grad():
        model, prior = ResidualModel(run.model, run.prior)(q.float()).double(), run.prior.pose9(q)
        correction = run.model(q.float())
    # the correction is the output's normalisation undone: zero to the float32 rounding of out_mean
    assert float(correction.abs().max()) <= 4 * float(torch.finfo(torch.float32).eps * run.model.out_mean.abs().max())
    assert float((model - prior).abs().max()) < 1e-6  # the float32 pose of the prior
    assert all(torch.equal(p, a) for p, a in zip(run.model.parameters(), run.shrink.anchor, strict=True))


def test_the_first_step_moves_the_output_layer_and_the_next_every_layer(files: dict) -> None:
    """From the zero correction the hidden layers' gradient is exactly zero (the output layer is), the output
    layer's is not; once it has moved, every layer learns."""
    run = _prepare(files, 0.0)
    loss = torch.nn.functional.mse_loss(run.model.core(run.split.u_train), run.split.y_train)
    loss.backward()
    grads = {n: p.grad for n, p in run.model.named_parameters()}
    assert float(grads["out.weight"].abs().max()) > 0
    assert all(float(g.abs().max()) == 0 for n, g in grads.items() if not n.startswith("out."))
    run.model.zero_grad(set_to_none=True)
    start = [p.detach().clone() for p in run.model.parameters()]
    training._train_epoch(run, 0, None)  # 7 steps
    moved = {n: not torch.equal(p, s) for (n, p), s in zip(run.model.named_parameters(), start, strict=True)}
    assert all(moved.values()), moved


def test_the_pull_is_lr_times_lambda_times_the_distance_to_the_start(
    files: dict, monkeypatch: pytest.MonkeyPatch
) -> None:
    """One training step: the optimizer's step (the data's gradient alone), then ``θ −= lr·λ·(θ − θ₀)``."""
    run = _prepare(files, 3.0, epochs=1, batch_size=200)  # one batch: one step
    n = len(run.split.u_train)
    assert n == ROWS - round(0.1 * ROWS) and run.shrink.strength == 3.0 / n
    params = list(run.model.parameters())
    with torch.no_grad():  # away from the start, so that the pull is visible
        for k, p in enumerate(params):
            p.add_(torch.randn(p.shape, generator=torch.Generator().manual_seed(k)) * 0.01)
    stepped: list[torch.Tensor] = []
    step = run.optimizer.step

    def record(*args: object, **kw: object) -> object:
        out = step(*args, **kw)
        stepped.extend(p.detach().clone() for p in params)
        return out

    monkeypatch.setattr(run.optimizer, "step", record)
    lr = training.learning_rate(run.config, 0, 0, 1)
    training._train_epoch(run, 0, None)
    assert len(stepped) == len(params)
    for p, after, a in zip(params, stepped, run.shrink.anchor, strict=True):
        assert torch.allclose(p.detach(), after - lr * 3.0 / n * (after - a), rtol=0, atol=1e-7)
    assert any(float((after - p.detach()).abs().max()) > 1e-6 for p, after in zip(params, stepped, strict=True))


def _correction_mm(model: ResidualModel, q: torch.Tensor, scale: float) -> float:
    with torch.no_grad():
        return float((model(q.float()).double()[:, :3] - model.prior.pose9(q)[:, :3]).norm(dim=1).max()) * scale * 1e3


def test_shrinkage_keeps_a_smaller_correction_on_an_arm_its_prior_already_is(
    files: dict, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Early stopping set aside (every epoch kept, the last one's weights saved): the pull alone keeps the
    network nearer no correction than the same run (same seed) without it, on poses it never saw."""
    monkeypatch.setattr(stopping.EarlyStop, "beats_prior", lambda self, rows: True)
    monkeypatch.setattr(stopping.EarlyStop, "done", lambda self: False)
    monkeypatch.setattr(stopping.EarlyStop, "restore", lambda self, model: False)
    q = torch.from_numpy(files["arm"].sample_joints(200, np.random.default_rng(11)))
    sizes = {}
    for k in (0.0, 100.0, 1000.0):
        out = files["folder"] / f"k{k:g}.pt"
        result = train_model(files["data"], out, _config(files, k, epochs=15))
        assert result.shrinkage is not None and result.shrinkage["K"] == k
        sizes[k] = _correction_mm(load_checkpoint(out).model, q, result.arm.scale)
    print(f"max |Δp| over 200 unseen poses (mm) by K: {sizes}")
    assert sizes[1000.0] < sizes[100.0] < sizes[0.0]


def test_the_record_log_and_info_say_k_n_and_lambda(files: dict, capsys: pytest.CaptureFixture[str]) -> None:
    out = files["folder"] / "cli.pt"
    code, text, err = cli(
        capsys, "train", "--data", str(files["data"]), "--prior", str(files["urdf"]), "--prior-ee-link", EE,
        "--blocks", "2", "--cells", "1", "--epochs", "2", "--residual-shrink", "2.5", "--out", str(out),
    )  # fmt: skip
    assert code == 0, err
    record = read_checkpoint_dict(out)["train_config"]
    n = record["train_rows"]
    assert record["residual_shrink"] == 2.5
    assert record["shrinkage"] == {
        "kind": stopping.SHRINK_KIND, "K": 2.5, "n": n, "lambda": 2.5 / n, "start": "the zero correction"
    }  # fmt: skip
    line = f"K 2.5 / n {n} = λ {2.5 / n:.4g}"
    assert line in re.sub(r"[│\s]+", " ", text) and "early stopping" in text
    code, text, _ = cli(capsys, "info", str(out))
    assert code == 0 and line in re.sub(r"[│\s]+", " ", text) and "early stopping" in text


def test_a_resumed_run_keeps_its_anchor_and_equals_an_uninterrupted_one(files: dict) -> None:
    config = _config(files, 5.0, epochs=3)
    full = train_model(files["data"], files["folder"] / "full.pt", config)
    out = files["folder"] / "cut.pt"

    def stop_after_one(rec: dict) -> None:
        if rec["epoch"] == 1:
            raise KeyboardInterrupt

    with pytest.raises(TrainingInterrupted):
        train_model(files["data"], out, config, on_epoch=stop_after_one)
    anchor = read_checkpoint_dict(out)["resume"]["anchor"]
    assert torch.count_nonzero(anchor["out.weight"]) == 0 and set(anchor) == {
        n for n, _ in full.model.named_parameters()
    }
    resumed = train_model(files["data"], out, TrainConfig(), resume=True)
    assert resumed.shrinkage == full.shrinkage
    # the same steps: the penalty of epochs 2 and 3 pulls toward the stored start, not the weights resumed from
    for key in ("train_loss", "val_mse", "val_score"):
        assert [r[key] for r in resumed.history] == [r[key] for r in full.history], key


def test_shrink_without_a_prior_is_refused(files: dict, capsys: pytest.CaptureFixture[str]) -> None:
    out = files["folder"] / "whole.pt"
    code, _, err = cli(capsys, "train", "--data", str(files["data"]), "--residual-shrink", "1", "--out", str(out))
    assert code == 2 and "--residual-shrink" in err and "--prior" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1 and not out.exists()
    code, _, err = cli(
        capsys, "train", "--data", str(files["data"]), "--prior", str(files["urdf"]), "--prior-ee-link", EE,
        "--residual-shrink", "-1", "--out", str(out),
    )  # fmt: skip
    assert code == 2 and "non-negative" in err and not out.exists()
