"""``dcmik plan-poses``: the identification Jacobian against finite differences of the chain, the greedy
D-optimal pick against brute force (the best subset of a tiny pool, and each step's best addition by a
direct log det), the index computed incrementally against a direct log det, determinism, the plan read
back by ``calibrate --measurements`` once poses are added, and the refusals (one line, exit 2, an existing
output untouched)."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pytest
import torch
from cli_run import dcmik_in_process as cli
from test_calibrate import EE, JOINTS, measure_rows, perturbed
from test_urdf import UNSEEN_URDF

from dcmik_cli.calibration.calibrate import CalibrationConfig, calibration_chain, min_rows, rotation_residual
from dcmik_cli.calibration.planning import (
    PlanConfig,
    d_optimality,
    greedy_d_optimal,
    identifiable_count,
    identification_blocks,
    plan_poses,
)
from dcmik_cli.errors import DcmikError
from dcmik_cli.geometry.arms import urdf_arm_from_text


@pytest.fixture(scope="module")
def chain():  # type: ignore[no-untyped-def]
    return calibration_chain(UNSEEN_URDF, EE, None, "unseen")


def _pool(chain, n: int, seed: int = 3) -> np.ndarray:  # type: ignore[no-untyped-def]
    arm = urdf_arm_from_text(UNSEEN_URDF, ee_link=EE)
    return arm.sample_joints(n, np.random.default_rng(seed))


def test_blocks_are_the_whitened_residuals_derivative_by_finite_differences(chain) -> None:  # type: ignore[no-untyped-def]
    """Each block is d (position / pos_sigma, rotation residual / rot_sigma) / d (θ / prior width),
    checked by central differences of the chain's own pose (an independent route: no autograd)."""
    config = CalibrationConfig(pos_sigma=1e-4, rot_sigma=5e-4, prior_pos=0.02, prior_rot=0.01)
    q = _pool(chain, 6)
    blocks = identification_blocks(chain, q, config)
    width = np.where(chain.is_rotation(), config.prior_rot, config.prior_pos)
    qt = torch.from_numpy(q)
    with torch.no_grad():
        R0, p0 = chain.end_effector(torch.zeros(chain.n_params, dtype=torch.float64), qt)

    def residual(theta: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            R, p = chain.end_effector(torch.from_numpy(theta), qt)
        return torch.cat([(p - p0) / config.pos_sigma, rotation_residual(R, R0) / config.rot_sigma], 1).numpy()

    h = 1e-6
    fd = np.empty_like(blocks)
    for k in range(chain.n_params):
        step = np.zeros(chain.n_params)
        step[k] = h * width[k]
        fd[:, :, k] = (residual(step) - residual(-step)) / (2 * h)
    scale = np.abs(fd).max()
    assert np.abs(blocks - fd).max() < 1e-6 * scale


def test_greedy_against_the_best_subset_and_each_steps_best_addition(chain) -> None:  # type: ignore[no-untyped-def]
    """A tiny pool: the greedy's index is at most the exhaustive best subset's and at least 1 - 1/e of
    it (log det(I + ·) is monotone submodular, zero for no rows); every pick is the candidate whose
    addition gives the largest direct log det; the incremental index is the direct log det."""
    blocks = identification_blocks(chain, _pool(chain, 10), PlanConfig().calibration())
    k = 3
    picks, trace = greedy_d_optimal(blocks, k)
    best = max(d_optimality(blocks[list(s)]) for s in itertools.combinations(range(len(blocks)), k))
    greedy = d_optimality(blocks[picks])
    print(f"greedy {greedy:.6f}, best subset {best:.6f}")
    assert greedy <= best + 1e-9
    assert greedy >= (1 - 1 / math.e) * best
    chosen: list[int] = []
    for step in range(k):
        direct = [d_optimality(blocks[[*chosen, c]]) if c not in chosen else -math.inf for c in range(len(blocks))]
        assert picks[step] == int(np.argmax(direct))
        chosen.append(int(picks[step]))
        assert trace[step] == pytest.approx(d_optimality(blocks[chosen]), rel=1e-10, abs=1e-9)


def test_incremental_index_over_a_long_plan(chain) -> None:  # type: ignore[no-untyped-def]
    blocks = identification_blocks(chain, _pool(chain, 400), PlanConfig().calibration())
    picks, trace = greedy_d_optimal(blocks, 60)
    assert len(set(picks.tolist())) == 60  # each candidate once
    for n in (1, 10, 30, 60):
        assert trace[n - 1] == pytest.approx(d_optimality(blocks[picks[:n]]), rel=1e-10)
    assert np.all(np.diff(trace) > 0)
    assert d_optimality(blocks[picks]) > d_optimality(blocks[:60])  # better than the pool's first 60


def test_plan_is_deterministic_within_limits_and_beats_random(chain) -> None:  # type: ignore[no-untyped-def]
    config = PlanConfig(count=30, seed=4, candidates=500)
    a, b = plan_poses(chain, config), plan_poses(chain, config)
    assert np.array_equal(a.q, b.q)
    other = plan_poses(chain, PlanConfig(count=30, seed=5, candidates=500))
    assert not np.array_equal(a.q, other.q)
    lo, hi = urdf_arm_from_text(UNSEEN_URDF, ee_link=EE).limits()
    assert np.all(a.q >= lo) and np.all(a.q <= hi)
    assert a.index > a.random_index
    assert a.identifiable == identifiable_count(identification_blocks(chain, a.q, config.calibration()))
    assert a.identifiable < chain.n_params  # the shifts along revolute axes are not seen


def _urdf(tmp_path: Path) -> Path:
    path = tmp_path / "nominal.urdf"
    path.write_text(UNSEEN_URDF)
    return path


def test_cli_writes_the_same_file_for_a_seed_and_calibrate_reads_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    urdf = _urdf(tmp_path)
    args = ["plan-poses", "--urdf", str(urdf), "--ee-link", EE, "--count", "40", "--seed", "2"]
    code, out, err = cli(capsys, *args, "--out", str(tmp_path / "a.csv"))
    assert code == 0, err
    assert "identifiable" in out
    code, _, err = cli(capsys, *args, "--out", str(tmp_path / "b.csv"))
    assert code == 0, err
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()
    table = pacsv.read_csv(tmp_path / "a.csv")
    assert table.column_names == JOINTS and table.num_rows == 40
    q = np.stack([table.column(n).to_numpy() for n in JOINTS], 1)
    chain = calibration_chain(UNSEEN_URDF, EE, None, "unseen")
    plan = plan_poses(chain, PlanConfig(count=40, seed=2))
    assert np.array_equal(q, plan.q)  # round-trip floats
    # the poses measured on the real arm added: calibrate reads the file and improves on the nominal
    real = tmp_path / "real.urdf"
    real.write_text(perturbed(UNSEEN_URDF))
    pose = measure_rows(real, q)
    for k, c in enumerate(("x", "y", "z", "qx", "qy", "qz", "qw")):
        table = table.append_column(c, pa.array(pose[:, k]))
    measured = tmp_path / "measured.csv"
    pacsv.write_csv(table, measured)
    report = tmp_path / "cal.json"
    code, _, err = cli(
        capsys, "calibrate", "--urdf", str(urdf), "--ee-link", EE, "--measurements", str(measured),
        "--out", str(tmp_path / "cal.urdf"), "--report", str(report),
    )  # fmt: skip
    assert code == 0, err
    import json

    r = json.loads(report.read_text())
    assert r["holdout_before"]["pos_median_mm"] > 1.0 and r["holdout_after"]["pos_median_mm"] < 1e-3


def test_refusals_leave_an_existing_output_untouched(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    urdf = _urdf(tmp_path)
    out = tmp_path / "plan.csv"
    out.write_text("keep me\n")
    chain = calibration_chain(UNSEEN_URDF, EE, None, "unseen")
    need = max(24, min_rows(chain, CalibrationConfig().holdout))
    broken = tmp_path / "broken.urdf"
    broken.write_text("<robot name='x'><link name='a'/>")
    cases = [
        (["--urdf", str(urdf), "--ee-link", EE, "--count", str(need - 1)], f"plan at least {need} poses"),
        (["--urdf", str(tmp_path / "none.urdf"), "--ee-link", EE, "--count", "40"], "URDF file not found"),
        (["--urdf", str(broken), "--count", "40"], "broken.urdf"),
        (["--urdf", str(urdf), "--ee-link", "nowhere", "--count", "40"], "nowhere"),
        (["--urdf", str(urdf), "--ee-link", EE, "--count", "40", "--candidates", "30"], "--candidates"),
        (["--urdf", str(urdf), "--ee-link", EE, "--count", "0"], "--count must be at least 1"),
        (["--urdf", str(urdf), "--ee-link", EE, "--count", "40", "--pos-sigma", "0"], "--pos-sigma"),
    ]
    for args, words in cases:
        code, _, err = cli(capsys, "plan-poses", *args, "--out", str(out))
        assert code == 2, (args, err)
        assert words in err and err.count("\n") == 1, (args, err)
        assert out.read_text() == "keep me\n"
    code, _, err = cli(capsys, "plan-poses", "--urdf", str(urdf), "--ee-link", EE, "--out", str(tmp_path / "p.txt"))
    assert code == 2 and ".csv" in err and not (tmp_path / "p.txt").exists()
    code, _, err = cli(capsys, "plan-poses", "--urdf", str(urdf), "--ee-link", EE, "--out", str(urdf))
    assert code == 2 and urdf.read_text() == UNSEEN_URDF


def test_library_refuses_too_few_poses(chain) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(DcmikError, match="identifiable"):
        plan_poses(chain, PlanConfig(count=10, candidates=200))
