"""``dcmik calibrate``: fit a URDF's joint origins, zero offsets and joints' physics to measured poses.

The library is :mod:`dcmik_cli.calibration.calibrate` (the chain, the checks, the URDF writer) and
:mod:`dcmik_cli.calibration.fit` (the fit); this layer reads the files, maps the config's fields to
flags, prints the summary and writes only when everything worked: ``--out X.urdf`` the geometric
calibration (origins only, what a URDF can say), ``--out X.json`` the calibrated arm — the jointly
fitted geometry as ``X.urdf`` beside it and its non-geometric terms in the ``--plant PLANT.json``
format, which ``--urdf``, ``--prior`` and ``--plant`` read back.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from dcmik_cli.calibration.calibrate import CalibrationConfig
from dcmik_cli.cli.common import console, setting_options, summary_table
from dcmik_cli.errors import DcmikError
from dcmik_cli.io import atomic_path, check_output, command_files
from dcmik_cli.solving.tool import TOOL_HELP, parse_tool

UNFIT_ROT = 0.1  # rad: a held-out median rotation error left after calibration that no real arm has
UNFIT_POS_MM = 50.0  # mm: the same for positions


def _err(e: dict) -> str:
    return f"{e['pos_median_mm']:.4g} mm, {e['rot_median_rad']:.3g} rad"


OUT_HELP = "the calibrated URDF (.urdf: geometry only) or arm (.json: geometry + joint terms, URDF beside it)"


def _written(out: Path) -> list[Path]:
    return [out, out.with_suffix(".urdf")] if out.suffix.lower() == ".json" else [out]


@command_files(inputs=["urdf", "measurements"], outputs=[("out", "--out", _written), "report"])
@setting_options(CalibrationConfig)
def calibrate(
    urdf: Annotated[str, typer.Option("--urdf", help="the nominal URDF (a file or a path in PyBullet's data)")],
    measurements: Annotated[
        list[Path],
        typer.Option(
            "--measurements",
            help="CSV/Parquet: a column per movable joint (by name) + x,y,z,qx,qy,qz,qw; repeat for several files",
        ),
    ],
    out: Annotated[Path, typer.Option("--out", help=OUT_HELP)],
    ee_link: Annotated[str | None, typer.Option("--ee-link", help="end-effector link (the measured frame)")] = None,
    base_link: Annotated[
        str | None, typer.Option("--base-link", help="base link, the measurements' frame (default: URDF root)")
    ] = None,
    settings: dict[str, Any] | None = None,  # --holdout, --seed, ...: made from CalibrationConfig's fields
    report: Annotated[Path | None, typer.Option("--report", help="also write the summary as JSON")] = None,
    tool: Annotated[str | None, typer.Option("--tool", help=TOOL_HELP + "; the measurements are of this frame")] = None,
) -> None:
    """Calibrate a URDF to measurements: each joint's zero offset, each origin on the path, base and tool, and (with --out X.json) the joints' transmission error, compliance under gravity and payload.

    One robust least-squares fit (scipy) of geometry and joint terms together, with a small prior toward nominal (what the data cannot see stays nominal); each group of joint terms is kept only where it lowers the error on a held-out share of the rows, which also gives the pose error before and after. A .urdf output is the geometric calibration: the input text with only the changed <origin> elements rewritten (a zero offset folded into its joint's origin rpy about the axis), relative mesh paths rewritten to resolve from the output's folder.
    """  # noqa: E501 - Typer keeps a docstring's line breaks: one line per paragraph
    from dataclasses import replace

    from dcmik_cli.calibration.calibrate import (
        calibrated_urdf,
        check_measured,
        read_calibration_chain,
        read_measured_files,
        relocate_meshes,
    )
    from dcmik_cli.calibration.fit import check_rows, fit
    from dcmik_cli.geometry.arms.urdf import resolve_urdf_path

    tool_frame = parse_tool(tool)
    if out.suffix.lower() not in (".urdf", ".json"):
        raise DcmikError(f"--out {out}: give a .urdf (the geometric calibration) or a .json (the calibrated arm)")
    path = resolve_urdf_path(urdf)  # the file read: an output over it is refused even when named by a data path
    inputs: dict[str, Any] = {"--urdf": path, **{f"--measurements {m}": m for m in measurements}}
    for written in _written(out):
        check_output(written, "--out", inputs)
    if report is not None:
        check_output(report, "--report", {**inputs, "--out": out})
    config = CalibrationConfig(**(settings or {}))  # every field's bound, before any work
    if out.suffix.lower() == ".urdf":
        config = replace(config, terms="geometric")  # a URDF holds origins only: fit what it can say
    t0 = time.perf_counter()
    chain = read_calibration_chain(path, ee_link, base_link, str(urdf))
    data = read_measured_files(list(measurements), chain)
    if tool_frame is not None:  # a tracker on a known tool: its poses back to the end link's
        from dcmik_cli.solving.tool import end_link_of

        R, p = end_link_of(data.R, data.p, tool_frame)
        data = replace(data, R=R, p=p)
    check_rows(chain, data, config)
    check_measured(data, chain, "--measurements " + ", ".join(str(m) for m in measurements))
    result = fit(chain, data, config)
    _check_fit(result, config)
    urdf_out = out.with_suffix(".urdf")
    calibrated = relocate_meshes(calibrated_urdf(chain, result.geometry), path.parent, urdf_out.absolute().parent)
    seconds = time.perf_counter() - t0
    summary = {
        "urdf": str(urdf),
        "measurements": [str(m) for m in measurements],
        "base_link": chain.base_link,
        "ee_link": chain.ee_link,
        "parameters": len(result.theta),
        "geometric_parameters": chain.n_params,
        "identifiable": result.identifiable,
        "tool": chain.has_tool,
        "measured_tool": None if tool_frame is None else tool_frame.to_json(),
        "rows": len(data),
        "fit_rows": result.fit_rows,
        "holdout_rows": result.holdout_rows,
        "evaluations": result.evaluations,
        "terms_kept": result.kept,
        "stages": result.stages,
        "holdout_before": result.before,
        "holdout_geometric": result.geometric,
        "holdout_after": result.after,
        "fit_after": result.fit_after,
        "moved": result.moved(),
        "units": {"position": "m (errors mm)", "rotation": "rad", "compliance": "rad/N·m", "payload": "kg, m"},
        "config": config.__dict__,
        "seconds": seconds,
    }
    with atomic_path(out, "--out", inputs) as tmp:
        if out.suffix.lower() == ".json":
            spec = {
                "urdf": urdf_out.name,
                "ee_link": chain.ee_link,
                **result.terms.to_spec(),
                "note": f"dcmik calibrate of {urdf} to {len(data)} measured poses",
                "calibration": {k: summary[k] for k in summary if k not in ("moved",)},
            }
            with atomic_path(urdf_out, "--out", inputs) as tmp_urdf:
                tmp_urdf.write_text(calibrated)
            tmp.write_text(json.dumps(spec, indent=1) + "\n")
        else:
            tmp.write_text(calibrated)
        if report is not None:
            with atomic_path(report, "--report", inputs) as tmp_report:
                tmp_report.write_text(json.dumps(summary, indent=1) + "\n")
    _print_summary(out, chain, result, config, seconds)


def _check_fit(result: Any, config: CalibrationConfig) -> None:
    """Refuse a fit that is not of this arm's data (nothing is written then)."""
    # worse than the nominal URDF on the held-out rows (beyond a tenth of the noise) in position without
    # being better in rotation, or still degrees and centimetres off where calibration leaves a fraction of
    # a millimetre: not this arm's data (a geometric fit of few rows of an arm whose joints err much, say
    # 40 rows of a payload on compliant joints, can trade a little position for half the rotation error)
    b, a = result.before, result.after
    worse = a["pos_median_mm"] > b["pos_median_mm"] + 0.1 * config.pos_sigma * 1e3 and (
        a["rot_median_rad"] > b["rot_median_rad"] - 0.1 * config.rot_sigma
    )
    if worse or a["rot_median_rad"] > UNFIT_ROT or a["pos_median_mm"] > UNFIT_POS_MM:
        raise DcmikError(
            f"the measurements do not fit this arm: held-out error {_err(b)} median before calibration, "
            f"{_err(a)} after "
            "(worse, or far from a real arm's; quaternions in x, y, z, w order? the right --ee-link and "
            "--base-link?); nothing written"
        )


def _print_summary(out: Path, chain: Any, result: Any, config: CalibrationConfig, seconds: float) -> None:
    """The command's table: the path, the parameters, the held-out errors of each stage, what moved."""
    b, g, a = result.before, result.geometric, result.after
    rows = [
        ("path", f"{chain.base_link} -> {chain.ee_link} ({len(chain.joint_names)} movable joints)"),
        ("parameters", f"{chain.n_params} geometric ({result.identifiable} identifiable with the terms kept)"),
        ("joint terms kept", ", ".join(result.kept) or "none"),
        ("rows fitted / held out", f"{result.fit_rows:,} / {result.holdout_rows:,}"),
        ("model evaluations", result.evaluations),
    ]
    stage = "nominal -> geometric -> with joint terms" if config.terms != "geometric" else "nominal -> calibrated"
    for key, label, unit, k in (
        ("pos_median_mm", "pos err median", "mm", 1.0),
        ("pos_p95_mm", "pos err p95", "mm", 1.0),
        ("rot_median_rad", "rot err median", "mrad", 1e3),
        ("rot_p95_rad", "rot err p95", "mrad", 1e3),
    ):
        values = [b[key] * k, g[key] * k] + ([a[key] * k] if config.terms != "geometric" else [])
        rows.append((f"held-out {label} ({unit})", " -> ".join(f"{v:.4g}" for v in values)))
    rows.append(("held-out stages", stage))
    for m in result.moved(5):
        value = f"{m['value'] * 1e3:+.4g} mm" if m["unit"] == "m" else f"{m['value'] * 1e3:+.4g} mrad"
        rows.append((f"moved: {m['parameter']}" + (f" ({m['role']})" if m["role"] != "joint" else ""), value))
    rows.append(("seconds", seconds))
    console.print(summary_table(f"calibrated {'arm' if out.suffix.lower() == '.json' else 'URDF'} {out}", rows))
