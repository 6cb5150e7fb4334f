"""`make bench`: dcmik's IK solvers against pytorch_kinematics and PyBullet, training throughput of the
DCM cell against LSTMs, and how both scale with the number of joints. One run, one machine: writes
``bench.json`` and ``README.md`` into ``--out``.

    python -m pipelines.bench --panda-model out/bench/panda-model.pt --chain-model out/bench/chain40-model.pt

Sections (every figure of the report is measured by this one process, after a warm-up):

1. Panda (PyBullet's ``franka_panda/panda.urdf``, end effector ``panda_hand``, 7 dof): the same
   ``--targets`` reachable targets (poses of seeded uniform joint vectors) for dcmik ``exact``, ``lm``
   and ``gradient``, pytorch_kinematics' ``PseudoInverseIK`` and PyBullet's IK; success judged by one
   check (:func:`bench_ik.evaluate`); seconds are the median of ``--runs`` timed solves.
   A tight-tolerance row for ``exact`` and ``lm`` (1e-5 m and 1e-4 rad, the precision TRAC-IK is
   judged at), solved *and* judged at that tolerance; and ``lm`` with its Jacobian refreshed every
   1, 3 or 5 accepted steps (Broyden updates between) on the first 200 targets.
2. The 40-joint universal chain (120 dof): dcmik's solvers (the learned ones with the curriculum
   model of ``--chain-model``, within 50 iterations) and pytorch_kinematics through a URDF of the chain
   whose kinematics are verified against dcmik's first.
3. Training throughput (forward + backward, samples/s) of the DCM, peephole-LSTM and torch.nn.LSTM
   cells on the 20-joint chain, same width and batch (``bench_train.py``), and ``dcmik train`` in 1 and
   2 processes (torchrun, ``bench_ddp.py``; rows with a ``processes`` field).
4. Scaling over chains of 5 … 80 joints: solve seconds per iteration (1000 targets) of ``exact`` and
   ``gradient`` and training samples/s.
5. The goals of issue 12 (:func:`goals`, each met or missed with its numbers), and profiles of the
   learned solvers and of a training step.
"""

from __future__ import annotations

import argparse
import cProfile
import datetime as dt
import io
import json
import os
import platform
import pstats
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dcmik_cli.allocator import keep_freed_memory
from dcmik_cli.arms import Arm, chain_arm, urdf_arm
from dcmik_cli.io import atomic_path
from dcmik_cli.model import ModelConfig, PoseModel
from dcmik_cli.solvers import SolveConfig, solve
from pipelines.bench_ddp import cpu_share, cpu_ticks
from pipelines.bench_ddp import measure_fresh as ddp_measure
from pipelines.bench_ik import (
    POS_TOL,
    ROT_TOL,
    TIGHT_POS_M,
    TIGHT_ROT,
    bench_solver,
    bench_solvers,
    dcmik_label,
    dcmik_solver,
    dcmik_solvers,
    make_targets,
    needs_model,
    pk_solver,
    pybullet_solver,
)
from pipelines.bench_report import STAGES as PROFILED_STAGES
from pipelines.bench_report import render
from pipelines.bench_train import TorchLSTM
from pipelines.bench_urdf import EE_LINK, chain_urdf, verify_chain_urdf

REPO = Path(__file__).resolve().parents[1]  # the working directory of `python -m pipelines.bench_train`
PANDA_URDF = "franka_panda/panda.urdf"
PANDA_EE = "panda_hand"
TARGET_SEED = 2016  # gen-data trains on seed 0: different joint vectors from any training row
SCALING_JOINTS = (5, 10, 20, 40, 80)


def dcmik_settings(per_method: dict[str, dict[str, Any]], **common: Any) -> dict[str, SolveConfig]:
    """``dcmik-<method>`` -> its settings, for every method of :func:`bench_ik.dcmik_solvers` (a method
    without an entry in ``per_method`` runs with ``common`` and SolveConfig's defaults)."""
    return {dcmik_label(m): SolveConfig(method=m, **{**common, **per_method.get(m, {})}) for m in dcmik_solvers()}


