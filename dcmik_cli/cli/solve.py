"""``dcmik solve``: inverse kinematics of many target poses through a learned forward model."""

from __future__ import annotations

import contextlib
from dataclasses import replace
from pathlib import Path
from typing import Annotated

import numpy as np
import torch
import typer
from rich.table import Table

from dcmik_cli import distributed
from dcmik_cli.arms import Arm, build_arm
from dcmik_cli.cli.common import ThreadsOption, console, fail, parse_device, progress, set_threads, summary_table
from dcmik_cli.cli.measured import dataset_arm, open_plant, plant_meta, plant_rows, pose_source_for, random_targets
from dcmik_cli.io import check_output, command_files
from dcmik_cli.solutions import (
    check_solution_path,
    read_start,
    solution_meta,
    solution_outputs,
    write_solutions,
    write_trace,
)
from dcmik_cli.solvers import SOLVERS, SolveConfig, SolveResult, largest_joint_step, parse_lock, solve_sequence
from dcmik_cli.solvers import solve as solve_batch
from dcmik_cli.targets import Targets, read_targets, targets_from_poses
from dcmik_cli.units import DEFAULT_POS_TOL_M

TARGET_STREAM = 0x7A5  # --random targets use their own random stream, apart from the solver's restarts


@command_files(
    inputs=["model", "targets", "start", "urdf", "data", "plant"],
    outputs=[("out", "--out", solution_outputs), "trace"],  # a .json solution: its NAME.meta.json too
)
def solve(
    out: Annotated[
        Path, typer.Option("--out", help="solution file: .parquet (full), .csv or .json (joints by name, metres)")
    ],
    model: Annotated[Path | None, typer.Option("--model", help="model checkpoint (.pt)")] = None,
    targets: Annotated[
        Path | None,
        typer.Option(
            "--targets",
            help="CSV or Parquet: columns x,y,z [qx,qy,qz,qw | roll,pitch,yaw] in metres, or a 9-wide 'pose' column",
        ),
    ] = None,
    pose: Annotated[
        list[str] | None,
        typer.Option("--pose", help="one target X,Y,Z[,QX,QY,QZ,QW] in metres (arm lengths for chains); repeatable"),
    ] = None,
    position_only: Annotated[
        bool, typer.Option("--position-only", help="ignore orientation in the solve and in success")
    ] = False,
    sequential: Annotated[
        bool,
        typer.Option("--sequential", help="solve the targets in order, each from the previous solution (a path)"),
    ] = False,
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
    damping: Annotated[
        float, typer.Option("--damping", help="lm / exact / fd: initial damping λ; gradient: the metric's ε")
    ] = 1e-2,
    step_cap: Annotated[
        float, typer.Option("--step-cap", help="gradient: largest move of a joint per iteration, share of its range")
    ] = 0.05,
    lock: Annotated[str | None, typer.Option("--lock", help="joint indices J,... that keep their start value")] = None,
    restarts: Annotated[int, typer.Option("--restarts", help="extra random starts per target; the best is kept")] = 0,
    start: Annotated[
        Path | None,
        typer.Option(
            "--start",
            help="start joints (radians; metres for prismatic): any solution file, a CSV or JSON with one column per "
            "joint name, or a Parquet 'q' column; one row per target, or one for all",
        ),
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
    lazy_restarts: Annotated[
        bool, typer.Option("--lazy-restarts", help="restart rows wait until the first start stalls (fewer plant rows)")
    ] = False,
    inner_steps: Annotated[
        int, typer.Option("--inner-steps", help="lm / gradient with feedback: model-only steps per measured pose")
    ] = 1,
    jacobian_every: Annotated[
        int, typer.Option("--jacobian-every", help="lm: fresh model Jacobian every K accepted steps (Broyden between)")
    ] = 1,
    pos_tol: Annotated[
        float | None,
        typer.Option("--pos-tol", help="success: position error in arm lengths (instead of --pos-tol-m)"),
    ] = None,
    pos_tol_m: Annotated[
        float | None,
        typer.Option(
            "--pos-tol-m",
            help=f"success: position error in metres (default {DEFAULT_POS_TOL_M:g} = 1 mm; chains: arm lengths)",
        ),
    ] = None,
    rot_tol: Annotated[float, typer.Option("--rot-tol", help="success: orientation error (rad)")] = 0.01,
    chain: Annotated[
        int | None, typer.Option("--chain", help="exact only: solve for this chain instead of a model's arm")
    ] = None,
    urdf: Annotated[
        str | None, typer.Option("--urdf", help="exact only: solve for this URDF arm instead of a model's")
    ] = None,
    ee_link: Annotated[str | None, typer.Option("--ee-link", help="with --urdf: end-effector link")] = None,
    base_link: Annotated[str | None, typer.Option("--base-link", help="with --urdf: base link")] = None,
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
    """Solve target poses (a file, --pose flags or random ones) and write the solutions with their errors."""
    # --- check everything before any work or output ---
    given = [name for name, value in (("--targets FILE", targets), ("--pose", pose), ("--random N", random)) if value]
    if len(given) != 1:
        fail("give exactly one of --targets FILE, --pose X,Y,Z[,QX,QY,QZ,QW] (repeatable) and --random N")
    if random is not None and random < 1:
        fail(f"--random must be at least 1, got {random}")
    if trace_q and trace is None:
        fail("--trace-q needs --trace FILE")
    if trace is not None and trace.suffix.lower() != ".parquet":
        fail(f"--trace {trace}: a trace is a .parquet file")
    if trace is not None and trace.resolve() == out.resolve():
        fail("--trace and --out name the same file")
    check_solution_path(out)
    inputs = {"--model": model, "--targets": targets, "--start": start, "--urdf": urdf}
    for written in solution_outputs(out):  # a .json's metadata file beside it too
        check_output(written, "--out", inputs)
    if trace is not None:
        check_output(trace, "--trace", {**inputs, "--out": out})
    if pos_tol is not None and pos_tol_m is not None:
        fail("give --pos-tol (arm lengths) or --pos-tol-m (metres), not both")
    if pos_tol is None and pos_tol_m is None:  # 1 mm, whatever the arm's length (1e-3 arm lengths of a chain)
        pos_tol_m = DEFAULT_POS_TOL_M
    explicit_arm = chain is not None or urdf is not None or data is not None
    if explicit_arm:
        if method in SOLVERS and SOLVERS[method].needs_model:
            fail(f"--chain / --urdf name the arm of a solver without a model; --method {method} uses --model's")
        if model is not None:
            fail("give either --model or --chain / --urdf, not both")
    elif model is None:
        fail("--model is required (or --chain N / --urdf PATH with --method exact)")
    if (ee_link is not None or base_link is not None) and urdf is None:
        fail("--ee-link and --base-link apply to --urdf only")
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
        step_cap=step_cap,
        restarts=restarts,
        pos_tol=1e-3 if pos_tol is None else pos_tol,
        rot_tol=rot_tol,
        seed=seed,
        trace=trace is not None,
        trace_q=trace_q,
        rot_weight=rot_weight,
        metric_every=metric_every,
        patience=patience,
        lazy_restarts=lazy_restarts,
        inner_steps=inner_steps,
        jacobian_every=jacobian_every,
    )

    with distributed.ranks():  # rank 0 says an error; the others exit quietly
        dev = distributed.init_from_env(dev)
        done = _solve_and_write(
            out,
            model,
            targets,
            pose,
            random,
            position_only,
            sequential,
            pos_tol_m,
            start,
            trace,
            lock,
            chain,
            urdf,
            ee_link,
            base_link,
            seed,
            config,
            explicit_arm,
            dev,
            plant,
            plant_ee_link,
            data,
        )
    if done is not None:
        _summary(*done)


def _solve_and_write(
    out: Path,
    model: Path | None,
    targets: Path | None,
    pose: list[str] | None,
    random: int | None,
    position_only: bool,
    sequential: bool,
    pos_tol_m: float | None,
    start: Path | None,
    trace: Path | None,
    lock: str | None,
    chain: int | None,
    urdf: str | None,
    ee_link: str | None,
    base_link: str | None,
    seed: int,
    config: SolveConfig,
    explicit_arm: bool,
    dev: torch.device,
    plant: str | None,
    plant_ee_link: str | None,
    data: Path | None,
) -> tuple[Path, Arm, SolveConfig, SolveResult, bool, str] | None:
    """Load, solve (this process's share of the targets under torchrun) and write; rank 0 returns
    what the summary shows, the other ranks ``None``."""
    net = None
    if explicit_arm:
        arm = build_arm(chain, urdf, ee_link, base_link) if data is None else dataset_arm(data)
    else:
        from dcmik_cli.checkpoint import load_checkpoint

        assert model is not None
        checkpoint = load_checkpoint(model, device=dev)
        arm, net = checkpoint.arm, checkpoint.model
    # plants and measured arms (issue 11): refused before any work
    pose_source, judged_on = pose_source_for(arm, config.method, config, net, open_plant(plant, plant_ee_link, arm))
    target_queries = 0
    if targets is not None:
        goal = read_targets(targets, arm)
    elif pose:
        goal = targets_from_poses(arm, pose)
    else:
        n = int(random or 0)
        _, poses = random_targets(arm, n, np.random.default_rng([seed, TARGET_STREAM]), pose_source)
        target_queries = getattr(pose_source, "queries", 0)
        goal = Targets(pose=poses, position_only=np.zeros(n, dtype=bool), source=f"{n} random poses")
    only = np.ones(len(goal), dtype=bool) if position_only else goal.position_only
    if only.any() and not only.all():
        fail("the targets mix positions with full poses; give every target an orientation, or use --position-only")
    config = replace(
        config,
        lock=parse_lock(lock, arm.dof),
        position_only=bool(only.all()),
        pos_tol=config.pos_tol if pos_tol_m is None else pos_tol_m / arm.scale,
    )
    q0 = read_start(start, arm, 1 if sequential else len(goal)) if start is not None else None
    if distributed.world_size() > 1:
        if sequential:
            fail("--sequential solves one target after the other: run it in one process, without torchrun")
        if len(goal) < distributed.world_size():
            fail(f"{len(goal)} targets for {distributed.world_size()} processes: give at least one per process")
    part = distributed.shard(len(goal))
    main = distributed.is_main()

    # --- solve ---
    label = SOLVERS[config.method].label(config)
    with progress() if main else contextlib.nullcontext() as bar:
        if sequential:
            task = bar.add_task(f"solve {arm.name} {label} in order", total=len(goal), status="")
            result = solve_sequence(
                arm,
                torch.from_numpy(goal.pose),
                config,
                model=net,
                start=None if q0 is None else torch.from_numpy(q0),
                device=dev,
                on_target=lambda i: bar.update(task, completed=i, status=f"target {i:,} of {len(goal):,}"),
                pose_source=pose_source,
            )
        else:
            task = bar.add_task(f"solve {arm.name} {label}", total=config.iterations, status="") if main else 0

            def on_iteration(tau: int, active: int) -> None:
                bar.update(task, completed=tau, status=f"{active:,} rows searching")

            result = solve_batch(
                arm,
                torch.from_numpy(goal.pose[part]),
                config,
                model=net,
                start=None if q0 is None else torch.from_numpy(q0 if len(q0) == 1 else q0[part]),
                device=dev,
                on_iteration=on_iteration if main else None,
                first_target=part.start,
                pose_source=pose_source,
            )
            result = distributed.gather_result(result)
    if result is None:  # not rank 0: rank 0 writes the answer of every process
        return None
    meta = solution_meta(
        arm,
        config,
        result,
        str(model) if model is not None else None,
        {
            "targets_source": str(targets) if targets is not None else goal.source,
            "device": str(dev),
            "processes": distributed.world_size(),
            "sequential": sequential,
            "arm_length_m": arm.scale,
            "units": UNITS,
            **plant_meta(plant, judged_on, result, target_queries),
        },
    )
    if trace is not None:  # first: a failing trace must not have replaced --out already
        write_trace(trace, result, meta)
    write_solutions(out, goal.pose, result, meta, arm=arm, position_only=only, target_given=goal.given)

    return out, arm, config, result, sequential, judged_on


def _summary(out: Path, arm: Arm, config: SolveConfig, result: SolveResult, sequential: bool, judged_on: str) -> None:
    """The summary table, and every joint value for a few targets."""
    label = SOLVERS[config.method].label(config)
    n = len(result.q)
    metres = arm.unit == "m"
    rows: list[tuple[str, object]] = [
        ("arm", arm.name),
        ("method", label),
        ("targets", n),
        ("starts per target", config.restarts + 1),
        ("success", f"{100 * result.success_rate:.1f} %"),
    ]
    if metres:
        rows += [
            ("pos err median (mm)", f"{1e3 * arm.scale * np.median(result.pos_err):.3g}"),
            ("pos err p95 (mm)", f"{1e3 * arm.scale * np.percentile(result.pos_err, 95):.3g}"),
        ]
    else:
        rows += [
            ("pos err median", f"{np.median(result.pos_err):.3g}"),
            ("pos err p95", f"{np.percentile(result.pos_err, 95):.3g}"),
        ]
    if not config.position_only:
        rows += [
            ("rot err median (rad)", f"{np.median(result.rot_err):.3g}"),
            ("rot err p95 (rad)", f"{np.percentile(result.rot_err, 95):.3g}"),
        ]
    rows += [("iterations median", f"{np.median(result.iterations):g}"), *plant_rows(judged_on, result)]
    if sequential:
        rows += [("largest joint step (rad)", f"{largest_joint_step(result.q):.3g}")]
    rows += [("seconds", result.seconds), ("targets/s", f"{result.targets_per_s:,.1f}")]
    console.print(summary_table(f"solutions {out}", rows))
    if n <= JOINTS_SHOWN:
        for table in joint_tables(arm, result.q, console.width):
            console.print(table)


JOINTS_SHOWN = 10  # up to this many targets, the summary lists every joint value
UNITS = {
    "q": "rad (m for prismatic joints)",
    "target, pose": "9-vector: position / arm length, z axis, x axis (docs/design.md §1.3)",
    "target_m, pose_m": "m (arm lengths for chains)",
    "target_quat, quat": "x, y, z, w",
    "pos_err": "arm lengths",
    "pos_err_m": "m",
    "rot_err": "rad",
}


def _joint_cells(arm: Arm, q: np.ndarray) -> list[list[str]]:
    """The text of every joint value ``q (N, dof)``: one list per joint, one string per target."""
    cells = []
    for j, unit in enumerate(arm.joint_units):
        if unit == "m":
            cells.append([f"{v:+.4f} m" for v in q[:, j]])
        else:
            cells.append([f"{v:+.4f} rad {np.degrees(v):+8.2f}°" for v in q[:, j]])
    return cells


def joint_tables(arm: Arm, q: np.ndarray, width: int) -> list[Table]:
    """Every joint value of every solution ``q (N, dof)``, in radians and degrees (metres for prismatic
    joints), as tables of as many targets side by side as fit ``width`` columns.

    One table of ten targets is wider than a terminal: rich would then cut the joint names and break
    every value over three lines, so the targets are split over several tables instead.
    """
    cells = _joint_cells(arm, q)
    name_width = max(len("joint"), *(len(name) for name in arm.joint_names)) + 3  # padding and border
    cell_width = max(len(f"target {len(q) - 1}"), *(len(c) for row in cells for c in row)) + 3
    per_table = max(1, (width - 1 - name_width) // cell_width)
    tables = []
    for first in range(0, len(q), per_table):
        last = min(len(q), first + per_table)
        title = "joint values" if per_table >= len(q) else f"joint values, targets {first}-{last - 1}"
        table = Table(title=title, title_justify="left")
        table.add_column("joint", style="bold", no_wrap=True)
        for i in range(first, last):
            table.add_column(f"target {i}", justify="right", no_wrap=True)
        for name, row in zip(arm.joint_names, cells, strict=True):
            table.add_row(name, *row[first:last])
        tables.append(table)
    return tables
