"""``dcmik eval``: the paper's convergence experiment, every solver side by side, with figures.

Several ``--model``s are kept apart by their file (two cells of one arm are two models): each has a
label ``arm (cell, file)`` in the table, the combined plot and ``metrics.json``, and its own folder
named after the file's stem, de-duplicated (:func:`dcmik_cli.application.report.model_keys`).
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer
from rich.table import Table

from dcmik_cli.application.evaluation import EvalConfig
from dcmik_cli.cli.common import (
    DeviceOption,
    ThreadsOption,
    console,
    fail,
    parse_device,
    plant_help,
    set_threads,
    setting_options,
)
from dcmik_cli.geometry.units import pose_error_text
from dcmik_cli.io import command_files
from dcmik_cli.learning import distributed
from dcmik_cli.solving.plants.base import PlantConfig
from dcmik_cli.solving.tool import TOOL_HELP, parse_tool

if TYPE_CHECKING:
    from dcmik_cli.application.evaluation import EvalOutcome


def _table(outcomes: list[EvalOutcome]) -> Table:
    from dcmik_cli.application.report import summary_cells

    table = Table(title="dcmik eval", title_justify="left")
    for col in ("model", "solver", "success", "pos err med", "pos err p95", "rot err med", "iters med", "seconds"):
        table.add_column(col, justify="left" if col in ("model", "solver") else "right")
    for o in outcomes:
        for name, m in o.metrics["methods"].items():
            table.add_row(o.metrics.get("label", o.metrics["arm"]), name, *summary_cells(m))
    return table


@command_files(inputs=["model", "plant"], folders=["out"])
@setting_options(EvalConfig)  # --targets, --iterations, --methods, ...: one option per EvalConfig field
@setting_options(PlantConfig, into="plant_settings")  # --plant-timeout
def eval_command(
    model: list[Path] = typer.Option(..., "--model", help="checkpoint; repeat to compare models, kept apart by file"),
    out: Path = typer.Option(..., "--out", help="output folder"),
    settings: dict[str, Any] | None = None,  # the options made from EvalConfig's fields (setting_options)
    plant_settings: dict[str, Any] | None = None,  # PlantConfig's
    device: str = DeviceOption,
    threads: int = ThreadsOption,
    # plants
    plant: str | None = typer.Option(None, "--plant", help=plant_help("judge on")),
    plant_ee_link: str | None = typer.Option(None, "--plant-ee-link", help="with --plant PATH.urdf: its end effector"),
    tool: str | None = typer.Option(None, "--tool", help=TOOL_HELP + "; targets and errors are the tool's"),
) -> None:
    """Solve the same reachable targets with every solver; write metrics.json, figures and report.md."""
    # Imported here so that `dcmik --help` and the other commands start without matplotlib.
    from dcmik_cli.application.report import write_combined

    config = EvalConfig(**(settings or {}))  # validates the settings before anything is loaded
    timeout = PlantConfig(**(plant_settings or {})).plant_timeout
    if out.exists() and not out.is_dir():  # found before the work, not at the end
        fail(f"--out {out} is a file; eval writes a folder")
    tool_frame = parse_tool(tool)
    dev = parse_device(device)
    set_threads(threads)
    with distributed.ranks():  # rank 0 says an error; the others exit quietly
        dev = distributed.init_from_env(dev)
        outcomes = _evaluate_all(model, out, config, dev, plant, plant_ee_link, tool_frame, timeout)
    if outcomes is None:  # not rank 0
        return
    report = out / "report.md"
    if len(outcomes) > 1:
        report = write_combined(outcomes, out)["report"]
    console.print(_table(outcomes))
    for o in outcomes:  # the model's own error, in mm and degrees: what its solves can be trusted to
        error = pose_error_text(o.arm, o.metrics, prefix="forward_")
        if error is not None:
            samples = o.metrics.get("forward_samples")
            console.print(
                f"{o.metrics.get('label', o.metrics['arm'])}: forward error on {samples:,} fresh samples {error}"
            )
    console.print(f"report: {report}")


def _evaluate_all(
    model: list[Path],
    out: Path,
    config: Any,
    dev: Any,
    plant: str | None,
    plant_ee_link: str | None,
    tool: Any = None,
    plant_timeout: float | None = None,
) -> list[EvalOutcome] | None:
    """Every model evaluated and written (rank 0 writes; the other ranks of a torchrun job get ``None``)."""
    from dcmik_cli.application.evaluation import evaluate
    from dcmik_cli.application.report import model_keys, write_outcome
    from dcmik_cli.application.service import open_plant
    from dcmik_cli.learning.checkpoint import load_checkpoint

    checkpoints = [load_checkpoint(path, device=dev) for path in model]  # all validated before any work
    plants = [open_plant(plant, plant_ee_link, c.arm, plant_timeout) for c in checkpoints]  # checked before any work
    if tool is not None:  # the tool frame's poses everywhere: the arm's, the model's and the plant's
        from dataclasses import replace

        from dcmik_cli.solving.tool import ToolModel, ToolSource, with_tool

        checkpoints = [
            replace(c, arm=with_tool(c.arm, tool), model=ToolModel(c.model, tool, c.arm.scale)) for c in checkpoints
        ]
        plants = [
            None if s is None else ToolSource(s, tool, c.arm.scale) for s, c in zip(plants, checkpoints, strict=True)
        ]
    keys = model_keys(model, [c.arm.name for c in checkpoints], [c.config.cell for c in checkpoints])
    outcomes = []
    for path, ckpt, source, (label, folder) in zip(model, checkpoints, plants, keys, strict=True):
        with console.status(f"evaluating {label} ({path})") if distributed.is_main() else contextlib.nullcontext():
            outcome = evaluate(ckpt, config, device=dev, model_path=str(path), plant=source)
        if outcome is None:
            continue
        outcome.metrics["label"] = label
        outcome.metrics["tool"] = None if tool is None else tool.to_json()
        outcome.metrics["folder"] = "." if len(model) == 1 else folder
        write_outcome(outcome, out if len(model) == 1 else out / folder)
        outcomes.append(outcome)
    return outcomes if distributed.is_main() else None
