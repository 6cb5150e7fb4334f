"""Measured data against a prior: ``gen-data --measurements`` of several files is their rows in order (a
planned set and the moves logged since); a residual whose every epoch is no better than its prior row by
row keeps the prior alone (epoch 0, an exact zero correction), named by the log; the paired test that
decides it; and ``calibrate``'s second sweep over the term groups its first dropped."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pytest
import torch
from cli_run import dcmik_in_process as cli
from test_residual import EE, _run
from test_urdf import UNSEEN_URDF

from dcmik_cli.data.datasets import read_dataset
from dcmik_cli.geometry.arms import urdf_arm_from_text
from dcmik_cli.geometry.units import matrix_to_quat
from dcmik_cli.learning import stopping
from dcmik_cli.learning.checkpoint import load_checkpoint, read_checkpoint_dict

COLUMNS = ("x", "y", "z", "qx", "qy", "qz", "qw")


def _poses(arm: object, q: np.ndarray, noise: float, seed: int) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    with torch.no_grad():
        R, p = arm.end_effector(torch.from_numpy(q))  # type: ignore[attr-defined]
    rng = np.random.default_rng(seed)
    xyz = p.numpy() * arm.scale + rng.normal(0.0, noise, size=(len(q), 3))  # type: ignore[attr-defined]
    turn = Rotation.from_rotvec(rng.normal(0.0, 6 * noise, size=(len(q), 3)))
    quat = (turn * Rotation.from_quat(matrix_to_quat(R.numpy()))).as_quat()
    return np.concatenate([xyz, quat], 1)


def _write(path: Path, names: list[str], q: np.ndarray, pose: np.ndarray) -> Path:
    cols = {n: q[:, list(names).index(n)] for n in names}
    cols.update({c: pose[:, k] for k, c in enumerate(COLUMNS)})
    pacsv.write_csv(pa.table(cols), path)
    return path


@pytest.fixture(scope="module")
def case(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The nominal arm measured with tracker noise (nothing for a residual to learn), in one file and split
    in two (the second with its joint columns in another order)."""
    folder = tmp_path_factory.mktemp("residual-prior")
    nominal = folder / "nominal.urdf"
    nominal.write_text(UNSEEN_URDF)
    arm = urdf_arm_from_text(UNSEEN_URDF, ee_link=EE)
    q = arm.sample_joints(400, np.random.default_rng(3))
    pose = _poses(arm, q, 5e-5, 4)
    names = list(arm.joint_names)
    whole = _write(folder / "whole.csv", names, q, pose)
    first = _write(folder / "planned.csv", names, q[:150], pose[:150])
    cols = {n: q[150:, names.index(n)] for n in reversed(names)}
    cols.update({c: pose[150:, k] for k, c in enumerate(COLUMNS)})
    second = folder / "moves.csv"
    pacsv.write_csv(pa.table(cols), second)
    return {"folder": folder, "nominal": nominal, "arm": arm, "whole": whole, "parts": [first, second], "q": q}


def test_several_measurement_files_are_their_rows_in_order(case: dict, capsys: pytest.CaptureFixture[str]) -> None:
    folder = case["folder"]
    one, two = folder / "one.parquet", folder / "two.parquet"
    _run("gen-data", "--measurements", str(case["whole"]), "--out", str(one))
    first, second = case["parts"]
    _run("gen-data", "--measurements", str(first), "--measurements", str(second), "--out", str(two))
    a, b = read_dataset(one), read_dataset(two)
    assert np.array_equal(a.q, b.q) and np.array_equal(a.pose, b.pose)
    assert a.arm.scale == b.arm.scale and np.array_equal(a.arm.limits()[0], b.arm.limits()[0])
    other = folder / "other.csv"
    q = case["q"][:20]
    names = [f"j{k}" for k in range(q.shape[1])]
    _write(other, names, q, _poses(case["arm"], q, 0.0, 0))
    bad = folder / "x.parquet"
    files = ["--measurements", str(first), "--measurements", str(other)]
    code, out, err = cli(capsys, "gen-data", *files, "--out", str(bad))
    assert code != 0 and "the same joints" in (out + err).replace("\n", " ")


@pytest.fixture(scope="module")
def at_prior(case: dict) -> Path:
    """A residual over the very arm that was measured: its epochs can only learn the noise."""
    data = case["folder"] / "noise.parquet"
    _run("gen-data", "--measurements", str(case["whole"]), "--out", str(data))
    out = case["folder"] / "r.pt"
    patience = stopping.RESIDUAL_PATIENCE
    stopping.RESIDUAL_PATIENCE = 4
    try:
        _run(
            "train", "--data", str(data), "--prior", str(case["nominal"]), "--prior-ee-link", EE,
            "--blocks", "4", "--cells", "1", "--epochs", "30", "--out", str(out),
        )  # fmt: skip
    finally:
        stopping.RESIDUAL_PATIENCE = patience
    return out


