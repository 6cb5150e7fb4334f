"""Training and checkpoints: schedules, resume, NaN stop, curriculum, save/load (docs/design.md §2.2, §5)."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from dcmik_cli.data.datasets import read_dataset
from dcmik_cli.data.generate import GenDataConfig, generate_dataset
from dcmik_cli.errors import DcmikError
from dcmik_cli.geometry.arms import chain_arm
from dcmik_cli.learning import schedules, training
from dcmik_cli.learning.checkpoint import load_checkpoint, save_checkpoint
from dcmik_cli.learning.model import ModelConfig, PoseModel
from dcmik_cli.learning.training import (
    TrainConfig,
    TrainingDiverged,
    TrainingInterrupted,
    learning_rate,
    split_indices,
    train_model,
    validation_mse,
)

TINY = {"blocks": 4, "cells": 2, "batch_size": 32, "lr": 3e-2}


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> dict[int, Path]:
    folder = tmp_path_factory.mktemp("data")
    paths = {}
    for joints, rows in ((2, 600), (3, 600)):
        paths[joints] = folder / f"chain{joints}.parquet"
        generate_dataset(chain_arm(joints), GenDataConfig(samples=rows, seed=joints), paths[joints])
    return paths


# --- schedules --------------------------------------------------------------------------------------


def test_paper_schedule_stages() -> None:
    cfg = TrainConfig(schedule="paper")
    assert cfg.total_epochs == 140
    lrs = [learning_rate(cfg, e, 0, 10) for e in range(140)]
    assert lrs[0] == lrs[19] == 1e-2 and lrs[20] == 5e-3 and lrs[40] == 1e-3 and lrs[139] == 1e-5
    assert len(set(lrs)) == 7
    skip = TrainConfig(schedule="paper", skip_stages=2)
    assert skip.total_epochs == 100 and learning_rate(skip, 0, 0, 10) == 1e-3
    assert learning_rate(skip, 99, 0, 10) == 1e-5
    short = TrainConfig(schedule="paper", epochs=14)  # the 7 stages spread over 14 epochs
    assert [learning_rate(short, e, 0, 1) for e in range(0, 14, 2)] == [
        1e-2,
        5e-3,
        1e-3,
        5e-4,
        1e-4,
        5e-5,
        1e-5,
    ]
    scaled = TrainConfig(schedule="paper", lr=2e-2)
    assert learning_rate(scaled, 0, 0, 1) == pytest.approx(2e-2) and learning_rate(scaled, 139, 0, 1) == pytest.approx(
        2e-5
    )


def test_default_schedule_warms_up_then_decays() -> None:
    cfg = TrainConfig(epochs=10)
    lrs = [learning_rate(cfg, e, s, 50) for e in range(10) for s in range(50)]
    peak = max(lrs)
    assert peak == pytest.approx(schedules.DEFAULT_PEAK_LR)
    top = lrs.index(peak)
    assert 0 < top < len(lrs) // 10
    assert all(a >= b for a, b in zip(lrs[top:], lrs[top + 1 :], strict=False))
    assert lrs[-1] < peak * 0.01
    warm_start = TrainConfig(epochs=10, skip_stages=2)
    assert max(learning_rate(warm_start, e, s, 50) for e in range(10) for s in range(50)) == pytest.approx(peak * 0.1)


@pytest.mark.parametrize(
    "bad",
    [
        {"epochs": 0},
        {"cell": "gru"},
        {"schedule": "fast"},
        {"batch_size": 0},
        {"skip_stages": 7},
        {"val_fraction": 0.0},
        {"val_fraction": 1.0},
        {"lr": -1.0},
        {"blocks": 0},
    ],
)
def test_bad_train_config(bad: dict) -> None:
    with pytest.raises(DcmikError):
        TrainConfig(**bad)


def test_split_is_seeded_and_disjoint() -> None:
    tr, va = split_indices(1000, 0.1, seed=5)
    assert len(va) == 100 and len(tr) == 900 and not set(tr) & set(va)
    _, va2 = split_indices(1000, 0.1, seed=5)
    assert np.array_equal(va, va2) and not np.array_equal(va, split_indices(1000, 0.1, seed=6)[1])
    with pytest.raises(DcmikError):
        split_indices(1, 0.1, seed=0)


# --- training ---------------------------------------------------------------------------------------


def test_training_reduces_val_mse_and_saves_a_complete_checkpoint(data: dict[int, Path], tmp_path: Path) -> None:
    out = tmp_path / "m.pt"
    result = train_model(data[2], out, TrainConfig(epochs=6, **TINY))
    hist = result.history
    assert [r["epoch"] for r in hist] == list(range(1, 7))
    assert hist[-1]["val_mse"] < 0.8 * hist[0]["val_mse"]
    assert hist[-1]["val_mse"] < 0.6 * float(np.var(read_dataset(data[2]).pose, axis=0).mean())
    errors = {"val_pos_median", "val_pos_p95", "val_rot_median", "val_rot_p95"}  # issue 23: mm and degrees
    assert set(hist[0]) == {"epoch", "train_loss", "val_mse", "lr", "seconds", "samples_per_s", *errors}
    assert 0 < hist[-1]["val_pos_median"] <= hist[-1]["val_pos_p95"]
    assert hist[-1]["val_rot_median"] > 0
    # the normalisation is fitted on the training rows and lives in the model
    q = read_dataset(data[2]).q
    tr, _ = split_indices(len(q), 0.1, 0)
    np.testing.assert_allclose(result.model.in_mean.numpy(), q[tr].reshape(-1, 2, 3).mean((0, 1)), rtol=1e-5, atol=1e-6)
    raw = torch.load(out, weights_only=True)
    assert raw["format"] == 1 and raw["kind"] == "dcmik-model"
    assert {"model_config", "state_dict", "arm", "train_config", "history", "normalisation", "resume"} <= set(raw)
    assert raw["arm"] == chain_arm(2).to_json() and len(raw["history"]) == 6
    assert raw["train_config"]["cell"] == "dcm" and raw["train_config"]["blocks"] == 4


def test_save_load_round_trip_is_bit_exact(data: dict[int, Path], tmp_path: Path) -> None:
    out = tmp_path / "m.pt"
    result = train_model(data[2], out, TrainConfig(epochs=1, **TINY))
    ck = load_checkpoint(out)
    assert ck.config == result.model.config and ck.arm == chain_arm(2) and not ck.model.training
    assert ck.model.out.weight.dtype == torch.float32
    assert not any(p.requires_grad for p in ck.model.parameters())  # frozen for the solvers
    q = torch.rand(50, 6) * 2 - 1
    with torch.no_grad():
        assert torch.equal(ck.model(q), result.model(q))
    for k, v in result.model.state_dict().items():
        assert torch.equal(ck.model.state_dict()[k], v)
    # and once more through save_checkpoint itself
    again = tmp_path / "again.pt"
    save_checkpoint(again, ck.model, ck.arm, ck.train_config, ck.history)
    with torch.no_grad():
        assert torch.equal(load_checkpoint(again).model(q), result.model(q))


def test_resume_after_interrupt_equals_an_uninterrupted_run(data: dict[int, Path], tmp_path: Path) -> None:
    cfg = TrainConfig(epochs=4, **TINY)
    full = train_model(data[2], tmp_path / "full.pt", cfg)

    out = tmp_path / "cut.pt"

    def stop_after_two(rec: dict) -> None:
        if rec["epoch"] == 2:
            raise KeyboardInterrupt

    with pytest.raises(TrainingInterrupted) as info:
        train_model(data[2], out, cfg, on_epoch=stop_after_two)
    assert info.value.epoch == 2
    assert [r["epoch"] for r in load_checkpoint(out).history] == [1, 2]
    resumed = train_model(data[2], out, TrainConfig(), resume=True)  # settings come from the checkpoint
    assert resumed.start_epoch == 2 and [r["epoch"] for r in resumed.history] == [1, 2, 3, 4]
    for k, v in full.model.state_dict().items():
        assert torch.equal(resumed.model.state_dict()[k], v), k
    assert [r["val_mse"] for r in resumed.history] == [r["val_mse"] for r in full.history]
    # more epochs than before continue the same run further
    longer = train_model(data[2], out, TrainConfig(epochs=5), resume=True)
    assert [r["epoch"] for r in longer.history] == [1, 2, 3, 4, 5]


def test_resume_needs_a_checkpoint_of_this_data(data: dict[int, Path], tmp_path: Path) -> None:
    with pytest.raises(DcmikError, match="no checkpoint"):
        train_model(data[2], tmp_path / "none.pt", TrainConfig(), resume=True)
    out = tmp_path / "m.pt"
    train_model(data[2], out, TrainConfig(epochs=1, **TINY))
    with pytest.raises(DcmikError, match="not the dataset"):
        train_model(data[3], out, TrainConfig(epochs=2), resume=True)


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(
    data: dict[int, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    real_epoch = training._train_epoch

    def poisoned(run, epoch, on_batch):
        loss, lr, seconds = real_epoch(run, epoch, on_batch)
        if epoch == 2:  # the third epoch: the weights go bad
            with torch.no_grad():
                run.model.out.weight.fill_(float("nan"))
            return float("nan"), lr, seconds
        return loss, lr, seconds

    monkeypatch.setattr(training, "_train_epoch", poisoned)
    out = tmp_path / "m.pt"
    with pytest.raises(TrainingDiverged, match=r"epoch 3.*kept the last good checkpoint \(epoch 2\)"):
        train_model(data[2], out, TrainConfig(epochs=5, **TINY))
    ck = load_checkpoint(out)  # finite weights of epoch 2
    assert [r["epoch"] for r in ck.history] == [1, 2]
    assert all(bool(torch.isfinite(p).all()) for p in ck.model.parameters())


def test_huge_learning_rate_diverges_without_writing(data: dict[int, Path], tmp_path: Path) -> None:
    out = tmp_path / "m.pt"
    with pytest.raises(TrainingDiverged, match="nothing was saved"):
        train_model(data[2], out, TrainConfig(epochs=3, schedule="paper", **{**TINY, "lr": 1e6}))
    assert not out.exists()
    assert not list(tmp_path.iterdir())  # no temporary file left either


# --- curriculum ---------------------------------------------------------------------------------------


def test_curriculum_init_from_a_shorter_arm(data: dict[int, Path], tmp_path: Path) -> None:
    small = tmp_path / "chain2.pt"
    base = train_model(data[2], small, TrainConfig(epochs=8, **TINY))
    cfg = TrainConfig(
        epochs=1, batch_size=32, lr=3e-2, init_from=str(small), skip_stages=2
    )  # blocks/cells: the model's
    warm = train_model(data[3], tmp_path / "warm.pt", cfg)
    assert warm.model.config == base.model.config
    # the pretrained normalisation is carried over with the weights
    assert torch.equal(warm.model.in_mean, base.model.in_mean) and torch.equal(warm.model.out_std, base.model.out_std)
    # before any training, the pretrained weights predict the longer arm better than a fresh model
    init = load_checkpoint(small).model
    torch.manual_seed(0)
    fresh = PoseModel(init.config)
    ds = read_dataset(data[3])
    training.fit_normalisation(fresh, ds.q, ds.pose)
    q, pose = torch.from_numpy(ds.q).float(), torch.from_numpy(ds.pose).float()
    mse_init = validation_mse(init, init.normalise_input(q), pose)
    mse_fresh = validation_mse(fresh, fresh.normalise_input(q), pose)
    assert mse_init < mse_fresh
    # and after one epoch the warm start is ahead of training from scratch
    cold = train_model(data[3], tmp_path / "cold.pt", TrainConfig(epochs=1, **TINY))
    assert warm.history[0]["val_mse"] < cold.history[0]["val_mse"]


def test_init_from_must_match_cell_and_step_width(data: dict[int, Path], tmp_path: Path) -> None:
    small = tmp_path / "chain2.pt"
    train_model(data[2], small, TrainConfig(epochs=1, **TINY))
    with pytest.raises(DcmikError, match="cell"):
        train_model(data[3], tmp_path / "x.pt", TrainConfig(epochs=1, cell="lstm", init_from=str(small)))
    with pytest.raises(DcmikError, match="blocks"):
        train_model(data[3], tmp_path / "x.pt", TrainConfig(epochs=1, blocks=5, init_from=str(small)))
    # a one-value-per-step model (a URDF arm's) cannot start a chain model
    ck = load_checkpoint(small)
    urdf_like = PoseModel(ModelConfig(blocks=4, cells=2, step_width=1))
    from dcmik_cli.geometry.arms import urdf_arm

    arm = urdf_arm(Path(__file__).parents[1] / "data" / "arms" / "crustcrawler4.urdf")
    one = tmp_path / "one.pt"
    save_checkpoint(one, urdf_like, arm, ck.train_config, [])
    with pytest.raises(DcmikError, match="step width"):
        train_model(data[3], tmp_path / "x.pt", TrainConfig(epochs=1, init_from=str(one)))
    assert not (tmp_path / "x.pt").exists()


# --- untrusted / broken checkpoints --------------------------------------------------------------------


class _Evil:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_load_checkpoint_refuses_code_and_junk(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    evil_zip = tmp_path / "evil.pt"
    torch.save({"format": 1, "kind": "dcmik-model", "payload": _Evil(marker)}, evil_zip)
    evil_pickle = tmp_path / "evil.pkl"
    evil_pickle.write_bytes(pickle.dumps(_Evil(marker), protocol=2))
    for path in (evil_zip, evil_pickle):
        with pytest.raises(DcmikError, match=r"refusing|not a readable"):
            load_checkpoint(path)
    assert not marker.exists()

    with pytest.raises(DcmikError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x00not a checkpoint" * 10)
    with pytest.raises(DcmikError):
        load_checkpoint(junk)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(DcmikError, match="not a dcmik model checkpoint"):
        load_checkpoint(foreign)
    truncated = tmp_path / "truncated.pt"
    good = tmp_path / "good.pt"
    save_checkpoint(good, PoseModel(ModelConfig(blocks=2, cells=2)), chain_arm(1), {}, [])
    truncated.write_bytes(good.read_bytes()[:200])
    with pytest.raises(DcmikError):
        load_checkpoint(truncated)
    assert load_checkpoint(good).config.blocks == 2