# dcmik solver settings (docs/design.md §6); restarts add uniform random starts to the middle-of-limits one.
# Where they differ from SolveConfig's defaults they were chosen on validation targets (VALIDATION_SEED,
# never the bench's own), and the bench measures the alternatives again on them in every run
# (`settings_section`, the report's "How the settings were chosen").
GRADIENT = {"iterations": 200, "eta": 0.5, "momentum": 0.5}
# gradient on the Panda: its metric taken afresh every iteration (the step reads its gradient off that
# Jacobian: no back-propagation pass), and a fresh metric is never stale, so it bears less damping (ε) and
# a larger step cap than one kept for 10 iterations; restarts lazy as lm's. On validation targets (300,
# seed 77) this reached 100 % in 2.07 s against 98.7 % in 4.26 s with GRADIENT (the earlier Panda setting:
# metric every 10, η 0.5, μ 0.5, eager restarts); the bench measures the comparison again in every run.
PANDA_GRADIENT = {
    "iterations": 200,
    "eta": 0.8,
    "momentum": 0.3,
    "metric_every": 1,
    "damping": 1e-3,
    "step_cap": 0.2,
    "lazy_restarts": True,
    "patience": 5,
}
# lm on the Panda: restart rows wait until their target's first start stalls, and a row stalls after 5
# iterations without a 10 % gain (eager restarts ran four rows per target from the first iteration)
LM_RESTARTS = {"lazy_restarts": True, "patience": 5}
# lm on the Panda: a fresh Jacobian every accepted step (K = 1). With the 100-epoch Panda model, 300
# targets, 3 restarts: K = 1 99.3 % vs K = 3 98.7 % at the same seconds (lazy restarts), so K = 1; the
# bench measures the comparison again in every run (README).
LM_JACOBIAN_EVERY = 1
PANDA_SETTINGS = dcmik_settings(
    {
        "exact": {"iterations": 50},
        "lm": {"iterations": 100, "jacobian_every": LM_JACOBIAN_EVERY, **LM_RESTARTS},
        "gradient": PANDA_GRADIENT,
        "fd": {"iterations": 50},
    },
    restarts=3,
    seed=1,
)
CHAIN_ITERATIONS = 50  # issue 12: the 40-joint learned rows are judged "within 50 iterations"
CHAIN_SETTINGS = dcmik_settings(
    {
        "exact": {"iterations": CHAIN_ITERATIONS},
        "lm": {"iterations": CHAIN_ITERATIONS},
        # 120 joint values: the Jacobian turns faster along the path than on 7, so the metric is taken
        # every 3 iterations (at no extra pass: the step after a refresh reads its gradient off it)
        "gradient": {**GRADIENT, "iterations": CHAIN_ITERATIONS, "metric_every": 3, "eta": 0.7},
        "fd": {"iterations": CHAIN_ITERATIONS},
    },
    restarts=0,
    seed=1,
)
TRAIN_ROUNDS = 3  # turns of the training-throughput models (bench_train.py --rounds)
VALIDATION_SEED = 77  # the targets the settings were chosen on (the bench's own: TARGET_SEED)
# the alternatives the bench measures again on validation targets: arm -> (method, overrides, targets)
SETTING_CHOICES: dict[str, tuple[tuple[str, dict[str, Any]], ...]] = {
    "franka_panda": (
        ("lm", {"lazy_restarts": False, "patience": 10}),
        ("lm", {"lazy_restarts": True, "patience": 10}),
        ("lm", {"lazy_restarts": True, "patience": 5}),
        # GRADIENT, the earlier setting: a metric kept for 10 iterations, the default ε and cap, eager restarts
        (
            "gradient",
            {
                "metric_every": 10,
                "eta": 0.5,
                "momentum": 0.5,
                "damping": 1e-2,
                "step_cap": 0.05,
                "lazy_restarts": False,
                "patience": 10,
            },
        ),
        ("gradient", {"damping": 1e-2, "step_cap": 0.05}),  # a fresh metric with the default ε and cap
        ("gradient", {"lazy_restarts": False, "patience": 10}),
        ("gradient", {"damping": 1e-3, "step_cap": 0.2, "lazy_restarts": True}),
    ),
    "chain40": (
        ("gradient", {"metric_every": 10, "eta": 0.5}),
        ("gradient", {"metric_every": 5, "eta": 0.7}),
        ("gradient", {"metric_every": 3, "eta": 0.7}),
    ),
}
SETTING_TARGETS = {"franka_panda": 300, "chain40": 200}
TIGHT_METHODS = ("exact", "lm")  # the tight-tolerance rows (Panda)
JACOBIAN_EVERY = (1, 3, 5)  # lm's Jacobian refresh periods compared on the Panda
JACOBIAN_EVERY_TARGETS = 200


def tight_label(name: str) -> str:
    """The bench's name of a tight-tolerance row: ``dcmik-exact`` -> ``dcmik-exact-tight``."""
    return f"{name}-tight"