def test_a_residual_no_better_than_its_prior_keeps_the_prior(
    case: dict, at_prior: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    d = read_checkpoint_dict(at_prior)
    record = d["train_config"]["early_stopping"]
    assert record["best_epoch"] == 0 and record["weights"].startswith("the prior alone")
    assert record["prior_score"] == pytest.approx(d["history"][0]["val_prior_score"])
    assert len(d["history"]) == 4  # patience counted from epoch 0
    ck = load_checkpoint(at_prior)
    q = torch.from_numpy(case["arm"].sample_joints(50, np.random.default_rng(9)))
    with torch.no_grad():
        assert torch.count_nonzero(ck.model.net(q)) == 0  # an exact zero correction
        ours = ck.model(q).double()
        prior = ck.model.prior.pose9(q)
    assert torch.allclose(ours, prior, atol=1e-6)
    code, out, _ = cli(capsys, "info", str(at_prior))
    assert code == 0 and "beat the prior alone" in re.sub(r"[│\s]+", " ", out)


def test_an_epoch_beats_the_prior_only_by_more_than_two_standard_errors() -> None:
    stop = stopping.EarlyStop(metres=1.0)
    rng = np.random.default_rng(0)
    base = rng.uniform(0.05, 0.15, size=50)  # mm + mrad per row (metres 1: pos in m -> 1e3 mm)
    stop.prior_rows = base.copy()
    rows = lambda score: {"pos": score / 1e3, "rot": np.zeros_like(score)}  # noqa: E731
    assert stop.beats_prior(rows(base * 0.8))  # every row better
    noise = rng.normal(0.0, 0.02, size=50)
    luck = base + noise - noise.mean() - 0.001  # lower on average, well within the rows' scatter
    assert not stop.beats_prior(rows(luck))
    assert stopping.EarlyStop(metres=1.0).beats_prior(rows(luck))  # no prior scored: no test


def test_calibrate_tries_each_dropped_group_once_more(case: dict) -> None:
    """On an arm whose only error is geometric (every joint's zero 2 mrad off) every joint term is dropped
    and nothing changes between the sweeps: the second tries none of them again (the same fits); with a
    group kept in the first sweep, the second tries the groups dropped before it."""
    import json

    q = case["q"][:150]
    names = list(case["arm"].joint_names)
    measured = _write(case["folder"] / "offset.csv", names, q, _poses(case["arm"], q + 0.002, 5e-5, 5))
    out = case["folder"] / "cal.json"
    report = case["folder"] / "cal-report.json"
    _run(
        "calibrate", "--urdf", str(case["nominal"]), "--ee-link", EE, "--measurements", str(measured),
        "--harmonics", "1", "--out", str(out), "--report", str(report),
    )  # fmt: skip
    stages = json.loads(report.read_text())["stages"]
    dropped = [s["terms"] for s in stages if s.get("sweep") == 1 and not s["kept"]]
    assert dropped and not any(s["kept"] for s in stages[1:])
    assert not [s for s in stages if s.get("sweep") == 2]
    # a second harmonic in every joint: harmonic 1 is dropped before harmonic 2 is kept, then tried again
    bent = q + 0.003 * np.sin(2 * q)
    measured = _write(case["folder"] / "harmonic.csv", names, q, _poses(case["arm"], bent + 0.002, 5e-5, 6))
    _run(
        "calibrate", "--urdf", str(case["nominal"]), "--ee-link", EE, "--measurements", str(measured),
        "--harmonics", "2", "--out", str(out), "--report", str(report),
    )  # fmt: skip
    stages = json.loads(report.read_text())["stages"]
    assert next(s for s in stages if s["terms"] == "harmonic 2")["kept"]
    first = [s for s in stages if s.get("sweep") == 1]
    kept_after = [any(t["kept"] for t in first[k + 1 :]) for k in range(len(first))]
    retried = [s["terms"] for s, later in zip(first, kept_after, strict=True) if not s["kept"] and later]
    again = [s["terms"] for s in stages if s.get("sweep") == 2]
    assert retried and again == retried, stages  # dropped before a kept group: tried again; after it: not


def test_a_fit_worse_in_position_but_better_in_rotation_is_of_this_arm() -> None:
    """``calibrate`` refuses a fit worse than nominal on the held-out rows, not one that trades 0.3 mm of
    position for half the rotation error (few rows of an arm whose joints err much)."""
    from types import SimpleNamespace

    from dcmik_cli.calibration.calibrate import CalibrationConfig
    from dcmik_cli.cli.calibrate import _check_fit
    from dcmik_cli.errors import DcmikError

    before = {"pos_median_mm": 3.795, "rot_median_rad": 0.0112}
    traded = SimpleNamespace(before=before, after={"pos_median_mm": 4.128, "rot_median_rad": 0.00493})
    _check_fit(traded, CalibrationConfig())
    worse = SimpleNamespace(before=before, after={"pos_median_mm": 4.128, "rot_median_rad": 0.0113})
    with pytest.raises(DcmikError, match="do not fit this arm"):
        _check_fit(worse, CalibrationConfig())
