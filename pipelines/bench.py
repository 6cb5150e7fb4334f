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
5. The bench's goals (:func:`pipelines.bench_goals.goals`, each met or missed with its numbers), and
   profiles of the learned solvers and of a training step (:mod:`pipelines.bench_profile`).

The settings live in :mod:`pipelines.bench_settings`, the goals and the analysis in
:mod:`pipelines.bench_goals`, the rendering in :mod:`pipelines.bench_report`. Each section returns its
rows; :func:`main` alone assembles ``bench.json``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dcmik_cli.application.allocator import keep_freed_memory
from dcmik_cli.geometry.arms import Arm, chain_arm, urdf_arm
from dcmik_cli.io import atomic_path
from dcmik_cli.learning.model import ModelConfig, PoseModel
from dcmik_cli.solving.solvers import SolveConfig, solve
from pipelines.bench_anchors import anchor_solvers, missing, ur5_arm
from pipelines.bench_ddp import cpu_share, cpu_ticks
from pipelines.bench_ddp import measure_fresh as ddp_measure
from pipelines.bench_goals import analysis, goals
from pipelines.bench_ik import (
    POS_TOL,
    ROT_TOL,
    TIGHT_POS_M,
    TIGHT_ROT,
    bench_solver,
    bench_solvers,
    dcmik_label,
    dcmik_solver,
    make_targets,
    needs_model,
    pk_solver,
    pybullet_solver,
)
from pipelines.bench_latency import latency_profiles, latency_rows, latency_solvers
from pipelines.bench_machine import machine_info
from pipelines.bench_profile import profile_solver, profile_training
from pipelines.bench_report import render
from pipelines.bench_settings import (
    CHAIN_SETTINGS,
    DEFAULT_SETTINGS,
    JACOBIAN_EVERY,
    JACOBIAN_EVERY_TARGETS,
    PANDA_EE,
    PANDA_SETTINGS,
    PANDA_URDF,
    SCALING_JOINTS,
    SETTING_CHOICES,
    SETTING_TARGETS,
    TARGET_SEED,
    TRAIN_ROUNDS,
    UR5_SETTINGS,
    VALIDATION_SEED,
    tight_settings,
)
from pipelines.bench_startup import startup_rows
from pipelines.bench_urdf import EE_LINK, chain_urdf, verify_chain_urdf

REPO = Path(__file__).resolve().parents[1]  # the working directory of `python -m pipelines.bench_train`


def log(msg: str) -> None:
    print(f"[bench {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


# --- models ------------------------------------------------------------------------------------
def load_model(path: Path | None, arm: Arm) -> tuple[Any, dict[str, Any] | None]:
    """The checkpoint's model and a summary of its training, or ``(None, None)`` without one."""
    if path is None:
        return None, None
    from dcmik_cli.learning.checkpoint import load_checkpoint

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
) -> tuple[list[dict[str, Any]], list[str]]:
    """dcmik's solvers (those needing a model only with one), then ``others``, on the same targets:
    ``(rows, names of the dcmik rows skipped for want of a model)``."""
    solvers, skipped = [], []
    for name, config in settings.items():
        if needs_model(config.method) and model is None:
            skipped.append(name)
            continue
        solvers.append(dcmik_solver(name, arm, config, model if needs_model(config.method) else None))
    pairs = [(s, runs) for s in solvers] + list(others)
    log(f"{arm_label}: {', '.join(s.name for s, _ in pairs)} on {targets.shape[0]} targets, taking turns")
    rows = []
    for row, _ in bench_solvers(pairs, arm, targets, budget_s=budget_s, log=log):
        rows.append({"arm": arm_label, **row})
        log(
            f"  {row['solver']}: success {row['success']:.3f}  {row['seconds']:.2f} s  "
            f"median pos {row['pos_err_median']:.2e}"
        )
    return rows, skipped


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


# --- the run -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class PandaRun:
    """What the Panda section leaves for the profiles: the arm, its targets and its model (or ``None``)."""

    arm: Arm
    targets: torch.Tensor
    model: Any