def tight_settings(arm: Arm, settings: dict[str, SolveConfig]) -> dict[str, SolveConfig]:
    """The tight-tolerance rows: :data:`TIGHT_METHODS` of ``settings`` solving to 1e-5 m (in ``arm``'s arm
    lengths: ``1e-5 / arm.scale``) and 1e-4 rad, everything else unchanged."""
    tol = {"pos_tol": TIGHT_POS_M / arm.scale, "rot_tol": TIGHT_ROT}
    return {
        tight_label(dcmik_label(m)): SolveConfig(
            **{**settings[dcmik_label(m)].to_json(), "lock": tuple(settings[dcmik_label(m)].lock), **tol}
        )
        for m in TIGHT_METHODS
    }


def log(msg: str) -> None:
    print(f"[bench {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


# --- the machine -------------------------------------------------------------------------------
def fastcell_state() -> str:
    """Whether the model's compiled step kernels ran in this process (dcmik_cli/fastcell.py): every
    learned row and the training rows depend on it."""
    from dcmik_cli import fastcell

    if fastcell.ops() is not None:
        return "compiled (dcmik_cli/fastcell.cpp)"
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


# --- models ------------------------------------------------------------------------------------
def load_model(path: Path | None, arm: Arm) -> tuple[Any, dict[str, Any] | None]:
    """The checkpoint's model and a summary of its training, or ``(None, None)`` without one."""
    if path is None:
        return None, None
    from dcmik_cli.checkpoint import load_checkpoint

    ck = load_checkpoint(path)
    if ck.arm.dof != arm.dof or tuple(ck.arm.joint_names) != tuple(arm.joint_names):
        raise SystemExit(f"{path} was trained on {ck.arm.name}, not {arm.name}")
    hist = ck.history
    info = {
        "path": str(path),
        "cell": ck.config.cell,
        "blocks": ck.config.blocks,
        "cells": ck.config.cells,
        "parameters": int(sum(p.numel() for p in ck.model.parameters())),
        "epochs": len(hist),
        "train_rows": ck.train_config.get("train_rows"),
        "schedule": ck.train_config.get("schedule"),
        "batch_size": ck.train_config.get("batch_size"),
        "val_mse": float(hist[-1]["val_mse"]) if hist else None,
        "train_seconds": round(float(sum(r.get("seconds", 0.0) for r in hist)), 1),
    }
    return ck.model, info


# --- sections ----------------------------------------------------------------------------------
def ik_section(
    arm_label: str,
    arm: Arm,
    targets: torch.Tensor,
    settings: dict[str, SolveConfig],
    model: Any,
    others: list[Any],
    runs: int,
    budget_s: float,
    results: dict[str, Any],
    no_model_reason: str = "no trained model given",
) -> None:
    """dcmik's solvers (those needing a model only with one), then ``others``, on the same targets."""
    solvers = []
    for name, config in settings.items():
        if needs_model(config.method) and model is None:
            results["skipped"].append({"arm": arm_label, "solver": name, "reason": no_model_reason})
            continue
        solvers.append(dcmik_solver(name, arm, config, model if needs_model(config.method) else None))
    pairs = [(s, runs) for s in solvers] + list(others)
    log(f"{arm_label}: {', '.join(s.name for s, _ in pairs)} on {targets.shape[0]} targets, taking turns")
    for row, _ in bench_solvers(pairs, arm, targets, budget_s=budget_s, log=log):
        results["ik"].append({"arm": arm_label, **row})
        log(
            f"  {row['solver']}: success {row['success']:.3f}  {row['seconds']:.2f} s  "
            f"median pos {row['pos_err_median']:.2e}"
        )


def jacobian_every_section(
    arm: Arm, targets: torch.Tensor, config: SolveConfig, model: Any, periods: tuple[int, ...] = JACOBIAN_EVERY
) -> list[dict[str, Any]]:
    """``lm`` with its Jacobian taken every K accepted steps (Broyden updates between), one timed solve
    each after a warm-up, success by the bench's check: ``{"jacobian_every", "success", "seconds", ...}``."""
    rows = []
    for k in periods:
        c = SolveConfig(**{**config.to_json(), "lock": tuple(config.lock), "jacobian_every": k})
        row, _ = bench_solver(dcmik_solver(f"dcmik-lm K={k}", arm, c, model), arm, targets, runs=1, warmup=10)
        rows.append({"jacobian_every": k, **{f: row[f] for f in ("targets", "success", "seconds", "pos_err_median")}})
        log(f"  lm jacobian_every={k}: success {row['success']:.3f} in {row['seconds']:.2f} s")
    return rows


def settings_section(arm_name: str, arm: Arm, settings: dict[str, SolveConfig], model: Any) -> list[dict[str, Any]]:
    """The alternatives of :data:`SETTING_CHOICES` for ``arm_name`` against the bench's settings, on
    validation targets (:data:`VALIDATION_SEED`), one timed solve each after a warm-up:
    ``{"method", "changes", "chosen", "targets", "success", "seconds", ...}``."""
    _, targets = make_targets(arm, SETTING_TARGETS[arm_name], VALIDATION_SEED)
    rows = []
    for method, changes in SETTING_CHOICES[arm_name]:
        base = settings[dcmik_label(method)]
        c = SolveConfig(**{**base.to_json(), "lock": tuple(base.lock), **changes})
        row, _ = bench_solver(dcmik_solver(f"dcmik-{method} {changes}", arm, c, model), arm, targets, runs=1, warmup=10)
        rows.append(
            {
                "method": method,
                "changes": changes,
                "chosen": c == base,
                **{f: row[f] for f in ("targets", "success", "seconds", "pos_err_median")},
            }
        )
        log(f"  {method} {changes}: success {row['success']:.3f} in {row['seconds']:.2f} s")
    return rows


def train_throughput(joints: int, models: str, seconds: float, threads: int, batch: int) -> list[dict[str, Any]]:
    """Rows of ``bench_train.py`` (a subprocess: its own thread settings, nothing shared)."""
    cmd = [
        sys.executable,
        "-m",
        "pipelines.bench_train",
        "--joints",
        str(joints),
        "--batch",
        str(batch),
        "--threads",
        str(threads),
        "--seconds",
        str(seconds),
        "--models",
        models,
        # the models take turns and each keeps its best round, timed by the CPU time of the one thread
        # (a host that steals CPU from this virtual machine distorts wall-clock rates by tens of %)
        *("--rounds", str(TRAIN_ROUNDS), "--clock", "thread" if threads == 1 else "wall"),
    ]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, cwd=REPO).stdout
    return [json.loads(line) for line in out.splitlines() if line.strip().startswith("{")]


