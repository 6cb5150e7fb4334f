"""Training and the collective helpers under ``torchrun`` with 2 gloo processes (issue 14).

Each test starts ``python -m torch.distributed.run --standalone --nproc-per-node 2`` in a subprocess,
either on ``-m dcmik_cli`` itself or on this file as a worker script (``__main__`` below), which
checks the helpers of :mod:`dcmik_cli.learning.distributed` against one-process references, or makes one rank
misbehave (die, or see a NaN) before it runs the real ``dcmik train`` entry point. References: the
same training in one process (this pytest process), numpy.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from cli_run import ROOT, dcmik_process

HERE = Path(__file__).resolve()
# DCMIK_DIST_TIMEOUT bounds every collective: a hang would end after it, the dead-rank test must end sooner.
TIMEOUT_S = 60
ENV = {
    **os.environ,
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "COLUMNS": "200",
    "DCMIK_DIST_TIMEOUT": str(TIMEOUT_S),
}
TINY = ["--blocks", "4", "--cells", "2"]


def torchrun(*args: str, timeout: float = 150) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", *args],
        capture_output=True,
        text=True,
        env=ENV,
        cwd=ROOT,
        timeout=timeout,
    )


def error_lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("error:")]


def max_weight_diff(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> float:
    assert a.keys() == b.keys()
    return max(float((a[k].double() - b[k].double()).abs().max()) for k in a)


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from dcmik_cli.data.generate import GenDataConfig, generate_dataset
    from dcmik_cli.geometry.arms import chain_arm

    path = tmp_path_factory.mktemp("dist") / "chain2.parquet"
    generate_dataset(chain_arm(2), GenDataConfig(samples=1000, seed=0), path)
    return path


@pytest.mark.slow
def test_two_processes_train_the_weights_of_one_with_the_same_global_batch(data: Path, tmp_path: Path) -> None:
    from dcmik_cli.learning.checkpoint import load_checkpoint
    from dcmik_cli.learning.training import TrainConfig, train_model

    two = tmp_path / "two.pt"
    r = torchrun(
        *("-m", "dcmik_cli", "train", "--data", str(data), "--out", str(two)),
        *("--epochs", "2", "--batch-size", "32", "--seed", "3", *TINY),
    )
    assert r.returncode == 0, r.stderr
    # rank 0 alone prints the progress bar and the summary, and says the global batch
    assert r.stdout.count("train chain2 dcm") == 1 and r.stdout.count(f"model {two}") == 1, r.stdout
    assert "32 per process × 2 = 64 global" in r.stdout
    ck = load_checkpoint(two)
    assert ck.train_config["processes"] == 2 and ck.train_config["global_batch"] == 64
    assert ck.train_config["batch_size"] == 32

    cfg = TrainConfig(epochs=2, batch_size=64, seed=3, blocks=4, cells=2)
    one = train_model(data, tmp_path / "one.pt", cfg)
    assert "processes" not in load_checkpoint(tmp_path / "one.pt").train_config  # one process: as before
    assert max_weight_diff(ck.model.state_dict(), one.model.state_dict()) <= 1e-6
    for a, b in zip(ck.history, one.history, strict=True):
        assert math.isclose(a["val_mse"], b["val_mse"], rel_tol=1e-5), (a, b)
        assert math.isclose(a["train_loss"], b["train_loss"], rel_tol=1e-5), (a, b)
    # the comparison can fail: one process with the per-process batch trains other weights
    other = train_model(data, tmp_path / "other.pt", TrainConfig(epochs=2, batch_size=32, seed=3, blocks=4, cells=2))
    assert max_weight_diff(ck.model.state_dict(), other.model.state_dict()) > 1e-3


@pytest.mark.slow
def test_two_process_solve_equals_one_process(tiny_chain_model: Path, tmp_path: Path) -> None:
    """Targets split over 2 processes, gathered by rank 0 into one file: the one-process answer."""
    from dcmik_cli.solving.solutions import read_solutions

    args = ["--model", str(tiny_chain_model), "--random", "9", "--seed", "4", "--restarts", "2"]
    for method, iterations in (("exact", "40"), ("lm", "15")):
        one, two = tmp_path / f"one-{method}.parquet", tmp_path / f"two-{method}.parquet"
        r1 = dcmik_process(
            "solve", *args, "--method", method, "--iterations", iterations, "--out", str(one), env=ENV, timeout=150
        )
        assert r1.returncode == 0, r1.stderr
        r2 = torchrun(
            "-m", "dcmik_cli", "solve", *args, "--method", method, "--iterations", iterations, "--out", str(two)
        )
        assert r2.returncode == 0, r2.stderr
        assert r2.stdout.count(f"solutions {two}") == 1  # rank 0 alone writes and prints
        a, b = read_solutions(one), read_solutions(two)
        assert b.meta["processes"] == 2 and a.meta["processes"] == 1
        # exact: bit for bit (per-row float64 maths); lm steps through a float32 model whose matmuls may
        # round differently in a batch of 4 or 5 rows than of 9: equal to that rounding
        assert np.array_equal(a.converged, b.converged) and np.array_equal(a.iterations, b.iterations)
        for name in ("q", "pose", "pos_err", "rot_err"):
            x, y = getattr(a, name), getattr(b, name)
            if method == "exact":
                np.testing.assert_array_equal(x, y, err_msg=f"{method} {name}")
            else:
                np.testing.assert_allclose(x, y, rtol=0, atol=1e-5, err_msg=f"{method} {name}")


@pytest.mark.slow
def test_two_process_eval_equals_one_process(tiny_chain_model: Path, tmp_path: Path) -> None:
    """dcmik eval under torchrun: the targets split over 2 processes, one report by rank 0."""
    args = [
        "--model",
        str(tiny_chain_model),
        "--targets",
        "6",
        "--iterations",
        "12",
        "--no-conditions",
        "--methods",
        "gradient,lm,exact",
    ]
    one, two = tmp_path / "one", tmp_path / "two"
    r1 = dcmik_process("eval", *args, "--out", str(one), env=ENV, timeout=150)
    assert r1.returncode == 0, r1.stderr
    r2 = torchrun("-m", "dcmik_cli", "eval", *args, "--out", str(two))
    assert r2.returncode == 0, r2.stderr
    assert r2.stdout.count("report:") == 1
    a = json.loads((one / "metrics.json").read_text())["methods"]
    b = json.loads((two / "metrics.json").read_text())["methods"]
    # exact: bit for bit; the learned methods run a float32 model whose matmuls may round differently in
    # a batch of 3 than of 6, so equal to float32 rounding
    for name in a:
        assert a[name]["success"] == b[name]["success"], name
        tol = 0.0 if name == "exact" else 1e-4
        for key in ("pos_err_median", "pos_err_p95", "rot_err_median", "iterations_median"):
            np.testing.assert_allclose(a[name][key], b[name][key], rtol=tol, err_msg=f"{name} {key}")
        np.testing.assert_allclose(a[name]["mse"], b[name]["mse"], rtol=max(tol, 1e-12))
        # the typical target's curve is every target's, not rank 0's (issue 24: trace_mse was not gathered)
        assert len(a[name]["mse_median"]) == len(b[name]["mse_median"]) == 13, name
        np.testing.assert_allclose(a[name]["mse_median"], b[name]["mse_median"], rtol=max(tol, 1e-12), err_msg=name)


@pytest.mark.slow
def test_helpers_and_a_rank_that_dies(data: Path, tmp_path: Path) -> None:
    """shard / gather_rows / all_reduce_mean / barrier against numpy; then rank 1 dies in epoch 2 of a
    training: rank 0 notices and ends with one error line, and epoch 1's checkpoint stays."""
    out = tmp_path / "m.pt"
    r = torchrun(str(HERE), "helpers-then-die", str(tmp_path), str(data), str(out))
    results = json.loads((tmp_path / "helpers.json").read_text())
    for n in (0, 1, 5, 7):
        parts = [results["shard"][str(n)][r] for r in range(2)]
        assert parts[0][0] == 0 and parts[0][1] == parts[1][0] and parts[1][1] == n, (n, parts)
        assert abs((parts[0][1] - parts[0][0]) - (parts[1][1] - parts[1][0])) <= 1
    assert results["gather_equal"] is True and results["gather_rank1"] is None
    assert math.isclose(results["mean"], (1 * 1 + 2 * 2) / 3)
    assert results["nan_mean"] == "nan" and results["zero_weight_nan"] == "nan"

    assert r.returncode != 0
    lines = error_lines(r.stderr)
    assert len(lines) == 1, r.stderr
    assert "lost contact with another process" in lines[0] or "stopped by torchrun" in lines[0], lines
    # ended by noticing the death, not by a collective timing out (that message says "no answer within
    # N s"): what the process saw, not a clock, which a loaded host stretches
    assert (tmp_path / "died").exists() and "no answer within" not in lines[0], lines
    from dcmik_cli.learning.checkpoint import load_checkpoint

    assert [h["epoch"] for h in load_checkpoint(out).history] == [1]


