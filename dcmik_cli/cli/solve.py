"""``dcmik solve``: inverse kinematics of many target poses through a learned forward model."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Annotated

import numpy as np
import torch
import typer

from dcmik_cli.arms import build_arm
from dcmik_cli.cli.common import ThreadsOption, console, fail, parse_device, progress, set_threads, summary_table
from dcmik_cli.cli.measured import dataset_arm, open_plant, plant_meta, plant_rows, pose_source_for, random_targets
from dcmik_cli.solutions import read_start, read_targets, solution_meta, write_solutions, write_trace
from dcmik_cli.solvers import SOLVERS, SolveConfig, parse_lock
from dcmik_cli.solvers import solve as solve_batch

TARGET_STREAM = 0x7A5  # --random targets use their own random stream, apart from the solver's restarts


def solve(
    out: Annotated[Path, typer.Option("--out", help="output solution Parquet file")],
    model: Annotated[Path | None, typer.Option("--model", help="model checkpoint (.pt)")] = None,
    targets: Annotated[
        Path | None, typer.Option("--targets", help="Parquet file with a 9-wide 'pose' column")
    ] = None,
    random: Annotated[
        int | None, typer.Option("--random", help="solve the poses of N uniform random joint vectors")
    ] = None,
    method: Annotated[str, typer.Option("--method", help="the solver (filled in from the registry)")] = "gradient",
    iterations: Annotated[int, typer.Option("--iterations", help="iterations per target")] = 500,
    eta: Annotated[float, typer.Option("--eta", help="gradient: step size η")] = 0.2,
    momentum: Annotated[float, typer.Option("--momentum", help="gradient: momentum μ")] = 0.5,
    feedback: Annotated[
        bool, typer.Option("--feedback/--no-feedback", help="correct the desired output with the true pose")
    ] = True,
    gamma_pos: Annotated[float, typer.Option("--gamma-pos", help="feedback weight γ of the position")] = 1.0,
    gamma_rot: Annotated[float, typer.Option("--gamma-rot", help="feedback weight γ of the orientation")] = 1.0,
    damping: Annotated[float, typer.Option("--damping", help="lm / exact: initial damping λ")] = 1e-2,
    lock: Annotated[
        str | None, typer.Option("--lock", help="joint indices J,... that keep their start value")
    ] = None,
    restarts: Annotated[
        int, typer.Option("--restarts", help="extra random starts per target; the best is kept")
    ] = 0,
    start: Annotated[
        Path | None, typer.Option("--start", help="Parquet 'q' column: one start per target, or one row")
    ] = None,
    trace: Annotated[
        Path | None, typer.Option("--trace", help="write errors per iteration and target to this Parquet")
    ] = None,
    trace_q: Annotated[bool, typer.Option("--trace-q", help="also trace the joint values")] = False,
    metric_every: Annotated[
        int, typer.Option("--metric-every", help="gradient: refresh the loss metric every K iterations; 0 = plain loss")
    ] = 10,
    rot_weight: Annotated[
        float, typer.Option("--rot-weight", help="weight of the orientation rows against the position rows")
    ] = 0.5,
    patience: Annotated[
        int, typer.Option("--patience", help="restart rows begin anew after K iterations without progress; 0: never")
    ] = 10,
    pos_tol: Annotated[float, typer.Option("--pos-tol", help="success: position error (arm lengths)")] = 1e-3,
    rot_tol: Annotated[float, typer.Option("--rot-tol", help="success: orientation error (rad)")] = 0.01,
    chain: Annotated[
        int | None, typer.Option("--chain", help="exact only: solve for this chain instead of a model's arm")
    ] = None,
    urdf: Annotated[
        str | None, typer.Option("--urdf", help="exact only: solve for this URDF arm instead of a model's")
    ] = None,
    ee_link: Annotated[str | None, typer.Option("--ee-link", help="with --urdf: end-effector link")] = None,
    seed: Annotated[int, typer.Option("--seed", help="random seed (targets, restarts)")] = 0,
    device: Annotated[str, typer.Option("--device", help="cpu or cuda")] = "cpu",
    threads: int = ThreadsOption,
    # plants and measured arms (issue 11)
    plant: Annotated[
        str | None, typer.Option("--plant", help="measured poses from PATH.urdf (PyBullet) or FILE.py:FUNCTION")
    ] = None,
    plant_ee_link: Annotated[
        str | None, typer.Option("--plant-ee-link", help="with --plant PATH.urdf: its end-effector link")
    ] = None,
    data: Annotated[
        Path | None, typer.Option("--data", help="methods without a model: the arm of this (measured) dataset")
    ] = None,
) -> None:
    """Solve target poses (a file or random ones) and write the solutions with their true errors."""
    # --- check everything before any work or output ---
    if (targets is None) == (random is None):
        fail("give exactly one of --targets FILE and --random N")
    if random is not None and random < 1:
        fail(f"--random must be at least 1, got {random}")
    if trace_q and trace is None:
        fail("--trace-q needs --trace FILE")
    explicit_arm = chain is not None or urdf is not None or data is not None
    if explicit_arm:
        if method in SOLVERS and SOLVERS[method].needs_model:
            fail(f"--chain / --urdf name the arm of a solver without a model; --method {method} uses --model's")
        if model is not None:
            fail("give either --model or --chain / --urdf, not both")
    elif model is None:
        fail("--model is required (or --chain N / --urdf PATH with --method exact)")
    if ee_link is not None and urdf is None:
        fail("--ee-link applies to --urdf only")
    dev = parse_device(device)
    set_threads(threads)
    config = SolveConfig(  # validates the settings before anything is loaded
        method=method,
        iterations=iterations,
        eta=eta,
        momentum=momentum,
        feedback=feedback,
        gamma_pos=gamma_pos,
        gamma_rot=gamma_rot,
        damping=damping,
        restarts=restarts,
        pos_tol=pos_tol,
        rot_tol=rot_tol,
        seed=seed,
        trace=trace is not None,
        trace_q=trace_q,
        rot_weight=rot_weight,
        metric_every=metric_every,
        patience=patience,
    )

    net = None
    if explicit_arm:
        arm = build_arm(chain, urdf, ee_link, None) if data is None else dataset_arm(data)
    else:
        from dcmik_cli.checkpoint import load_checkpoint

        assert model is not None
        checkpoint = load_checkpoint(model, device=dev)
        arm, net = checkpoint.arm, checkpoint.model
    config = replace(config, lock=parse_lock(lock, arm.dof))
    # --- plants and measured arms (issue 11): refused before any work ---
    pose_source, judged_on = pose_source_for(arm, method, config, net, open_plant(plant, plant_ee_link, arm))
    target_queries = 0
    if targets is not None:
        goal = read_targets(targets)
    else:
        _, goal = random_targets(arm, int(random or 0), np.random.default_rng([seed, TARGET_STREAM]), pose_source)
        target_queries = getattr(pose_source, "queries", 0)
    q0 = read_start(start, arm, len(goal)) if start is not None else None

    # --- solve ---
    source = f"{targets}" if targets is not None else f"{random} random poses"
    with progress() as bar:
        task = bar.add_task(f"solve {arm.name} {method}", total=iterations, status="")

        def on_iteration(tau: int, active: int) -> None:
            bar.update(task, completed=tau, status=f"{active:,} rows searching")

        result = solve_batch(
            arm,
            torch.from_numpy(goal),
            config,
            model=net,
            start=None if q0 is None else torch.from_numpy(q0),
            device=dev,
            on_iteration=on_iteration,
            pose_source=pose_source,
        )
    meta = solution_meta(
        arm,
        config,
        result,
        str(model) if model is not None else None,
        {"targets_source": source, "device": str(dev), **plant_meta(plant, judged_on, result, target_queries)},
    )
    write_solutions(out, goal, result, meta)
    if trace is not None:
        write_trace(trace, result, meta)

    n = len(result.q)
    console.print(
        summary_table(
            f"solutions {out}",
            [
                ("arm", arm.name),
                ("method", SOLVERS[method].label(config)),
                ("targets", n),
                ("starts per target", restarts + 1),
                ("success", f"{100 * result.success_rate:.1f} %"),
                ("pos err median", f"{np.median(result.pos_err):.3g}"),
                ("pos err p95", f"{np.percentile(result.pos_err, 95):.3g}"),
                ("rot err median (rad)", f"{np.median(result.rot_err):.3g}"),
                ("rot err p95 (rad)", f"{np.percentile(result.rot_err, 95):.3g}"),
                ("iterations median", f"{np.median(result.iterations):g}"),
                *plant_rows(judged_on, result),
                ("seconds", result.seconds),
                ("targets/s", f"{result.targets_per_s:,.1f}"),
            ],
        )
    )
