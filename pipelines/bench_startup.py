"""Start-up for `make bench` ( item 4): what a user waits for before ``dcmik`` answers, in fresh
processes. The commands: ``dcmik --version``, the README's one-target exact solve of PyBullet's Panda
into JSON (no model, no plant: it imports no torch) and, given the bench's Panda model, the one-target lm
solve of that model exported as ``.safetensors`` (read without torch, solved in the plain library) beside the
same solve of the ``.pt`` (torch: the reference, not judged by the goal). Each runs ``runs`` times, one after
the other, each in a new interpreter; a row is the median wall time (``time.perf_counter`` around the
process) and the median CPU time of the process (user + system, from the children's resource usage).
"""

from __future__ import annotations

import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pipelines.bench_settings import PANDA_EE, PANDA_URDF

STARTUP_RUNS = 5
STARTUP_GOAL_S = 1.0  # the judged commands start in at most a second of wall time on an idle machine
POSE = ("--pose", "0.4,0.1,0.5,1,0,0,0")
ONE_TARGET = ("--method", "exact", *POSE)
ONE_LM = ("--method", "lm", *POSE)


def startup_commands(out: Path, model: Path | None = None) -> list[tuple[str, list[str], bool]]:
    """``(label, dcmik arguments, judged by the goal)`` of the timed commands; the solves write ``out``.
    ``model``: the Panda's checkpoint and its export beside it (``.safetensors``, made by the caller)."""
    solve = ["solve", "--urdf", PANDA_URDF, "--ee-link", PANDA_EE, *ONE_TARGET, "--out", str(out)]
    label = f"dcmik solve --urdf {PANDA_URDF} --ee-link {PANDA_EE} {' '.join(ONE_TARGET)} --out one.json"
    rows = [("dcmik --version", ["--version"], True), (label, solve, True)]
    if model is not None:
        for path, judged in ((model.with_suffix(".safetensors"), True), (model, False)):
            lm = ["solve", "--model", str(path), *ONE_LM, "--out", str(out)]
            rows.append((f"dcmik solve --model {path.name} {' '.join(ONE_LM)} --out one.json", lm, judged))
    return rows


def _dcmik() -> list[str]:
    """The console script beside this interpreter (what a user runs), else ``python -m dcmik_cli``."""
    script = Path(sys.executable).with_name("dcmik")
    return [str(script)] if script.exists() else [sys.executable, "-m", "dcmik_cli"]


def time_process(argv: Sequence[str], env: dict[str, str] | None = None) -> tuple[float, float]:
    """``(wall seconds, CPU seconds)`` of one run of ``argv``; raises where it fails."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    run = subprocess.run(list(argv), capture_output=True, text=True, env=env, timeout=600)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if run.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} failed ({run.returncode}): {run.stderr.strip()[-300:]}")
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def startup_rows(runs: int = STARTUP_RUNS, log: Any = None, model: Path | None = None) -> list[dict[str, Any]]:
    """Rows ``{command, wall_s, cpu_s, runs, judged}``: each command's medians over ``runs`` fresh processes
    (one untimed run first: the compiled library is built or found, files are in the page cache); ``model``:
    the Panda's checkpoint, exported here (``dcmik export``, untimed) for the lm rows."""
    env = {**os.environ, "COLUMNS": "120"}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        copy = None
        if model is not None and Path(model).is_file():
            copy = Path(tmp) / "panda-model.pt"
            copy.write_bytes(Path(model).read_bytes())
            time_process([*_dcmik(), "export", "--model", str(copy), "--out", str(copy.with_suffix(".safetensors"))])
        for label, args, judged in startup_commands(Path(tmp) / "one.json", copy):
            argv = [*_dcmik(), *args]
            time_process(argv, env)  # warm-up
            times = [time_process(argv, env) for _ in range(runs)]
            row = {
                "command": label,
                "wall_s": statistics.median(w for w, _ in times),
                "cpu_s": statistics.median(c for _, c in times),
                "runs": runs,
                "judged": judged,
            }
            if log is not None:
                log(f"start-up: {label}: {row['wall_s']:.3f} s wall, {row['cpu_s']:.3f} s CPU")
            rows.append(row)
    return rows