@pytest.mark.slow
def test_resume_under_two_processes_and_a_nan_on_one_rank_stops_both(data: Path, tmp_path: Path) -> None:
    """A one-process run (batch 64) cut after epoch 1 is resumed by 2 processes (per-process batch 32,
    the same global batch); rank 1 alone sees a NaN loss in epoch 3. Both ranks stop with the
    diverged error (printed once), epoch 2's checkpoint equals the one-process epoch 2."""
    from dcmik_cli.learning.checkpoint import load_checkpoint
    from dcmik_cli.learning.training import TrainConfig, TrainingInterrupted, train_model

    cfg = TrainConfig(epochs=3, batch_size=64, seed=1, blocks=4, cells=2)

    def stop_after(k: int):
        def on_epoch(rec: dict) -> None:
            if rec["epoch"] == k:
                raise KeyboardInterrupt

        return on_epoch

    cut, ref = tmp_path / "cut.pt", tmp_path / "ref.pt"
    for path, k in ((cut, 1), (ref, 2)):
        with pytest.raises(TrainingInterrupted):
            train_model(data, path, cfg, on_epoch=stop_after(k))

    r = torchrun(str(HERE), "nan-on-rank-1", str(data), str(cut))
    assert r.returncode != 0
    lines = error_lines(r.stderr)
    assert len(lines) == 1, r.stderr
    assert "diverged in epoch 3" in lines[0] and "kept the last good checkpoint (epoch 2)" in lines[0], lines
    got, want = load_checkpoint(cut), load_checkpoint(ref)
    assert [h["epoch"] for h in got.history] == [1, 2]
    assert got.train_config["processes"] == 2 and got.train_config["global_batch"] == 64
    assert got.train_config["batch_size"] == 32
    assert max_weight_diff(got.model.state_dict(), want.model.state_dict()) <= 1e-6
    assert math.isclose(got.history[1]["val_mse"], want.history[1]["val_mse"], rel_tol=1e-5)


