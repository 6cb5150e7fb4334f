"""Training samples/s of ``dcmik train`` in 1 and N processes (torchrun, gloo on CPU), same global batch.

:func:`measure` returns one row per process count for ``bench.json``'s ``training`` list::

    {"model": "dcm", "joints": 20, "processes": n, "samples_per_s": ..., "batch": 128,
     "per_process_batch": 128 // n, "threads": 1, "device": "cpu", "train_rows": ..., "runs": [...]}

What is timed: the real command, ``python -m dcmik_cli train`` for 1 process (no torchrun: today's
path) and ``python -m torch.distributed.run --standalone --nproc-per-node n -m dcmik_cli train`` for
n, on a seeded chain dataset, the paper's network (DCM 24×3), one torch thread per process and the
same global batch (``batch`` rows per optimizer step, ``batch / n`` per process), so every process
count trains the same schedule. ``samples_per_s`` is the training pass of each epoch as the
checkpoint's history records it (rows / seconds of the epoch's forward, backward and optimizer
steps, gradient all-reduce included; start-up, validation and checkpoint writes excluded), the first
epoch dropped as warm-up, averaged over the rest; with ``repeats`` > 1 the process counts alternate
(1, N, 1, N, …) and the best repeat is kept, which is what a loaded, shared machine distorts least.

Each run also records what the machine's CPUs did meanwhile (``/proc/stat``, Linux): ``busy_cores``,
the CPU time all processes got per second of the run, and ``steal``, the share of CPU time the
hypervisor gave to other guests. On a virtual machine whose host is oversubscribed two busy vCPUs can
get the work of one core between them: the samples/s of N processes then measure the host, not
DDP, and the report says so.

    python pipelines/bench_ddp.py --processes 1,2 --joints 20 --seconds 20
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

ROOT = Path(__file__).resolve().parents[1]
EPOCHS = 3  # the first is warm-up


def _command(processes: int, data: Path, out: Path, epochs: int, batch: int, threads: int) -> list[str]:
    train = [
        *("train", "--data", str(data), "--out", str(out), "--epochs", str(epochs)),
        *("--batch-size", str(batch // processes), "--threads", str(threads), "--seed", "0"),
    ]
    if processes == 1:
        return [sys.executable, "-m", "dcmik_cli", *train]
    return [
        sys.executable,
        *("-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(processes)),
        *("-m", "dcmik_cli", *train),
    ]


def probe_rate(joints: int, batch: int, threads: int, steps: int = 4) -> float:
    """Training samples/s of one process, from a few steps here: sizes the dataset to ``seconds``."""
    from dcmik_cli.learning.model import ModelConfig, PoseModel

    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        torch.manual_seed(0)
        model = PoseModel(ModelConfig(step_width=3)).train()
        u, y = torch.randn(batch, joints, 3), torch.randn(batch, 9)

        def step() -> None:
            model.zero_grad(set_to_none=True)
            torch.nn.functional.mse_loss(model.core(u), y).backward()

        step()  # warm-up
        began = time.perf_counter()
        for _ in range(steps):
            step()
        return steps * batch / (time.perf_counter() - began)
    finally:
        torch.set_num_threads(previous)


def cpu_ticks() -> dict[str, int] | None:
    """The machine's CPU time so far in clock ticks, all CPUs together (``/proc/stat``'s ``cpu`` line:
    ``busy`` = user + nice + system + irq + softirq, ``idle`` = idle + iowait, ``steal``), or ``None``
    where there is no ``/proc/stat``."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()
    except (OSError, IndexError):
        return None
    if fields[0] != "cpu" or len(fields) < 9:
        return None
    user, nice, system, idle, iowait, irq, softirq, steal = (int(x) for x in fields[1:9])
    return {"busy": user + nice + system + irq + softirq, "idle": idle + iowait, "steal": steal}


def cpu_share(before: dict[str, int] | None, after: dict[str, int] | None, wall: float) -> dict[str, float | None]:
    """``busy_cores`` (CPU time all processes got per second of ``wall``) and ``steal`` (the share of
    all CPU time the hypervisor took for other guests) between two :func:`cpu_ticks` readings."""
    if before is None or after is None or wall <= 0:
        return {"busy_cores": None, "steal": None}
    d = {k: after[k] - before[k] for k in before}
    total = sum(d.values())
    hz = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    return {
        "busy_cores": round(d["busy"] / hz / wall, 2),
        "steal": round(d["steal"] / total, 3) if total > 0 else None,
    }


