"""``dcmik solve``: inverse kinematics of many target poses through a learned forward model."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer
from rich.table import Table

from dcmik_cli.application.service import (
    ArmChoice,
    Progress,
    SolveOutcome,
    SolveRequest,
    TargetChoice,
    open_plant,
    open_rig,
    run_solve,
    with_tool_rig,
)
from dcmik_cli.cli.common import (
    ThreadsOption,
    console,
    err_console,
    fail,
    flag_of,
    parse_device,
    plant_help,
    progress,
    set_threads,
    setting_options,
    summary_table,
)
from dcmik_cli.cli.measured import plant_rows
from dcmik_cli.data.measurements import MoveLog, append_measurements, check_move_log
from dcmik_cli.errors import render
from dcmik_cli.geometry.arms import Arm
from dcmik_cli.geometry.units import DEFAULT_POS_TOL_M, pose9_to_metres
from dcmik_cli.io import check_output, command_files
from dcmik_cli.learning import distributed
from dcmik_cli.solving.plants.base import PlantConfig
from dcmik_cli.solving.solutions import check_solution_path, solution_outputs, write_solutions, write_trace
from dcmik_cli.solving.solvers import SOLVERS, SolveConfig, largest_joint_step
from dcmik_cli.solving.tool import TOOL_HELP, parse_tool


@command_files(
    inputs=["model", "targets", "start", "urdf", "data", "plant"],
    outputs=[("out", "--out", solution_outputs), "trace", "measurements_out"],  # a .json: its NAME.meta.json too
)
@setting_options(SolveConfig)  # --method, --iterations, ...: one option per SolveConfig field with a flag
@setting_options(PlantConfig, into="plant_settings")  # --plant-timeout
def solve(
    out: Annotated[
        Path, typer.Option("--out", help="solution file: .parquet (full), .csv or .json (joints by name, metres)")
    ],
    model: Annotated[
        Path | None, typer.Option("--model", help="model checkpoint (.pt) or exported model (.safetensors)")
    ] = None,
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
    settings: dict[str, Any] | None = None,  # the options made from SolveConfig's fields (setting_options)
    plant_settings: dict[str, Any] | None = None,  # PlantConfig's
    lock: Annotated[str | None, typer.Option("--lock", help="joint indices J,... that keep their start value")] = None,
    start: Annotated[
        Path | None,
        typer.Option(
            "--start",
            help="start joints (radians; metres for prismatic): any solution file, a CSV or JSON with one column per "
            "joint name, or a Parquet 'q' column; one row per target, or one for all (default: the middle of "
            "the limits, or near it where the arm is singular there)",
        ),
    ] = None,
    trace: Annotated[
        Path | None, typer.Option("--trace", help="write errors per iteration and target to this Parquet")
    ] = None,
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
    chain: Annotated[
        int | None, typer.Option("--chain", help="exact only: solve for this chain instead of a model's arm")
    ] = None,
    urdf: Annotated[
        str | None, typer.Option("--urdf", help="exact only: solve for this URDF arm instead of a model's")
    ] = None,
    ee_link: Annotated[str | None, typer.Option("--ee-link", help="with --urdf: end-effector link")] = None,
    base_link: Annotated[str | None, typer.Option("--base-link", help="with --urdf: base link")] = None,
    device: Annotated[str, typer.Option("--device", help="cpu or cuda")] = "cpu",
    threads: int = ThreadsOption,
    # plants and measured arms
    plant: Annotated[str | None, typer.Option("--plant", help=plant_help("measured poses from"))] = None,
    plant_ee_link: Annotated[
        str | None, typer.Option("--plant-ee-link", help="with --plant PATH.urdf: its end-effector link")
    ] = None,
    data: Annotated[
        Path | None, typer.Option("--data", help="methods without a model: the arm of this (measured) dataset")
    ] = None,
    tool: Annotated[str | None, typer.Option("--tool", help=TOOL_HELP + "; targets are the tool's poses")] = None,
    measurements_out: Annotated[
        Path | None,
        typer.Option(
            "--measurements-out",
            help="with --plant: append every move (joint values, measured pose) to this CSV measurement file, "
            "as calibrate --measurements and gen-data --measurements read it",
        ),
    ] = None,
) -> None:
    """Solve target poses (a file, --pose flags or random ones) and write the solutions with their errors."""
    # --- check everything before any work or output ---
    settings = dict(settings or {})
    plant_config = PlantConfig(**(plant_settings or {}))
    chosen = TargetChoice(targets=targets, pose=pose, random=random, seed=settings["seed"])
    chosen.check()
    if settings["trace_q"] and trace is None:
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
    if measurements_out is not None and plant is None:
        fail("--measurements-out records the moves of --plant: give --plant")
    if model is None and chain is None and urdf is None and data is None and plant is not None:
        from dcmik_cli.solving.plants import plant_arm

        if plant_arm(plant) is not None:  # a soft arm's spec: the arm of a model-free method (fd)
            data = Path(plant)
    arm_choice = ArmChoice(model=model, chain=chain, urdf=urdf, ee_link=ee_link, base_link=base_link, data=data)
    arm_choice.check(settings["method"])
    tool_frame = parse_tool(tool)
    dev = parse_device(device)
    set_threads(threads, lazy=True)  # torch's, when a step needs it; the plain exact solve's too
    config = SolveConfig(**settings, trace=trace is not None)  # validates the settings before anything is loaded
    request = SolveRequest(  # the tolerance too: 1 mm unless --pos-tol or --pos-tol-m (application.success_pos_tol)
        config=config,
        targets=chosen,
        start=start,
        position_only=position_only,
        lock=lock,
        pos_tol_m=pos_tol_m,
        sequential=sequential,
        pos_tol=pos_tol,
    )

    with distributed.ranks():  # rank 0 says an error; the others exit quietly
        dev = distributed.init_from_env(dev)
        rig = open_rig(arm_choice, dev)  # then its plant, which may take --plant-timeout seconds to import
        rig.plant, rig.plant_spec = open_plant(plant, plant_ee_link, rig.arm, plant_config.plant_timeout), plant
        rig = with_tool_rig(rig, tool_frame)  # --tool: the tool's poses
        if measurements_out is not None:  # every move of the plant, recorded (tool frames with --tool)
            if distributed.world_size() > 1:
                fail("--measurements-out records one process's moves: run it without torchrun")
            check_move_log(measurements_out, rig.arm.joint_names, "--measurements-out")
            rig = replace(rig, plant=MoveLog(rig.plant))
        bar = _Bar()
        try:  # the bar appears when the solve begins: an error before it leaves stdout empty
            outcome = run_solve(rig, request, dev, bar)
        finally:
            bar.close()
        if outcome is None:  # not rank 0: rank 0 writes the answer of every process
            return
        result, meta = outcome.result, outcome.meta
        meta["targets_source"] = render(meta["targets_source"], flag_of)  # "--pose X,Y,Z ...", as typed
        if trace is not None:  # first: a failing trace must not have replaced --out already
            write_trace(trace, result, meta)
        write_solutions(
            out,
            outcome.targets.pose,
            result,
            meta,
            arm=rig.arm,
            position_only=outcome.position_only,
            target_given=outcome.targets.given,
        )
        if measurements_out is not None:
            q_moved, pose_moved = rig.plant.rows(rig.arm.dof)
            append_measurements(measurements_out, rig.arm.joint_names, q_moved, *pose9_to_metres(rig.arm, pose_moved))
    _summary(out, outcome)


class _Bar(Progress):
    """The solve's progress as a rich bar, shown from the moment the solve begins (rank 0 only)."""

    def __init__(self) -> None:
        self.bar: Any = None
        self.task: Any = None

    def begin(self, description: str, total: int) -> None:
        self.bar = progress()
        self.bar.start()
        self.task = self.bar.add_task(description, total=total, status="")

    def update(self, done: int, status: str) -> None:
        self.bar.update(self.task, completed=done, status=status)

    def warn(self, message: str, category: type[Warning]) -> None:
        err_console.print(f"warning: {render(message, flag_of)}", markup=False)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def _summary(out: Path, outcome: SolveOutcome) -> None:
    """The summary table, and every joint value for a few targets."""
    arm, config, result, judged_on = outcome.rig.arm, outcome.config, outcome.result, outcome.judged_on
    sequential = bool(outcome.meta["sequential"])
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


def _joint_cells(arm: Arm, q: np.ndarray) -> list[list[str]]:
    """The text of every joint value ``q (N, dof)``: one list per joint, one string per target."""
    cells = []
    for j, unit in enumerate(arm.joint_units):
        if unit != "rad":  # metres of a prismatic joint, newtons of a soft arm's tendon
            cells.append([f"{v:+.4f} {unit}" for v in q[:, j]])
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
