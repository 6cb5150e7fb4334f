"""``dcmik gen-data``: a dataset of (joint values, pose) pairs for a chain, a URDF arm or a soft arm
(``--soft SPEC.json``: tendon tensions in newtons, tip poses from its Cosserat rod)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

from dcmik_cli.cli.common import console, fail, progress, setting_options, summary_table
from dcmik_cli.data.generate import GenDataConfig, generate_dataset
from dcmik_cli.geometry.arms import Arm, build_arm
from dcmik_cli.io import check_output, command_files


@command_files(inputs=["urdf", "measurements", "soft"], outputs=["out"])
@setting_options(GenDataConfig)
def gen_data(
    ctx: typer.Context,
    out: Path = typer.Option(..., "--out", help="output Parquet file"),
    chain: int | None = typer.Option(None, "--chain", help="universal-joint chain with N joints"),
    urdf: str | None = typer.Option(None, "--urdf", help="URDF file, or a path in PyBullet's data folder"),
    ee_link: str | None = typer.Option(
        None, "--ee-link", help="end-effector link (needed when the URDF has several end links)"
    ),
    base_link: str | None = typer.Option(None, "--base-link", help="base link (default: URDF root)"),
    soft: Path | None = typer.Option(
        None, "--soft", help="a soft arm's spec (JSON): tendon tensions in newtons, poses from its Cosserat rod"
    ),
    settings: dict[str, Any] | None = None,  # --samples, --seed: made from GenDataConfig's fields
    angle_scale: float = typer.Option(1.0, "--angle-scale", help="shrink every joint range to S of its width"),
    # measured arms
    measurements: list[Path] | None = typer.Option(
        None,
        "--measurements",
        help="CSV/Parquet: joint columns + measured x,y,z,qx,qy,qz,qw (metres); repeat for several files (one arm)",
    ),
    lower: str | None = typer.Option(None, "--lower", help="with --measurements: lower limits L,..."),
    upper: str | None = typer.Option(None, "--upper", help="with --measurements: upper limits U,..."),
    arm_length: float | None = typer.Option(
        None, "--arm-length", help="with --measurements: arm length in metres (default: farthest measured point)"
    ),
) -> None:
    """Sample joint vectors uniformly within the limits and write them with their true poses."""
    measurements = list(measurements) if measurements else None
    files = {f"--measurements {m}": m for m in measurements or []}
    check_output(out, "--out", {"--urdf": urdf, **files, "--soft": soft})  # before the work
    if measurements is not None or lower is not None or upper is not None or arm_length is not None:
        from dcmik_cli.cli.measured import gen_measured, given_settings

        if soft is not None:
            fail("give either --soft SPEC.json or --measurements FILE, not both")
        given = given_settings(ctx, settings or {})  # --samples, --seed: typed, not defaults
        return gen_measured(out, measurements, lower, upper, arm_length, chain, urdf, angle_scale, given)
    if soft is not None:
        if chain is not None or urdf is not None or ee_link is not None or base_link is not None:
            fail("give either --soft SPEC.json or --chain / --urdf, not both")
        from dcmik_cli.geometry.arms.soft import soft_arm_from_file

        arm: Arm = soft_arm_from_file(soft)
    else:
        arm = build_arm(chain, urdf, ee_link, base_link)
    if angle_scale != 1.0:
        arm = arm.with_angle_scale(angle_scale)
    config = GenDataConfig(**(settings or {}))  # validated before any sample is drawn
    with progress() as bar:
        task = bar.add_task(f"gen-data {arm.name}", total=config.samples, status="")
        stats = generate_dataset(
            arm, config, out, on_progress=lambda n: bar.advance(task, n), inputs={"--urdf": urdf, "--soft": soft}
        )
    console.print(
        summary_table(
            f"dataset {out}",
            [
                ("arm", arm.name),
                ("rows", stats.rows),
                ("dof", stats.dof),
                ("file size", f"{stats.bytes / 1e6:.2f} MB"),
                ("seconds", stats.seconds),
                ("samples/s", f"{stats.samples_per_s:,.0f}"),
            ],
        )
    )
