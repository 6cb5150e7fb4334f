"""``dcmik calibrate``: fit a URDF's joint origins and zero offsets to measured poses (issue 20).

The library is :mod:`dcmik_cli.calibration`; this layer reads the files, maps its fields to flags,
prints the summary and writes the calibrated URDF (and ``--report`` JSON) only when everything worked.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from dcmik_cli.calibration import CalibrationConfig
from dcmik_cli.cli.common import console, setting_options, summary_table
from dcmik_cli.io import atomic_path, check_output, command_files
from dcmik_cli.tool import TOOL_HELP, parse_tool


@command_files(inputs=["urdf", "measurements"], outputs=["out", "report"])
@setting_options(CalibrationConfig)
def calibrate(
    urdf: Annotated[str, typer.Option("--urdf", help="the nominal URDF (a file or a path in PyBullet's data)")],
    measurements: Annotated[
        Path,
        typer.Option("--measurements", help="CSV/Parquet: a column per movable joint (by name) + x,y,z,qx,qy,qz,qw"),
    ],
    out: Annotated[Path, typer.Option("--out", help="the calibrated URDF to write")],
    ee_link: Annotated[str | None, typer.Option("--ee-link", help="end-effector link (the measured frame)")] = None,
    base_link: Annotated[
        str | None, typer.Option("--base-link", help="base link, the measurements' frame (default: URDF root)")
    ] = None,
    settings: dict[str, Any] | None = None,  # --holdout, --seed, ...: made from CalibrationConfig's fields
    report: Annotated[Path | None, typer.Option("--report", help="also write the summary as JSON")] = None,
    tool: Annotated[str | None, typer.Option("--tool", help=TOOL_HELP + "; the measurements are of this frame")] = None,
) -> None:
    """Calibrate a URDF to measurements: each joint's zero offset, each origin on the path, base and tool.

    Damped Gauss-Newton with a small prior toward nominal (what the data cannot see stays nominal); a held-out share of the rows gives the pose error before and after. The output is the input text with only the changed <origin> elements rewritten (a zero offset is folded into its joint's origin rpy about the axis).
    """  # noqa: E501 - Typer keeps a docstring's line breaks: one line per paragraph
    from dcmik_cli.arms.urdf import resolve_urdf_path
    from dcmik_cli.calibration import calibrate as fit
    from dcmik_cli.calibration import (
        calibrated_urdf,
        calibration_chain,
        read_measured_poses,
    )
    from dcmik_cli.errors import DcmikError

    tool_frame = parse_tool(tool)
    inputs = {"--urdf": urdf, "--measurements": measurements}
    check_output(out, "--out", inputs)
    if report is not None:
        check_output(report, "--report", {**inputs, "--out": out})
    config = CalibrationConfig(**(settings or {}))  # every field's bound, before any work
    t0 = time.perf_counter()
    path = resolve_urdf_path(urdf)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DcmikError(f"cannot read URDF {urdf}: {exc}") from None
    chain = calibration_chain(text, ee_link, base_link, str(urdf))
    data = read_measured_poses(measurements, chain)
    if tool_frame is not None:  # a tracker on a known tool: its poses back to the end link's
        from dataclasses import replace

        from dcmik_cli.tool import end_link_of

        R, p = end_link_of(data.R, data.p, tool_frame)
        data = replace(data, R=R, p=p)
    result = fit(chain, data, config)
    calibrated = calibrated_urdf(result)
    seconds = time.perf_counter() - t0
    summary = {
        "urdf": str(urdf),
        "measurements": str(measurements),
        "base_link": chain.base_link,
        "ee_link": chain.ee_link,
        "parameters": chain.n_params,
        "identifiable": result.identifiable,
        "tool": chain.has_tool,
        "measured_tool": None if tool_frame is None else tool_frame.to_json(),
        "fit_rows": result.fit_rows,
        "holdout_rows": result.holdout_rows,
        "iterations": result.iterations,
        "holdout_before": result.before,
        "holdout_after": result.after,
        "fit_after": result.fit_after,
        "moved": result.moved(),
        "config": config.__dict__,
        "seconds": seconds,
    }
    with atomic_path(out, "--out", inputs) as tmp:
        tmp.write_text(calibrated)
        if report is not None:
            with atomic_path(report, "--report", inputs) as tmp_report:
                tmp_report.write_text(json.dumps(summary, indent=1) + "\n")
    b, a = result.before, result.after
    rows = [
        ("path", f"{chain.base_link} -> {chain.ee_link} ({len(chain.joint_names)} movable joints)"),
        ("parameters", f"{chain.n_params} ({result.identifiable} identifiable from the data)"),
        ("rows fitted / held out", f"{result.fit_rows:,} / {result.holdout_rows:,}"),
        ("iterations", result.iterations),
        ("held-out pos err median (mm)", f"{b['pos_median_mm']:.4g} -> {a['pos_median_mm']:.4g}"),
        ("held-out pos err p95 (mm)", f"{b['pos_p95_mm']:.4g} -> {a['pos_p95_mm']:.4g}"),
        ("held-out rot err median (rad)", f"{b['rot_median_rad']:.3g} -> {a['rot_median_rad']:.3g}"),
        ("held-out rot err p95 (rad)", f"{b['rot_p95_rad']:.3g} -> {a['rot_p95_rad']:.3g}"),
    ]
    for m in result.moved(5):
        value = f"{m['value'] * 1e3:+.4g} mm" if m["unit"] == "m" else f"{m['value'] * 1e3:+.4g} mrad"
        rows.append((f"moved: {m['parameter']}" + (f" ({m['role']})" if m["role"] != "joint" else ""), value))
    rows.append(("seconds", seconds))
    console.print(summary_table(f"calibrated URDF {out}", rows))
