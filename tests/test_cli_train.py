"""``dcmik train`` end to end in a subprocess: success, bad input (one stderr line, exit 2, no
output file), Ctrl-C and --resume."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from cli_run import ROOT, dcmik_process, dcmik_spawn

from dcmik_cli.data.generate import GenDataConfig, generate_dataset
from dcmik_cli.geometry.arms import chain_arm, urdf_arm
from dcmik_cli.learning.checkpoint import load_checkpoint, save_checkpoint
from dcmik_cli.learning.model import ModelConfig, PoseModel

TINY = ["--blocks", "3", "--cells", "2", "--batch-size", "32"]


def dcmik(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return dcmik_process(*args, timeout=timeout)


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("cli_train")
    paths = {"data": d / "chain2.parquet", "model": d / "chain2.pt"}
    generate_dataset(chain_arm(2), GenDataConfig(samples=400, seed=0), paths["data"])
    # a non-dcmik Parquet file, a corrupt one
    paths["plain"] = d / "plain.parquet"
    pq.write_table(pa.table({"q": [1.0, 2.0]}), paths["plain"])
    paths["corrupt"] = d / "corrupt.parquet"
    paths["corrupt"].write_bytes(paths["data"].read_bytes()[:500])
    # models to start from: a good chain model, an LSTM, a one-value-per-step (URDF) model
    torch.manual_seed(0)
    for name, cfg, arm in (
        ("model", ModelConfig(blocks=3, cells=2), chain_arm(2)),
        ("lstm", ModelConfig(cell="lstm", blocks=3, cells=2), chain_arm(2)),
        (
            "urdf",
            ModelConfig(blocks=3, cells=2, step_width=1),
            urdf_arm(ROOT / "data/arms/crustcrawler4.urdf"),
        ),
    ):
        paths[name] = d / f"{name}.pt"
        save_checkpoint(paths[name], PoseModel(cfg), arm, {}, [])
    return paths


class _Evil:
    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_train_writes_a_loadable_model(files: dict[str, Path], tmp_path: Path) -> None:
    """One run covers the options: curriculum from a 2-joint model onto a 3-joint arm, the paper
    schedule with skipped stages, a seed; blocks and cells come from the model started from."""
    data3 = tmp_path / "chain3.parquet"
    generate_dataset(chain_arm(3), GenDataConfig(samples=300, seed=1), data3)
    out = tmp_path / "m3.pt"
    r = dcmik(
        "train",
        "--data",
        str(data3),
        "--out",
        str(out),
        "--epochs",
        "2",
        "--init-from",
        str(files["model"]),
        "--schedule",
        "paper",
        "--skip-stages",
        "2",
        "--batch-size",
        "32",
        "--seed",
        "3",
    )
    assert r.returncode == 0, r.stderr
    assert "val pose MSE" in r.stdout and "samples/s" in r.stdout
    ck = load_checkpoint(out)
    assert ck.arm == chain_arm(3) and ck.config == load_checkpoint(files["model"]).config
    assert len(ck.history) == 2 and ck.history[0]["lr"] == 1e-3  # two stages skipped
    assert ck.train_config["seed"] == 3 and ck.train_config["schedule"] == "paper"


def _bad_cases(files: dict[str, Path], tmp: Path) -> list[tuple[str, list[str]]]:
    evil = tmp / "evil.pt"
    marker = tmp / "marker"
    torch.save({"format": 1, "kind": "dcmik-model", "x": _Evil(str(marker))}, evil)
    data = str(files["data"])
    return [
        ("missing data", ["--data", str(tmp / "nope.parquet")]),
        ("corrupt data", ["--data", str(files["corrupt"])]),
        ("non-dcmik data", ["--data", str(files["plain"])]),
        ("init-from other step width", ["--data", data, "--init-from", str(files["urdf"])]),
        ("init-from other cell", ["--data", data, "--init-from", str(files["lstm"]), "--cell", "dcm"]),
        ("init-from untrusted pickle", ["--data", data, "--init-from", str(evil)]),
        ("epochs < 1", ["--data", data, "--epochs", "0"]),
        ("unknown cell", ["--data", data, "--cell", "gru"]),
    ]


@pytest.mark.parametrize("case", range(8))
def test_bad_input_one_line_exit_2_no_output(case: int, files: dict[str, Path], tmp_path: Path) -> None:
    name, args = _bad_cases(files, tmp_path)[case]
    out = tmp_path / "out" / "m.pt"
    r = dcmik("train", "--out", str(out), "--epochs", "1", *TINY, *args)
    assert r.returncode == 2, (name, r.stdout, r.stderr)
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), (name, r.stderr)
    assert "Traceback" not in r.stderr + r.stdout
    assert not out.exists(), name
    assert not (out.parent.exists() and list(out.parent.iterdir())), name  # no temporary file either
    assert not (tmp_path / "marker").exists(), "the pickle ran code"


def test_diverging_run_exits_2_without_output(files: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "m.pt"
    r = dcmik(
        "train",
        "--data",
        str(files["data"]),
        "--out",
        str(out),
        "--epochs",
        "2",
        *TINY,
        "--schedule",
        "paper",
        "--lr",
        "1e6",
    )
    assert r.returncode == 2 and "diverged" in r.stderr and "nothing was saved" in r.stderr, r.stderr
    assert not out.exists()


def test_ctrl_c_saves_last_epoch_and_resume_continues(files: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "m.pt"
    args = ["train", "--data", str(files["data"]), "--out", str(out), "--epochs", "400", *TINY]
    proc = dcmik_spawn(
        *args,
        # A job started in the background (nohup, `&`) inherits SIGINT ignored, and Python then keeps
        # ignoring it; give the child the default so Ctrl-C reaches it as on a terminal.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        deadline = time.monotonic() + 90
        while not out.exists() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
        assert out.exists(), "no epoch finished in time"
        proc.send_signal(signal.SIGINT)
        _, stderr = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 130, stderr
    assert "interrupted: saved epoch" in stderr and "--resume" in stderr and "Traceback" not in stderr
    done = len(load_checkpoint(out).history)
    assert 1 <= done < 400
    r = dcmik("train", "--data", str(files["data"]), "--out", str(out), "--resume", "--epochs", str(done + 1))
    assert r.returncode == 0, r.stderr
    assert f"resuming {out}" in r.stdout.replace("\n", "")
    hist = load_checkpoint(out).history
    assert [h["epoch"] for h in hist] == list(range(1, done + 2))
