"""Work is bounded by what is needed, not by what is asked (issue 13): a huge iteration budget on a
target that converges costs nothing, and sizes that cannot fit are refused before anything is built."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
from cli_run import dcmik_process

from dcmik_cli.geometry.arms import chain_arm
from dcmik_cli.solving.solvers import SolveConfig, solve


def dcmik(*args: str) -> subprocess.CompletedProcess[str]:
    return dcmik_process(*args)


def test_a_billion_iterations_on_converging_targets_finish_at_once() -> None:
    arm = chain_arm(2)
    _, targets = arm.random_targets(4, np.random.default_rng(1))
    r = solve(arm, targets, SolveConfig(method="exact", iterations=1_000_000_000, restarts=2))
    assert r.converged.all()
    # the work done is what convergence needed (counted, not timed): a few steps and poses per row
    assert int(r.iterations.max()) < 100
    assert int(r.plant_queries.max()) < 3 * 100
    # the curve holds what ran, not a billion entries (it is padded only up to PAD_LIMIT)
    assert len(r.mse_curve) == int(r.iterations.max()) + 1 < 1000


def test_a_billion_iterations_through_the_cli(tmp_path: Path) -> None:
    out = tmp_path / "sol.parquet"
    r = dcmik(
        "solve", "--chain", "2", "--method", "exact", "--random", "3", "--iterations", "1000000000", "--out", str(out)
    )
    assert r.returncode == 0, r.stderr
    assert out.is_file()


def test_sizes_that_cannot_fit_are_refused_before_work(tmp_path: Path) -> None:
    out = tmp_path / "sol.parquet"
    for args, words in (
        (["--chain", "2", "--method", "exact", "--random", "2000000000"], "needs about"),
        (["--chain", "1000000000", "--method", "exact", "--random", "2"], "--chain is 1,000,000,000 joints"),
        (["--chain", "2", "--method", "exact", "--random", "4", "--restarts", "1000000000"], "needs about"),
    ):
        r = dcmik("solve", *args, "--out", str(out))
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and words in lines[0], r.stderr
        assert "Traceback" not in r.stderr and not out.exists()