def skipped_rows(arm_label: str, names: list[str], reason: str) -> list[dict[str, Any]]:
    return [{"arm": arm_label, "solver": name, "reason": reason} for name in names]


def panda_part(args: argparse.Namespace, skip: set[str], panda: Arm, results: dict[str, Any]) -> PandaRun:
    """Section 1 into ``results``: the Panda's IK rows, tight rows, ``jacobian_every`` and settings."""
    model, info = load_model(args.panda_model, panda)
    results["models"]["franka_panda"] = info
    _, targets = make_targets(panda, args.targets, TARGET_SEED)
    others = [
        (pk_solver(panda, panda.urdf or "", PANDA_EE, seed=0), args.runs),
        (pybullet_solver(panda, seed=0), args.pybullet_runs or args.runs),
    ]
    tight_others = anchors(panda, args, results, "franka_panda", tight=True)
    others += anchors(panda, args, results, "franka_panda", tight=False)
    for settings, with_others in (
        ({**PANDA_SETTINGS, **DEFAULT_SETTINGS}, others),
        (tight_settings(panda, PANDA_SETTINGS), tight_others),
    ):
        rows, skipped = ik_section(
            "franka_panda", panda, targets, settings, model, with_others, args.runs, args.run_budget
        )
        results["ik"] += rows
        results["skipped"] += skipped_rows("franka_panda", skipped, "no trained model given")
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
    return PandaRun(panda, targets, model)


def anchors(arm: Arm, args: argparse.Namespace, results: dict[str, Any], label: str, tight: bool) -> list[Any]:
    """roboticstoolbox and pinocchio (bench_anchors.py) at the bench's or the tight tolerances, or none
    (recorded as skipped) where the bench extra is not installed."""
    names = ["roboticstoolbox", "pinocchio"]
    gone = [m for m in missing() if m != "example-robot-data"]
    if gone:
        results["skipped"] += skipped_rows(
            label, [n + ("-tight" if tight else "") for n in names], f"{', '.join(gone)} not installed"
        )
        return []
    return anchor_solvers(arm, args.runs, (TIGHT_POS_M / arm.scale, TIGHT_ROT) if tight else None)


def ur5_part(args: argparse.Namespace, results: dict[str, Any]) -> Arm | None:
    """example-robot-data's UR5 (``base_link`` -> ``tool0``): dcmik-exact and its tight row beside the
    anchors, pytorch_kinematics and PyBullet; ``None`` (skipped) without example-robot-data."""
    if "example-robot-data" in missing():
        results["skipped"] += skipped_rows("ur5", ["all"], "example-robot-data not installed")
        return None
    ur5 = ur5_arm()
    _, targets = make_targets(ur5, args.targets, TARGET_SEED)
    others = [
        (pk_solver(ur5, ur5.urdf or "", ur5.ee_link or "", seed=0), args.runs),
        (pybullet_solver(ur5, seed=0), args.pybullet_runs or args.runs),
        *anchors(ur5, args, results, "ur5", tight=False),
    ]
    tight_others = anchors(ur5, args, results, "ur5", tight=True)
    for settings, with_others in (
        ({**UR5_SETTINGS, **DEFAULT_SETTINGS}, others),
        (tight_settings(ur5, UR5_SETTINGS), tight_others),
    ):
        rows, _ = ik_section("ur5", ur5, targets, settings, None, with_others, args.runs, args.run_budget)
        results["ik"] += rows
    results["skipped"] += skipped_rows("ur5", ["dcmik-lm", "dcmik-lm-tight"], "no learned UR5 model in the bench")
    return ur5