def seconds_per_iteration(arm: Arm, targets: torch.Tensor, method: str, model: Any, iterations: int) -> float:
    """Solve seconds per iteration with every row kept active (tolerances far below reach), as the
    difference of the fastest of three ``2 + iterations`` and of three 2-iteration solves (setup cost
    cancels). ``gradient`` runs
    with the paper's plain loss (``metric_every=0``): one forward and one backward pass per iteration."""

    def timed(k: int, rows: torch.Tensor = targets) -> float:
        config = SolveConfig(method=method, iterations=k, pos_tol=1e-300, rot_tol=1e-300, seed=1, metric_every=0)
        t0 = time.perf_counter()
        solve(arm, rows, config, model=model)
        return time.perf_counter() - t0

    timed(1, targets[:10])  # warm-up
    # the fastest of three of each length: one timing of a few iterations is at the mercy of the host
    # (a single one gave exact 80 joints as 1.04x 40 joints in one run, 2.06x when repeated)
    longer, shorter = min(timed(2 + iterations) for _ in range(3)), min(timed(2) for _ in range(3))
    return max(0.0, (longer - shorter) / iterations)


def scaling_section(
    n_targets: int,
    iterations: int,
    train_seconds: float,
    threads: int,
    batch: int,
    joints_list: tuple[int, ...],
) -> list[dict[str, Any]]:
    rows = []
    for joints in joints_list:
        arm = chain_arm(joints)
        _, targets = make_targets(arm, n_targets, TARGET_SEED)
        torch.manual_seed(0)
        model = PoseModel(ModelConfig(step_width=3)).eval()  # untrained: timing only
        row: dict[str, Any] = {"joints": joints, "dof": arm.dof, "targets": n_targets}
        for method in ("exact", "gradient"):
            row[f"{method}_s_per_iter"] = seconds_per_iteration(
                arm, targets, method, model if needs_model(method) else None, iterations
            )
        for r in train_throughput(joints, "dcm,torch-lstm", train_seconds, threads, batch):
            row[f"train_{r['cell'].replace('-', '_')}_samples_per_s"] = r["samples_per_s"]
        log(
            f"scaling chain{joints}: exact {row['exact_s_per_iter'] * 1e3:.1f} ms/it, gradient "
            f"{row['gradient_s_per_iter'] * 1e3:.1f} ms/it, "
            f"dcm {row.get('train_dcm_samples_per_s')} samples/s"
        )
        rows.append(row)
    return rows


# --- goals and profiles ------------------------------------------------------------------------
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


def _goal(goal: str, met: bool, detail: str, **extra: Any) -> dict[str, Any]:
    return {"goal": goal, "met": bool(met), "detail": detail, **extra}


