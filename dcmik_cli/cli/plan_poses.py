"""``dcmik plan-poses``: the joint vectors to measure for a geometric calibration, chosen D-optimally.

The library is :mod:`dcmik_cli.calibration.planning`; this layer reads the URDF, writes the CSV (one
column per movable joint of the path, by name: a measurement file without its pose columns, which
``dcmik calibrate --measurements`` reads once the measured poses are added) only when the plan worked,
and prints what the plan is worth against random poses from the same pool.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from dcmik_cli.calibration.planning import PlanConfig
from dcmik_cli.cli.common import console, setting_options, summary_table
from dcmik_cli.io import atomic_path, check_output, command_files


@command_files(inputs=["urdf"], outputs=["out"])
@setting_options(PlanConfig)
def plan_poses(
    urdf: Annotated[str, typer.Option("--urdf", help="the nominal URDF (a file or a path in PyBullet's data)")],
    out: Annotated[Path, typer.Option("--out", help="the planned joint vectors (.csv: a column per movable joint)")],
    ee_link: Annotated[str | None, typer.Option("--ee-link", help="end-effector link (the measured frame)")] = None,
    base_link: Annotated[
        str | None, typer.Option("--base-link", help="base link, the measurements' frame (default: URDF root)")
    ] = None,
    settings: dict[str, Any] | None = None,  # --count, --seed, --candidates, ...: made from PlanConfig's fields
) -> None:
    """Plan the poses to measure for dcmik calibrate: joint vectors within the URDF's limits that maximise what the measurements tell the geometric calibration.

    The index is the D-optimality of the calibration's own identification Jacobian, log det(I + sum J'J) with each parameter over its prior width and each residual over the tracker's noise (as calibrate weighs them); the poses are picked greedily from a seeded random pool with rank-6 updates (at least 1 - 1/e of the best subset's index). Measure the arm at each row, add the pose columns x, y, z, qx, qy, qz, qw (metres, quaternion), and pass the file to dcmik calibrate --measurements.
    """  # noqa: E501 - Typer keeps a docstring's line breaks: one line per paragraph
    from dcmik_cli.calibration.calibrate import read_calibration_chain
    from dcmik_cli.calibration.planning import plan_poses as plan
    from dcmik_cli.errors import DcmikError
    from dcmik_cli.geometry.arms.urdf import resolve_urdf_path

    if out.suffix.lower() != ".csv":
        raise DcmikError(f"--out {out}: give a .csv file (a column per movable joint)")
    path = resolve_urdf_path(urdf)
    inputs = {"--urdf": path}
    check_output(out, "--out", inputs)
    config = PlanConfig(**(settings or {}))  # every field's bound, before any work
    t0 = time.perf_counter()
    chain = read_calibration_chain(path, ee_link, base_link, str(urdf))
    result = plan(chain, config)
    with atomic_path(out, "--out", inputs) as tmp:
        write_joints(tmp, chain.joint_names, result.q)
    gain = math.exp((result.index - result.random_index) / result.identifiable)
    rows = [
        ("path", f"{chain.base_link} -> {chain.ee_link} ({len(chain.joint_names)} movable joints)"),
        ("parameters", f"{chain.n_params} geometric, {result.identifiable} identifiable"),
        ("poses planned / candidates", f"{len(result.q):,} / {result.candidates:,} (seed {config.seed})"),
        ("index log det M: planned", result.index),
        ("index log det M: random poses", f"{result.random_index:.4g} (the pool's first {len(result.q):,})"),
        ("information per direction, planned / random", f"{gain:.3g}x (geometric mean)"),
        ("seen better than the prior: planned / random", f"{result.identified} / {result.random_identified}"),
        ("seconds", time.perf_counter() - t0),
    ]
    console.print(summary_table(f"planned poses {out}", rows))


def write_joints(path: Path, names: tuple[str, ...], q: Any) -> None:
    """A CSV of joint vectors ``q (N, dof)``, one column per joint name (shortest round-trip floats)."""
    import pyarrow as pa
    import pyarrow.csv as pacsv

    pacsv.write_csv(pa.table({name: q[:, j] for j, name in enumerate(names)}), path)