def latency_part(panda_run: PandaRun | None, ur5: Arm | None, results: dict[str, Any]) -> None:
    """One target per call through each library's Python API (bench_latency.py)."""
    with_anchors = not [m for m in missing() if m != "example-robot-data"]
    for label, arm, model in (
        ("franka_panda", panda_run.arm if panda_run else None, panda_run.model if panda_run else None),
        ("ur5", ur5, None),
    ):
        if arm is None:
            continue
        dcmik = latency_solvers(PANDA_SETTINGS if label == "franka_panda" else UR5_SETTINGS, model)
        log(f"{label}: single-call latency of {', '.join(dcmik)}{', roboticstoolbox, pinocchio' * with_anchors}")
        results["latency"] += latency_rows(label, arm, dcmik, with_anchors, log=log)
        results["latency_profile"] = results.get("latency_profile", []) + latency_profiles(label, arm, dcmik)


def chain_part(args: argparse.Namespace, skip: set[str], results: dict[str, Any]) -> list[str]:
    """Section 2 into ``results``; returns the learned rows skipped for want of a model (their reason
    quotes the training speed the scaling section measures later: :func:`chain_skip_reason`)."""
    chain = chain_arm(40)
    results["fk_check"]["chain40_urdf"] = verify_chain_urdf(40)
    log(f"chain40 URDF vs analytic chain: {results['fk_check']['chain40_urdf']}")
    model, info = load_model(args.chain_model, chain)
    results["models"]["chain40"] = info
    _, targets = make_targets(chain, args.targets, TARGET_SEED)
    others = [(pk_solver(chain, chain_urdf(40), EE_LINK, seed=0), args.runs)]
    if model is None:
        # what one iteration of each learned solver costs here (untrained model, same width)
        torch.manual_seed(0)
        probe = PoseModel(ModelConfig(step_width=3)).eval()
        sub = targets[: max(1, targets.shape[0] // 10)]
        results["chain40_learned_cost_s_per_iter"] = {
            m: seconds_per_iteration(chain, sub, m, probe, 1) * targets.shape[0] / sub.shape[0]
            for m in ("lm", "gradient")
        }
    rows, skipped = ik_section("chain40", chain, targets, CHAIN_SETTINGS, model, others, args.runs, args.run_budget)
    results["ik"] += rows
    if model is not None and "settings" not in skip:
        log(f"chain40: settings on {SETTING_TARGETS['chain40']} validation targets")
        results.setdefault("settings", {})["chain40"] = settings_section("chain40", chain, CHAIN_SETTINGS, model)
    return skipped


def chain_skip_reason(cost: dict[str, float], targets: int, scaling: list[dict[str, Any]]) -> str:
    """Why the 40-joint learned rows did not run, with their measured cost per iteration and, where the
    scaling table has the 40-joint chain, how long the curriculum's last stage would train."""
    rate = next((r.get("train_dcm_samples_per_s") for r in scaling if r["joints"] == 40), None)
    train_time = (
        f"; at the {rate:,.0f} samples/s measured below, 140 epochs of 18,000 samples take "
        f"{140 * 18_000 / rate / 60:.0f} min"
        if rate
        else ""
    )
    return (
        "a 40-joint model accurate enough to steer them needs the paper's curriculum (140 epochs "
        f"on the 40-joint chain alone, after pretraining on shorter chains{train_time}) — far beyond "
        "the bench's ten minutes, so a short-trained model would only measure the short training. "
        "Their cost is measured "
        f"all the same (an untrained model of the same size, {targets} targets): "
        f"{cost['lm']:.1f} s per `lm` iteration (the model's Jacobian: one pass for all nine rows "
        f"through 40 recurrent steps) and {cost['gradient']:.2f} s per plain `gradient` "
        "iteration; see also the scaling table"
    )


def training_part(args: argparse.Namespace, skip: set[str]) -> list[dict[str, Any]]:
    """Section 3: the throughput rows, then (unless skipped) the torchrun rows (with ``processes``)."""
    log("training throughput, 20-joint chain")
    rows = train_throughput(20, "dcm,lstm,torch-lstm", args.train_seconds, args.threads, args.train_batch)
    for r in rows:
        log(f"  {r['cell']}: {r['samples_per_s']:,.0f} samples/s")
    if "ddp" not in skip:
        log(f"dcmik train in {args.ddp_processes} processes (torchrun), 20-joint chain")
        procs = [int(n) for n in args.ddp_processes.split(",") if n]
        # both ways to split: each process a batch of its own (DDP's scaling, the goal), and one global
        # batch cut over the processes (the same training as one process, its step shared)
        common = {"joints": 20, "seconds": args.ddp_seconds, "batch": args.train_batch, "threads": args.threads}
        ddp = [*ddp_measure(procs, **common, per_process=True), *ddp_measure(procs, **common)]
        for r in ddp:
            # the same model as the `dcm` throughput row; `processes` tells the two kinds of row apart
            rows.append({"cell": r["model"], **r})
            log(f"  {r['processes']} process(es), batch {r['batch_mode']}: {r['samples_per_s']:,.0f} samples/s")
    return rows


def parse_args(argv: list[str] | None) -> argparse.Namespace:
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
        help="comma list of sections to skip: startup,panda,ur5,latency,chain,training,ddp,scaling,jacobian_every,"
        "settings,profile",
    )
    ap.add_argument("--note", default="", help="free text recorded with the machine (e.g. 'CPU shared')")
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    began = time.perf_counter()
    ticks = cpu_ticks()
    keep_freed_memory()  # as `dcmik` does (dcmik_cli.application.allocator)
    torch.set_num_threads(args.threads)
    skip = {s for s in args.skip.split(",") if s}
    results: dict[str, Any] = {
        "machine": {**machine_info(args.threads), "note": args.note},
        "criterion": {
            "pos_err_max_arm_lengths": POS_TOL,
            "rot_err_max_rad": ROT_TOL,
            "check": "dcmik_cli.geometry.kinematics.pose_errors on dcmik's FK of every solver's q",
        },
        "targets": {"count": args.targets, "seed": TARGET_SEED, "sampler": "uniform within the joint limits"},
        "runs": args.runs,
        "run_budget_s": args.run_budget,
        "models": {},
        "ik": [],
        "skipped": [],
        "latency": [],
        "startup": [],
        "fk_check": {},
        "training": [],
        "scaling": [],
        "profiles": {},
    }

    if "startup" not in skip:  # first: fresh processes, before this one's work loads the machine
        results["startup"] = startup_rows(log=log, model=args.panda_model)
    panda = urdf_arm(PANDA_URDF, PANDA_EE)
    panda_run = panda_part(args, skip, panda, results) if "panda" not in skip else None
    ur5 = ur5_part(args, results) if "ur5" not in skip else None
    if "latency" not in skip:
        latency_part(panda_run, ur5, results)
    chain_skipped = chain_part(args, skip, results) if "chain" not in skip else []
    if "training" not in skip:
        results["training"] = training_part(args, skip)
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
    if chain_skipped:
        cost = results.get("chain40_learned_cost_s_per_iter")
        reason = chain_skip_reason(cost, args.targets, results["scaling"]) if cost else "no model given"
        results["skipped"] += skipped_rows("chain40", chain_skipped, reason)
    results["goals"] = goals(results)
    # profiles: always the learned solver and training (where the time goes), and whatever misses a goal
    if panda_run is not None and panda_run.model is not None and "profile" not in skip:
        for name in ("dcmik-lm", "dcmik-gradient"):
            config = PANDA_SETTINGS[name]
            log(f"profiling {name}")
            model = panda_run.model if needs_model(config.method) else None
            results["profiles"].setdefault("solvers", []).append(
                profile_solver(panda_run.arm, panda_run.targets[:250], config, model)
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
            k: _settings(v)
            for k, v in {**PANDA_SETTINGS, **DEFAULT_SETTINGS, **tight_settings(panda, PANDA_SETTINGS)}.items()
        },
        **(
            {
                "ur5": {
                    k: _settings(v)
                    for k, v in {**UR5_SETTINGS, **DEFAULT_SETTINGS, **tight_settings(ur5, UR5_SETTINGS)}.items()
                }
            }
            if ur5 is not None
            else {}
        ),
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