def _solve_goal(
    rows: dict[str, dict[str, Any]], name: str, success: float, ref: str, factor: float, where: str, extra: str = ""
) -> dict[str, Any]:
    """``name`` ≥ ``success`` in at most ``factor`` × the seconds of ``ref`` (same arm, same targets)."""
    times = "" if factor == 1 else f"{factor:g}× "
    goal = f"{where} `{name}` >= {success:.0%}{extra} in at most {times}`{ref}`'s seconds"
    r, pk = rows.get(name), rows.get(ref)
    if r is None or pk is None:
        return _goal(goal, False, f"not run ({name if r is None else ref} missing)")
    ok_s, ok_t = r["success"] >= success, r["seconds"] <= factor * pk["seconds"]
    detail = (
        f"{r['success']:.1%} in {r['seconds']:.2f} s vs `{ref}` {pk['success']:.1%} in {pk['seconds']:.2f} s "
        f"(success {'met' if ok_s else 'missed'}, time {'met' if ok_t else 'missed'}: "
        f"{r['seconds'] / max(pk['seconds'], 1e-12):.2f}× its seconds)"
    )
    return _goal(goal, ok_s and ok_t, detail, solver=name)


def goals(results: dict[str, Any]) -> list[dict[str, Any]]:
    """Issue 12's goals, every one met or missed with its numbers, all from this run."""
    ik = results.get("ik", [])
    panda = {r["solver"]: r for r in ik if r["arm"] == "franka_panda"}
    chain = {r["solver"]: r for r in ik if r["arm"] == "chain40"}
    pk = "pytorch_kinematics"
    out = [
        _solve_goal(panda, "dcmik-lm", 0.99, pk, 1.0, "Panda:"),
        _solve_goal(panda, "dcmik-gradient", 0.97, pk, 2.0, "Panda:"),
    ]
    for name in ("dcmik-lm", "dcmik-gradient"):
        g = _solve_goal(chain, name, 0.99, pk, 1.0, "chain40:", f" within {CHAIN_ITERATIONS} iterations")
        r = chain.get(name)
        if r is not None and int(r["settings"].get("iterations", 0)) > CHAIN_ITERATIONS:
            g["met"], g["detail"] = False, g["detail"] + f"; ran {r['settings']['iterations']} iterations"
        out.append(g)
    # throughput rows (bench_train.py) carry no `processes`; the torchrun rows do
    tr = {r["cell"]: r["samples_per_s"] for r in results.get("training", []) if "processes" not in r}
    goal = "DCM training >= 1.0x torch.nn.LSTM samples/s (20-joint chain)"
    if "dcm" in tr and "torch-lstm" in tr:
        ratio = tr["dcm"] / tr["torch-lstm"]
        out.append(_goal(goal, ratio >= 1.0, f"{tr['dcm']:,.0f} vs {tr['torch-lstm']:,.0f} samples/s = {ratio:.2f}x"))
    else:
        out.append(_goal(goal, False, "not run"))
    sc = {r["joints"]: r for r in results.get("scaling", [])}
    for what, cost in (
        ("exact solve", lambda r: r.get("exact_s_per_iter")),
        ("DCM training", lambda r: 1.0 / r["train_dcm_samples_per_s"] if r.get("train_dcm_samples_per_s") else None),
    ):
        goal = f"{what} cost from 40 to 80 joints <= 2.2x (scaling table)"
        a, b = (cost(sc[j]) if j in sc else None for j in (40, 80))
        if a and b:
            unit = "ms per iteration (1,000 targets)" if what == "exact solve" else "ms per sample"
            detail = f"{a * 1e3:.3g} -> {b * 1e3:.3g} {unit} = {b / a:.2f}x"
            out.append(_goal(goal, b / a <= 2.2, detail))
        else:
            out.append(_goal(goal, False, "not run (the scaling table lacks 40 or 80 joints)"))
    rows = [r for r in results.get("training", []) if "processes" in r]
    ddp = {r["processes"]: r["samples_per_s"] for r in rows if r.get("batch_mode", "per process") == "per process"}
    same = {r["processes"]: r["samples_per_s"] for r in rows if r.get("batch_mode") == "global"}
    goal = "2-process training (torchrun) >= 1.6x one process (20-joint chain, batch 128 per process)"
    if 1 in ddp and 2 in ddp:
        ratio = ddp[2] / ddp[1]
        detail = f"{ddp[2]:,.0f} vs {ddp[1]:,.0f} samples/s = {ratio:.2f}x"
        two = next(r for r in rows if r["processes"] == 2 and r.get("batch_mode", "per process") == "per process")
        if two.get("busy_cores") is not None:
            detail += f"; the 2-process run got {two['busy_cores']:.2f} busy cores, {100 * two['steal']:.0f}% stolen"
        if 1 in same and 2 in same:
            detail += (
                f" (one global batch of 128 cut in two: {same[2]:,.0f} vs {same[1]:,.0f} = {same[2] / same[1]:.2f}x)"
            )
        out.append(_goal(goal, ratio >= 1.6, detail))
    else:
        out.append(_goal(goal, False, "not run"))
    return out