def _one_run(processes: int, data: Path, folder: Path, epochs: int, batch: int, threads: int) -> dict[str, Any]:
    out = folder / f"model-{processes}.pt"
    out.unlink(missing_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    ticks = cpu_ticks()
    began = time.perf_counter()
    r = subprocess.run(
        _command(processes, data, out, epochs, batch, threads),
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
    )
    wall = time.perf_counter() - began
    cpu = cpu_share(ticks, cpu_ticks(), wall)
    if r.returncode != 0:
        raise RuntimeError(f"dcmik train with {processes} process(es) failed:\n{r.stderr[-8000:]}")
    ck = torch.load(out, weights_only=True)
    rates = [h["samples_per_s"] for h in ck["history"]]
    timed = rates[1:] if len(rates) > 1 else rates
    return {
        "samples_per_s": sum(timed) / len(timed),
        "epoch_samples_per_s": [round(x, 1) for x in rates],
        "wall_s": round(wall, 2),
        "train_rows": int(ck["train_config"]["train_rows"]),
        **cpu,
    }


def measure_fresh(processes: list[int], **kw: Any) -> list[dict[str, Any]]:
    """:func:`measure` in a fresh Python process: a parent that has run other torch work (the bench)
    keeps threads that take CPU from the training runs (measured: 2 processes 1.0x one process inside
    the bench, 1.7x from a fresh process on the same idle machine)."""
    flags = [f"--processes={','.join(map(str, processes))}"]
    for key, value in kw.items():
        if key == "per_process":
            flags += ["--per-process"] if value else []
        else:
            flags.append(f"--{key}={value}")
    cmd = [sys.executable, "-m", "pipelines.bench_ddp", *flags]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    retried = None
    if r.returncode != 0:
        # once (of many runs) a rank died with SIGABRT and left no message; the run is tried once more,
        # and the rows say so, with what the failure printed last
        print(f"pipelines.bench_ddp failed, trying once more:\n{r.stderr[-8000:]}", file=sys.stderr, flush=True)
        lines = [x.strip() for x in r.stderr.splitlines() if "exitcode" in x or "Signal" in x]
        retried = lines[-1] if lines else f"exit status {r.returncode}"
        r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
        if r.returncode != 0:
            raise RuntimeError(f"pipelines.bench_ddp failed twice:\n{r.stderr[-8000:]}")
    rows = [json.loads(line) for line in r.stdout.splitlines() if line.startswith("{")]
    return [{**row, "retried_after": retried} if retried else row for row in rows]


def measure(
    processes: list[int],
    joints: int = 20,
    seconds: float = 20.0,
    batch: int = 128,
    threads: int = 1,
    repeats: int = 1,
    per_process: bool = False,
) -> list[dict[str, Any]]:
    """Rows ``{"model": "dcm", "joints", "processes", "samples_per_s", ...}``, one per process count.

    ``seconds``: about how long the timed epochs of one process take; with the rate of
    :func:`probe_rate` it sizes the dataset (``seconds × rate / (EPOCHS - 1)`` training rows, at
    least 16 global batches). Each run also spends torchrun's and torch's start-up (seconds) and one
    warm-up epoch. ``batch`` is the global batch: it must split evenly over every process count; with
    ``per_process`` it is each process's batch instead (the global batch grows with the processes, as DDP
    scales: ``--batch-size`` is per process).
    """
    from dcmik_cli.data.generate import GenDataConfig, generate_dataset
    from dcmik_cli.geometry.arms import chain_arm

    for n in processes:
        if n < 1 or (batch % n and not per_process):
            raise ValueError(f"the global batch {batch} does not split over {n} process(es)")
    rate = probe_rate(joints, batch, threads)
    train_rows = max(16 * batch, round(seconds * rate / (EPOCHS - 1)))
    rows = round(train_rows / 0.9)  # dcmik train holds out 10 % for validation
    runs: dict[int, list[dict[str, Any]]] = {n: [] for n in processes}
    with tempfile.TemporaryDirectory(prefix="bench-ddp-") as tmp:
        folder = Path(tmp)
        data = folder / f"chain{joints}.parquet"
        generate_dataset(chain_arm(joints), GenDataConfig(samples=rows, seed=0), data)
        for _ in range(repeats):
            for n in processes:
                runs[n].append(_one_run(n, data, folder, EPOCHS, batch * n if per_process else batch, threads))
    return [
        {
            "model": "dcm",
            "joints": joints,
            "processes": n,
            "samples_per_s": round(max(r["samples_per_s"] for r in runs[n]), 1),
            # the CPU share of the best run (the one whose samples/s is reported)
            **{k: max(runs[n], key=lambda r: r["samples_per_s"])[k] for k in ("busy_cores", "steal")},
            "batch": batch * n if per_process else batch,
            "per_process_batch": batch if per_process else batch // n,
            "batch_mode": "per process" if per_process else "global",
            "threads": threads,
            "device": "cpu",
            "train_rows": runs[n][0]["train_rows"],
            "runs": runs[n],
        }
        for n in processes
    ]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--processes", default="1,2", help="comma list of process counts")
    ap.add_argument("--joints", type=int, default=20)
    ap.add_argument("--seconds", type=float, default=20.0, help="about how long each run trains")
    ap.add_argument("--batch", type=int, default=128, help="global batch (split over the processes)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads per process")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--per-process", action="store_true", help="--batch is each process's batch, not the global one")
    args = ap.parse_args(argv)
    rows = measure(
        [int(x) for x in args.processes.split(",")],
        joints=args.joints,
        seconds=args.seconds,
        batch=args.batch,
        threads=args.threads,
        repeats=args.repeats,
        per_process=args.per_process,
    )
    for row in rows:
        print(json.dumps(row), flush=True)
    base = next((r["samples_per_s"] for r in rows if r["processes"] == 1), None)
    if base:
        for row in rows:
            print(f"{row['processes']} process(es): {row['samples_per_s'] / base:.2f}x one process", file=sys.stderr)


if __name__ == "__main__":
    main()
