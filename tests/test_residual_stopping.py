"""A residual's small parts: its model arm keeps the prior's name and reach (not the measurement file's
name and farthest point), and its training stops early on the held-out position (mm) and rotation (mrad)
error, keeping the best epoch's weights, which the log and ``dcmik info`` name; other models train as
before (no score, no early stop)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pytest
import torch
from cli_run import dcmik_in_process as cli
from test_residual import ARM_LENGTH, EE, _run, transmission
from test_urdf import UNSEEN_URDF

from dcmik_cli.data.datasets import read_dataset
from dcmik_cli.geometry.arms import urdf_arm_from_text
from dcmik_cli.geometry.units import matrix_to_quat
from dcmik_cli.learning import stopping
from dcmik_cli.learning.checkpoint import load_checkpoint, read_checkpoint_dict
from dcmik_cli.learning.residual import in_arm_lengths
from dcmik_cli.learning.training import split_indices, validation_errors


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict:
    folder = tmp_path_factory.mktemp("residual-stop")
    nominal = folder / "nominal.urdf"
    nominal.write_text(UNSEEN_URDF)
    arm = urdf_arm_from_text(UNSEEN_URDF, ee_link=EE)
    q = arm.sample_joints(1500, np.random.default_rng(1))
    with torch.no_grad():
        R, p = arm.end_effector(torch.from_numpy(transmission(q)))
    pose = np.concatenate([p.numpy() * arm.scale, matrix_to_quat(R.numpy())], 1)
    cols = {n: q[:, j] for j, n in enumerate(arm.joint_names)}
    cols.update({c: pose[:, k] for k, c in enumerate(("x", "y", "z", "qx", "qy", "qz", "qw"))})
    pacsv.write_csv(pa.table(cols), folder / "tracker-log.csv")
    measured = folder / "m.parquet"
    _run(
        "gen-data",
        "--measurements",
        str(folder / "tracker-log.csv"),
        "--arm-length",
        str(ARM_LENGTH),
        "--out",
        str(measured),
    )
    return {"folder": folder, "nominal": nominal, "arm": arm, "measured": measured, "pose_m": pose}


@pytest.fixture(scope="module")
def stopped(files: dict) -> Path:
    """A residual run given 60 epochs at a rough learning rate, patience 3: it stops early."""
    out = files["folder"] / "r.pt"
    patience = stopping.RESIDUAL_PATIENCE
    stopping.RESIDUAL_PATIENCE = 3
    try:
        _run(
            "train", "--data", str(files["measured"]), "--prior", str(files["nominal"]), "--prior-ee-link", EE,
            "--blocks", "4", "--cells", "1", "--epochs", "60", "--lr", "0.03", "--out", str(out),
        )  # fmt: skip
    finally:
        stopping.RESIDUAL_PATIENCE = patience
    return out


def test_the_model_arm_has_the_priors_name_and_reach(files: dict, stopped: Path) -> None:
    ds = read_dataset(files["measured"])
    assert ds.arm.name == "tracker-log" and ds.arm.scale == ARM_LENGTH  # the measured arm: its file, its length
    ck = load_checkpoint(stopped)
    prior = files["arm"]
    assert ck.arm.name == prior.name == "unseen-tool"
    assert ck.arm.scale == pytest.approx(prior.scale) and prior.scale > ARM_LENGTH + 0.1
    assert ck.arm.kind == "measured" and ck.arm.joint_names == ds.arm.joint_names
    assert np.array_equal(ck.arm.limits()[0], ds.arm.limits()[0])
    # the pose in metres is the same whatever the arm length it is written in
    q = torch.from_numpy(ds.q[:50])
    with torch.no_grad():
        prior_pose = ck.model.prior.pose9(q)
    assert np.allclose(
        prior_pose[:, :3].numpy() * ck.arm.scale, prior.forward_kinematics(q)[:, :3].numpy() * prior.scale
    )
    back = in_arm_lengths(in_arm_lengths(ds.pose, ds.arm, ck.arm), ck.arm, ds.arm)
    assert np.allclose(back, ds.pose, rtol=1e-14, atol=0)


def test_a_target_within_the_priors_reach_is_not_warned_about(
    files: dict, stopped: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A pose 0.7 m out lies beyond the measured file's arm length (0.6 m) but within the prior's."""
    reach = files["arm"].scale
    for distance, warned in ((0.7, False), (reach + 0.1, True)):
        code, out, err = cli(
            capsys, "solve", "--model", str(stopped), "--method", "lm", "--no-feedback", "--iterations", "5",
            "--pose", f"{distance},0,0", "--out", str(tmp_path / "s.csv"),
        )  # fmt: skip
        assert code == 0, err
        assert ("beyond the reach" in out + err) == warned, (distance, out + err)
        if warned:
            assert f"unseen-tool ({reach:.4g} m" in (out + err).replace("\n", " ")


def test_training_stops_on_the_held_out_mm_and_mrad_and_keeps_the_best_epoch(
    files: dict, stopped: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    d = read_checkpoint_dict(stopped)
    history, record = d["history"], d["train_config"]["early_stopping"]
    assert record["criterion"] == stopping.CRITERION and record["patience"] == 3
    scale = load_checkpoint(stopped).arm.scale
    scores = [h["val_pos_median"] * scale * 1e3 + h["val_rot_median"] * 1e3 for h in history]
    assert np.allclose([h["val_score"] for h in history], scores, rtol=1e-12)
    best = int(np.argmin(scores)) + 1
    assert record["best_epoch"] == best and record["epochs_run"] == len(history)
    assert len(history) < 60 and len(history) == best + 3  # stopped: 3 epochs without a lower score
    # the weights saved are the best epoch's: their validation errors are that epoch's record
    ck = load_checkpoint(stopped)
    ds = read_dataset(files["measured"])
    _, val = split_indices(len(ds), 0.1, 0)
    net = ck.model.net
    u = net.normalise_input(torch.from_numpy(ds.q[val]).float())
    target = torch.from_numpy(in_arm_lengths(ds.pose[val], ds.arm, ck.arm))
    with torch.no_grad():
        prior = ck.model.prior.pose9(torch.from_numpy(ds.q[val]))
    from dcmik_cli.learning.residual import residual_targets

    residual = torch.from_numpy(residual_targets(ck.model.prior, ds.q[val], target.numpy())).float()
    _, pos, rot = validation_errors(net, u, residual, prior.float())
    assert float(np.median(pos)) == pytest.approx(history[best - 1]["val_pos_median"], rel=1e-5)
    assert float(np.median(rot)) == pytest.approx(history[best - 1]["val_rot_median"], rel=1e-5)
    code, out, _ = cli(capsys, "info", str(stopped))
    assert code == 0 and "early stopping" in out and "rotation error median (mrad)" in out
    import re

    assert f"at epoch {best} of {len(history)} run" in re.sub(r"[│\s]+", " ", out)


def test_a_whole_pose_model_has_no_score_and_no_early_stop(files: dict, tmp_path: Path) -> None:
    data = tmp_path / "sim.parquet"
    _run("gen-data", "--urdf", str(files["nominal"]), "--ee-link", EE, "--samples", "400", "--out", str(data))
    out = tmp_path / "m.pt"
    _run("train", "--data", str(data), "--blocks", "2", "--cells", "1", "--epochs", "3", "--out", str(out))
    d = read_checkpoint_dict(out)
    assert len(d["history"]) == 3 and "early_stopping" not in d["train_config"]
    assert all("val_score" not in h for h in d["history"])