def analysis(results: dict[str, Any]) -> list[str]:
    """Plain-language reading of the profiles and of the goals, from this run's numbers only."""
    lines: list[str] = []
    prof = results.get("profiles", {})
    for p in prof.get("solvers", []):
        st = p.get("stages", {})
        parts = [
            f"{v['share']:.0%} in {PROFILED_STAGES[k]}" for k, v in sorted(st.items(), key=lambda kv: -kv[1]["cum_s"])
        ]
        lines.append(f"- `{p['solver']}` ({p['what']}): " + ", ".join(parts[:3]) + ".")
    lm_prof = next((p for p in prof.get("solvers", []) if p["solver"] == "dcmik-lm"), None)
    if lm_prof is not None:
        jac = lm_prof.get("stages", {}).get("ops.py:jacobian")
        share = f"{jac['share']:.0%} of its time" if jac else "a share too small to list"
        lines.append(
            "- `dcmik-lm` takes the learned model's Jacobian in one pass (`PoseModel.jacobian`: all nine "
            "output rows through one batched reverse sweep, or forward-mode tangents for short arms: "
            f"`PoseModel.jacobian_mode`), only for accepted steps, and a solved target stops all its rows; the "
            f"Jacobian now costs {share} in the profile above."
        )
    je = results.get("jacobian_every")
    if je:
        text = ", ".join(f"K={r['jacobian_every']}: {r['success']:.1%} in {r['seconds']:.2f} s" for r in je)
        lines.append(
            f"- `lm` with a fresh Jacobian every K accepted steps (Broyden updates between), "
            f"{je[0]['targets']} Panda targets: {text}; the Panda rows run K={LM_JACOBIAN_EVERY} "
            "(chosen before this run by success first, then seconds)."
        )
    panda = {r["solver"]: r for r in results.get("ik", []) if r["arm"] == "franka_panda"}
    model = (results.get("models") or {}).get("franka_panda")
    for name, want in (("dcmik-lm", 0.99), ("dcmik-gradient", 0.97)):
        r = panda.get(name)
        if r and r["success"] < want and model:
            lines.append(
                f"- `{name}` reaches {r['success']:.1%} (goal {want:.0%}): its steps follow the learned model, "
                f"trained within the bench's budget ({model['epochs']} epochs, validation pose MSE "
                f"{model['val_mse']:.2g}); with feedback the error is the true one, so a row converges where "
                "the model points roughly the right way, but not from every start."
            )
    tight = {k: v for k, v in panda.items() if k.endswith("-tight")}
    if tight:
        text = ", ".join(f"`{k}` {v['success']:.1%} in {v['seconds']:.2f} s" for k, v in tight.items())
        lines.append(f"- At 1e-5 m and 1e-4 rad (solved and judged at that tolerance): {text}.")
    if "training" in prof:
        t = prof["training"]
        d, ref = t["dcm"], t["torch-lstm"]
        lines.append(
            f"- Training (20 joints, batch {t['batch']}): a forward + backward step of the fused DCM model "
            f"(step kernels: {results['machine'].get('fastcell', 'unknown')}) is "
            f"{d['ops_per_step']} operator calls and {d['cpu_ms_per_step']} ms of CPU under the profiler, "
            f"torch.nn.LSTM's {ref['ops_per_step']} calls and {ref['cpu_ms_per_step']} ms (the profiler's own "
            "cost per call inflates the side with more calls; the throughput table is measured without it)."
        )
    return lines


