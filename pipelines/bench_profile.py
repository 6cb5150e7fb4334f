"""Profiles for the bench (pipelines/bench.py): where a learned solver's and a training step's time goes.

:func:`profile_solver`: cProfile of a short solve, the functions with the most own time and the
cumulative share of the solver's stages (:data:`pipelines.bench_report.STAGES`);
:func:`profile_training`: torch.profiler of DCM and torch.nn.LSTM training steps.
"""

from __future__ import annotations

import cProfile
import io
import pstats
from pathlib import Path
from typing import Any

import torch

from dcmik_cli.geometry.arms import Arm
from dcmik_cli.learning.model import ModelConfig, PoseModel
from dcmik_cli.solving.solvers import SolveConfig, solve
from pipelines.bench_ik import dcmik_label
from pipelines.bench_report import STAGES as PROFILED_STAGES
from pipelines.bench_train import TorchLSTM

# PROFILED_STAGES (bench_report.STAGES): "file.py:function" (in dcmik_cli) -> what it is, for the cumulative
# breakdown of a solve; one table, shared with the report.


def profile_solver(
    arm: Arm, targets: torch.Tensor, config: SolveConfig, model: Any, iterations: int = 10, top: int = 8
) -> dict[str, Any]:
    """cProfile of a short solve (``iterations``, every target): the functions with the most own time,
    and the cumulative share of the solver's stages (:data:`PROFILED_STAGES`)."""
    short = SolveConfig(**{**config.to_json(), "lock": tuple(config.lock), "iterations": iterations})
    pr = cProfile.Profile()
    pr.enable()
    res = solve(arm, targets, short, model=model)
    pr.disable()
    stats = pstats.Stats(pr, stream=io.StringIO()).stats  # type: ignore[attr-defined]
    total = max(res.seconds, 1e-12)
    items = sorted(stats.items(), key=lambda kv: kv[1][2], reverse=True)[:top]
    rows = [
        {
            "function": f"{Path(f).name}:{line}({name})" if f != "~" else name,
            "calls": v[1],
            "own_s": round(v[2], 4),
            "share": round(v[2] / total, 3),
        }
        for (f, line, name), v in items
    ]
    stages = {}
    for (f, _, name), v in stats.items():
        key = f"{Path(f).name}:{name}"  # several modules have a `jacobian`: the file tells them apart
        if key in PROFILED_STAGES and "dcmik_cli" in f:
            stages[key] = {"calls": v[1], "cum_s": round(v[3], 4), "share": round(v[3] / total, 3)}
    return {
        "solver": dcmik_label(config.method),
        "what": f"`{config.method}` solve of {targets.shape[0]} targets, {iterations} iterations, "
        f"{short.restarts} restarts",
        "seconds": round(res.seconds, 3),
        "top": rows,
        "stages": stages,
    }


def profile_training(joints: int, batch: int, threads: int, top: int = 8) -> dict[str, Any]:
    """torch.profiler of forward + backward steps of the DCM model and of torch.nn.LSTM."""
    from torch.profiler import ProfilerActivity, profile

    torch.manual_seed(0)
    u = torch.randn(batch, joints, 3)
    target = torch.randn(batch, 9)
    out: dict[str, Any] = {"joints": joints, "batch": batch}
    for name, model in (("dcm", PoseModel(ModelConfig(cell="dcm"))), ("torch-lstm", TorchLSTM(3, 72))):
        model.train()

        def step(model: Any = model) -> None:
            model.zero_grad(set_to_none=True)
            torch.nn.functional.mse_loss(model.core(u), target).backward()

        for _ in range(3):
            step()
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(5):
                step()
        events = prof.key_averages()
        total = sum(e.self_cpu_time_total for e in events)
        ranked = sorted(events, key=lambda e: e.self_cpu_time_total, reverse=True)[:top]
        out[name] = {
            "ops_per_step": int(sum(e.count for e in events) / 5),
            "cpu_ms_per_step": round(total / 5 / 1e3, 2),
            "top": [
                {
                    "op": e.key,
                    "calls_per_step": e.count // 5,
                    "share": round(e.self_cpu_time_total / max(total, 1), 3),
                }
                for e in ranked
            ],
        }
    return out
