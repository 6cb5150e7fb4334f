"""``dcmik train``: fit a recurrent forward model (docs/design.md §5) to a gen-data file.

Under ``torchrun --nproc-per-node N -m dcmik_cli train ...`` every process trains its share of each
global batch (``--batch-size`` per process, ``× N`` in all); rank 0 alone prints the progress bar and
the summary and writes the checkpoint, and an error that every rank meets is printed once, by rank 0.
"""

from __future__ import annotations

import contextlib
import signal
from pathlib import Path
from typing import Annotated, Any

import typer

from dcmik_cli.cli.common import (
    ThreadsOption,
    console,
    err_console,
    parse_device,
    progress,
    set_threads,
    setting_options,
    summary_table,
    validation_rows,
)
from dcmik_cli.geometry.units import pose_error_text
from dcmik_cli.io import check_output, command_files
from dcmik_cli.learning import distributed
from dcmik_cli.learning.training import TrainConfig, TrainingInterrupted, train_model


@command_files(inputs=["data", "init_from", "prior"], outputs=["out"])
@setting_options(TrainConfig)  # --cell, --epochs, ...: one option per TrainConfig field (dcmik_cli.settings)
def train(
    data: Annotated[Path, typer.Option("--data", help="gen-data Parquet file")],
    out: Annotated[Path, typer.Option("--out", help="output model checkpoint (.pt)")],
    settings: dict[str, Any] | None = None,  # the options made from TrainConfig's fields (setting_options)
    device: Annotated[str, typer.Option("--device", help="cpu or cuda")] = "cpu",
    threads: int = ThreadsOption,
    resume: Annotated[
        bool,
        typer.Option("--resume", help="continue the run saved in --out, with its settings (--epochs may extend it)"),
    ] = False,
) -> None:
    """Train the forward model q -> pose; the checkpoint is saved after every epoch."""
    settings = dict(settings or {})
    with distributed.ranks():  # bad input and divergence reach every rank alike: rank 0 says it
        inputs = {"--data": data, "--init-from": settings["init_from"], "--prior": settings["prior"]}
        check_output(out, "--out", inputs)  # before any work
        dev = parse_device(device)
        set_threads(threads)
        config = TrainConfig(**settings)
        dev = distributed.init_from_env(dev)
        _train(data, out, config, dev, resume)


def epoch_line(arm: Any, rec: dict[str, Any], total: int) -> str:
    """One plain line per epoch for logs: epoch, loss, validation error (mm and degrees), seconds."""
    error = pose_error_text(arm, rec)
    return (
        f"epoch {rec['epoch']}/{total}  loss {rec['train_loss']:.4g}  val "
        + (error if error is not None else f"MSE {rec['val_mse']:.4g}")
        + f"  (MSE {rec['val_mse']:.3g})"
        + (f"  score {rec['val_score']:.4g} mm+mrad" if "val_score" in rec else "")
        + f"  {rec['seconds']:.1f} s"
    )


def _residual_rows(result: Any) -> list[tuple[str, Any]]:
    """A residual's: stopped on the held-out mm + mrad (best weights kept), pulled toward its start (λ = K / n)."""
    from dcmik_cli.learning.stopping import shrink_line, stop_line

    rows = [] if result.early_stopping is None else [("early stopping", stop_line(result.early_stopping))]
    return rows + ([] if result.shrinkage is None else [("shrinkage", shrink_line(result.shrinkage))])


def _train(data: Path, out: Path, config: TrainConfig, dev: Any, resume: bool) -> None:
    main = distributed.is_main()
    bar = progress()
    state: dict[str, Any] = {}

    def on_start(run: Any) -> None:
        total = run.config.total_epochs
        state.update(total=total, epoch=run.start_epoch, arm=run.arm)
        name = f"train {run.arm.name} {run.model.config.cell}"
        state["task"] = bar.add_task(name, total=total, completed=min(run.start_epoch, total), status="")
        if resume:
            console.print(f"resuming {out} after epoch {run.start_epoch} of {total}")

    def on_batch(step: int, steps: int, loss: float) -> None:
        bar.update(state["task"], status=f"epoch {state['epoch'] + 1}: batch {step}/{steps} loss {loss:.3g}")

    def on_epoch(rec: dict[str, Any]) -> None:
        state["epoch"] = rec["epoch"]
        if not console.is_terminal:  # a log file or a pipe: the bar shows only at the end, so one line per epoch
            console.print(epoch_line(state["arm"], rec, state["total"]), markup=False, highlight=False)
        bar.update(
            state["task"],
            completed=rec["epoch"],
            status=(
                f"epoch {rec['epoch']}/{state['total']} loss {rec['train_loss']:.3g} "
                f"val MSE {rec['val_mse']:.3g} lr {rec['lr']:.2g} {rec['samples_per_s']:,.0f} samples/s"
            ),
        )

    try:
        with bar if main else contextlib.nullcontext():
            result = train_model(
                data,
                out,
                config,
                device=dev,
                resume=resume,
                on_start=on_start if main else None,
                on_epoch=on_epoch if main else None,
                on_batch=on_batch if main else None,
            )
    except TrainingInterrupted as exc:
        # 128 + the signal, as every other command: 143 for SIGTERM (the CLI's handler raised Interrupted)
        status = 128 + int(getattr(exc.__context__, "signum", signal.SIGINT))
        if not main:
            raise SystemExit(status) from None
        if exc.epoch:
            err_console.print(
                f"interrupted: saved epoch {exc.epoch} to {exc.path}; continue with --resume", markup=False
            )
        else:
            err_console.print("interrupted before the first epoch finished; nothing saved", markup=False)
        raise SystemExit(status) from None

    if not main:
        return
    hist = result.history
    new = hist[result.start_epoch :]
    rows: list[tuple[str, Any]] = [
        ("arm", result.arm.name),
        ("cell", result.model.config.describe()),
        ("parameters", result.model.parameter_count()),
        ("schedule", result.config.schedule),
        ("train / val rows", f"{result.train_rows:,} / {result.val_rows:,}"),
    ]
    if result.processes > 1 or result.global_batch != result.config.batch_size:
        rows.append(
            (
                "batch",
                f"{result.config.batch_size} per process × {result.processes} = {result.global_batch} global",
            )
        )
    rows += [("epochs", len(hist))]
    if hist:
        best = min(hist, key=lambda r: r["val_mse"])
        stopping = result.early_stopping or {}
        kept = stopping.get("best_epoch")
        if kept == 0 and stopping.get("prior_errors"):  # no epoch beat the prior: it is what was saved
            rows += validation_rows(result.arm, stopping["prior_errors"], "val (the prior alone, kept)")
        else:
            kept = kept or len(hist)  # the weights saved
            rows += validation_rows(
                result.arm, hist[kept - 1], "val" if kept == len(hist) else f"val (epoch {kept}, kept)"
            )
        rows += [
            ("final train loss (normalised)", hist[-1]["train_loss"]),
            ("final val pose MSE", hist[-1]["val_mse"]),
            ("best val pose MSE", f"{best['val_mse']:.4g} (epoch {best['epoch']})"),
        ]
    rows += _residual_rows(result)
    if new:
        rows += [
            ("seconds", result.seconds),
            ("samples/s", f"{sum(r['samples_per_s'] for r in new) / len(new):,.0f}"),
        ]
    rows.append(("model", str(out)))
    console.print(summary_table(f"model {out}", rows))