# --- main --------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("reports/bench"))
    ap.add_argument("--panda-model", type=Path, default=None, help="checkpoint trained on the Panda")
    ap.add_argument("--chain-model", type=Path, default=None, help="checkpoint trained on the 40-joint chain")
    ap.add_argument("--targets", type=int, default=1000)
    ap.add_argument("--runs", type=int, default=3, help="timed runs per solver (the median is reported)")
    ap.add_argument("--pybullet-runs", type=int, default=None, help="timed runs for PyBullet (default --runs)")
    ap.add_argument(
        "--run-budget", type=float, default=40.0, help="stop repeating a solver's timed runs past this many seconds"
    )
    ap.add_argument("--threads", type=int, default=1, help="torch threads for every solver and for training throughput")
    ap.add_argument("--train-seconds", type=float, default=6.0, help="timed seconds per cell (throughput)")
    ap.add_argument("--train-batch", type=int, default=128)
    ap.add_argument("--ddp-processes", default="1,2", help="process counts of the torchrun training rows")
    ap.add_argument("--ddp-seconds", type=float, default=10.0, help="about how long each torchrun run trains")
    ap.add_argument("--scaling-targets", type=int, default=1000)
    ap.add_argument("--scaling-iterations", type=int, default=10)
    ap.add_argument("--scaling-joints", default=",".join(map(str, SCALING_JOINTS)))
    ap.add_argument(
        "--skip",
        default="",
        help="comma list of sections to skip: panda,chain,training,ddp,scaling,jacobian_every,settings,profile",
    )
    ap.add_argument("--note", default="", help="free text recorded with the machine (e.g. 'CPU shared')")
    args = ap.parse_args(argv)

    began = time.perf_counter()
    ticks = cpu_ticks()
    keep_freed_memory()  # as `dcmik` does (dcmik_cli.allocator)
    torch.set_num_threads(args.threads)
    skip = {s for s in args.skip.split(",") if s}
    results: dict[str, Any] = {
        "machine": {**machine_info(args.threads), "note": args.note},
        "criterion": {
            "pos_err_max_arm_lengths": POS_TOL,
            "rot_err_max_rad": ROT_TOL,
            "check": "dcmik_cli.kinematics.pose_errors on dcmik's FK of every solver's q",
        },
        "targets": {"count": args.targets, "seed": TARGET_SEED, "sampler": "uniform within the joint limits"},
        "runs": args.runs,
        "run_budget_s": args.run_budget,
        "models": {},
        "ik": [],
        "skipped": [],
        "fk_check": {},
        "training": [],
        "scaling": [],
        "profiles": {},
    }

    panda = urdf_arm(PANDA_URDF, PANDA_EE)
    if "panda" not in skip:
        model, info = load_model(args.panda_model, panda)
        results["models"]["franka_panda"] = info
        _, targets = make_targets(panda, args.targets, TARGET_SEED)
        others = [
            (pk_solver(panda, panda.urdf or "", PANDA_EE, seed=0), args.runs),
            (pybullet_solver(panda, seed=0), args.pybullet_runs or args.runs),
        ]
        ik_section("franka_panda", panda, targets, PANDA_SETTINGS, model, others, args.runs, args.run_budget, results)
        tight = tight_settings(panda, PANDA_SETTINGS)
        ik_section("franka_panda", panda, targets, tight, model, [], args.runs, args.run_budget, results)
        if model is not None and "jacobian_every" not in skip:
            log(f"franka_panda: lm jacobian_every {JACOBIAN_EVERY} on {JACOBIAN_EVERY_TARGETS} targets")
            results["jacobian_every"] = jacobian_every_section(
                panda, targets[:JACOBIAN_EVERY_TARGETS], PANDA_SETTINGS["dcmik-lm"], model
            )
        if model is not None and "settings" not in skip:
            log(f"franka_panda: settings on {SETTING_TARGETS['franka_panda']} validation targets")
            results.setdefault("settings", {})["franka_panda"] = settings_section(
                "franka_panda", panda, PANDA_SETTINGS, model
            )
        results["_panda"] = (panda, targets, model)

    if "chain" not in skip:
        chain = chain_arm(40)
        results["fk_check"]["chain40_urdf"] = verify_chain_urdf(40)
        log(f"chain40 URDF vs analytic chain: {results['fk_check']['chain40_urdf']}")
        model, info = load_model(args.chain_model, chain)
        results["models"]["chain40"] = info
        _, targets = make_targets(chain, args.targets, TARGET_SEED)
        others = [(pk_solver(chain, chain_urdf(40), EE_LINK, seed=0), args.runs)]
        reason = "no model given"
        if model is None:
            # what one iteration of each learned solver costs here (untrained model, same width)
            torch.manual_seed(0)
            probe = PoseModel(ModelConfig(step_width=3)).eval()
            sub = targets[: max(1, targets.shape[0] // 10)]
            cost = {
                m: seconds_per_iteration(chain, sub, m, probe, 1) * targets.shape[0] / sub.shape[0]
                for m in ("lm", "gradient")
            }
            results["chain40_learned_cost_s_per_iter"] = cost
            reason = (
                "a 40-joint model accurate enough to steer them needs the paper's curriculum (140 epochs "
                "on the 40-joint chain alone, after pretraining on shorter chains{train_time}) — far beyond "
                "the bench's ten minutes, so a short-trained model would only measure the short training. "
                "Their cost is measured "
                f"all the same (an untrained model of the same size, {targets.shape[0]} targets): "
                f"{cost['lm']:.1f} s per `lm` iteration (the model's Jacobian: one pass for all nine rows "
                f"through 40 recurrent steps) and {cost['gradient']:.2f} s per plain `gradient` "
                "iteration; see also the scaling table"
            )
        ik_section(
            "chain40", chain, targets, CHAIN_SETTINGS, model, others, args.runs, args.run_budget, results, reason
        )
        if model is not None and "settings" not in skip:
            log(f"chain40: settings on {SETTING_TARGETS['chain40']} validation targets")
            results.setdefault("settings", {})["chain40"] = settings_section("chain40", chain, CHAIN_SETTINGS, model)

    if "training" not in skip:
        log("training throughput, 20-joint chain")
        results["training"] = train_throughput(
            20, "dcm,lstm,torch-lstm", args.train_seconds, args.threads, args.train_batch
        )
        for r in results["training"]:
            log(f"  {r['cell']}: {r['samples_per_s']:,.0f} samples/s")
        if "ddp" not in skip:
            log(f"dcmik train in {args.ddp_processes} processes (torchrun), 20-joint chain")
            procs = [int(n) for n in args.ddp_processes.split(",") if n]
            # both ways to split: each process a batch of its own (DDP's scaling, the goal), and one global
            # batch cut over the processes (the same training as one process, its step shared)
            ddp = [
                *ddp_measure(
                    procs,
                    joints=20,
                    seconds=args.ddp_seconds,
                    batch=args.train_batch,
                    threads=args.threads,
                    per_process=True,
                ),
                *ddp_measure(procs, joints=20, seconds=args.ddp_seconds, batch=args.train_batch, threads=args.threads),
            ]
            for r in ddp:
                # the same model as the `dcm` throughput row; `processes` tells the two kinds of row apart
                results["training"].append({"cell": r["model"], **r})
                log(f"  {r['processes']} process(es), batch {r['batch_mode']}: {r['samples_per_s']:,.0f} samples/s")

    if "scaling" not in skip:
        joints = tuple(int(j) for j in args.scaling_joints.split(",") if j)
        results["scaling"] = scaling_section(
            args.scaling_targets,
            args.scaling_iterations,
            min(args.train_seconds, 2.0),
            args.threads,
            args.train_batch,
            joints,
        )

    # the chain40 skip reason quotes the training speed measured in the scaling section
    rate = next((r.get("train_dcm_samples_per_s") for r in results["scaling"] if r["joints"] == 40), None)
    train_time = (
        f"; at the {rate:,.0f} samples/s measured below, 140 epochs of 18,000 samples take "
        f"{140 * 18_000 / rate / 60:.0f} min"
        if rate
        else ""
    )
    for entry in results["skipped"]:
        entry["reason"] = entry["reason"].replace("{train_time}", train_time)
    results["goals"] = goals(results)
    # profiles: always the learned solver and training (where the time goes), and whatever misses a goal
    panda_ctx = results.pop("_panda", None)
    if panda_ctx is not None and "profile" not in skip:
        arm, targets, model = panda_ctx
        names = ["dcmik-lm", "dcmik-gradient"] if model is not None else []
        for name in names:
            config = PANDA_SETTINGS[name]
            log(f"profiling {name}")
            results["profiles"].setdefault("solvers", []).append(
                profile_solver(arm, targets[:250], config, model if needs_model(config.method) else None)
            )
    if "training" not in skip and "profile" not in skip:
        log("profiling training steps")
        results["profiles"]["training"] = profile_training(20, args.train_batch, args.threads)

    results["analysis"] = analysis(results)
    results["wall_seconds"] = round(time.perf_counter() - began, 1)
    # what the machine's CPUs did during the whole run (another guest's load on the host shows as steal)
    results["machine"]["cpu_during_run"] = cpu_share(ticks, cpu_ticks(), results["wall_seconds"])
    args.out.mkdir(parents=True, exist_ok=True)
    settings = {
        "franka_panda": {
            k: _settings(v) for k, v in {**PANDA_SETTINGS, **tight_settings(panda, PANDA_SETTINGS)}.items()
        },
        "chain40": {k: _settings(v) for k, v in CHAIN_SETTINGS.items()},
    }
    results["dcmik_settings"] = settings
    _write_text(args.out / "bench.json", json.dumps(_clean(results), indent=2) + "\n")
    _write_text(args.out / "README.md", render(_clean(results)))
    log(f"wrote {args.out / 'bench.json'} and {args.out / 'README.md'} in {results['wall_seconds']:.0f} s")
    return 0


def _settings(config: SolveConfig) -> dict[str, Any]:
    d = config.to_json()
    return {k: v for k, v in d.items() if k not in ("trace", "trace_q", "lock")}


def _clean(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, float):
        return float(f"{x:.6g}")
    return x


def _write_text(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


if __name__ == "__main__":
    sys.exit(main())