# --- worker side: run by torchrun as a script -------------------------------------------------------


def _helpers(folder: Path) -> None:
    from dcmik_cli.learning import distributed

    distributed.init_from_env("cpu")
    rank = distributed.rank()
    assert distributed.world_size() == 2 and distributed.is_main() == (rank == 0)
    results: dict = {"shard": {}}
    for n in (0, 1, 5, 7):
        part = distributed.shard(n)
        ends = torch.tensor([part.start, part.stop])
        both = [torch.zeros(2, dtype=ends.dtype) for _ in range(2)]
        torch.distributed.all_gather(both, ends)
        results["shard"][str(n)] = [b.tolist() for b in both]
    # gather: 7 rows of several dtypes, split by shard(), back in order on rank 0
    full = {
        "q": np.arange(21, dtype=np.float64).reshape(7, 3) / 7,
        "converged": np.arange(7) % 3 == 0,
        "iterations": np.arange(7, dtype=np.int64) * 10,
    }
    part = distributed.shard(7)
    gathered = distributed.gather_rows({k: v[part] for k, v in full.items()})
    flags = torch.tensor([float(gathered is None)])
    torch.distributed.all_reduce(flags)  # rank 1's None, seen by rank 0
    if rank == 0:
        assert gathered is not None
        results["gather_equal"] = all(
            gathered[k].dtype == v.dtype and np.array_equal(gathered[k], v) for k, v in full.items()
        )
        results["gather_rank1"] = None if flags.item() == 1.0 else "not None"
    results["mean"] = distributed.all_reduce_mean(float(rank + 1), float(rank + 1))
    results["nan_mean"] = str(distributed.all_reduce_mean(float("nan") if rank == 1 else 1.0, 1.0))
    results["zero_weight_nan"] = str(distributed.all_reduce_mean(float("nan") if rank == 1 else 1.0, float(rank == 0)))
    distributed.barrier()
    if rank == 0:
        (folder / "helpers.json").write_text(json.dumps(results))


def _die_in_epoch_2(folder: Path) -> None:
    from dcmik_cli.learning import distributed, training

    real = training._train_epoch

    def dying(run, epoch, on_batch):  # type: ignore[no-untyped-def]
        if epoch == 1 and distributed.rank() == 1:
            (folder / "died").write_text(repr(time.time()))
            os._exit(3)
        return real(run, epoch, on_batch)

    training._train_epoch = dying


def _nan_on_rank_1_in_epoch_3() -> None:
    from dcmik_cli.learning import distributed, training

    real = training._train_epoch

    def poisoned(run, epoch, on_batch):  # type: ignore[no-untyped-def]
        loss, lr, seconds = real(run, epoch, on_batch)
        if epoch == 2 and distributed.rank() == 1:
            return float("nan"), lr, seconds
        return loss, lr, seconds

    training._train_epoch = poisoned


def _worker(argv: list[str]) -> None:
    from dcmik_cli.cli.app import main

    torch.set_num_threads(1)
    mode = argv[0]
    if mode == "helpers-then-die":
        folder, data, out = Path(argv[1]), argv[2], argv[3]
        _helpers(folder)
        _die_in_epoch_2(folder)
        main(["train", "--data", data, "--out", out, "--epochs", "3", "--batch-size", "32", *TINY])
    elif mode == "nan-on-rank-1":
        data, out = argv[1], argv[2]
        _nan_on_rank_1_in_epoch_3()
        main(["train", "--data", data, "--out", out, "--resume"])
    else:
        raise SystemExit(f"unknown worker mode {mode!r}")


if __name__ == "__main__":
    _worker(sys.argv[1:])
