"""What machine and build a bench run ran on (the report's header and ``bench.json``'s ``machine``):
the CPU, the cores this process may use, the load at the start, the versions, and whether the model's
compiled step kernels ran."""

from __future__ import annotations

import datetime as dt
import os
import platform
from pathlib import Path
from typing import Any

import torch


def fastcell_state() -> str:
    """Whether the model's compiled step kernels ran in this process (dcmik_cli/kernels/fastcell.py): every
    learned row and the training rows depend on it."""
    from dcmik_cli.kernels import fastcell

    if fastcell.ops() is not None:
        return "compiled (dcmik_cli/kernels/fastcell.cpp)"
    return f"pure-torch steps ({fastcell.build_error() or 'DCMIK_FASTCELL=0'})"


def machine_info(threads: int) -> dict[str, Any]:
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:
        cores = os.cpu_count() or 0

    def version(mod: str) -> str:
        try:
            from importlib.metadata import version as v

            return v(mod)
        except Exception:
            return "absent"

    return {
        "cpu": cpu,
        "cores": cores,
        "torch_threads": threads,
        "load_average_at_start": [round(x, 2) for x in os.getloadavg()],
        "python": platform.python_version(),
        "torch": torch.__version__,
        "pytorch_kinematics": version("pytorch_kinematics"),
        "pybullet": version("pybullet"),
        "dcmik": version("dcmik"),
        "fastcell": fastcell_state(),
        "platform": platform.platform(),
        "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
    }
