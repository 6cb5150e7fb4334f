"""``dcmik info FILE``: what arm (and what training) a dataset, model, solution or URDF holds.

For any arm: its name and kind, dof, every joint with its type and limits (degrees; metres for
prismatic joints), the arm length in metres in full (the unit of the 9-vector's position), the base
and end-effector links and, for a URDF, the end links (the candidate end effectors: leaf links that a
movable joint moves). For a model checkpoint also the training facts (cell, blocks × cells,
parameters, epochs, validation pose error in mm and degrees, dataset rows), read only through
:func:`dcmik_cli.learning.checkpoint.read_checkpoint_dict` (``weights_only=True``); for a dataset its
generator, for a solution file its solver and success. ``--urdf-out PATH`` writes the arm's embedded
URDF text back out, atomically; an arm without one (a chain) is bad input.

Formats by extension: ``.pt`` checkpoint (or ``.safetensors``, an exported one), ``.parquet`` (any
dcmik Parquet), ``.json`` solution, ``.csv`` (rows and columns only: a CSV carries no arm), a ``.json``
whose object has ``segments`` a soft arm's spec (its rod, tendons and the sag under its weight with
slack tendons), anything else a URDF (a file or a path in PyBullet's data folder).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.table import Table

from dcmik_cli.cli.common import console, fail, summary_table, validation_rows
from dcmik_cli.errors import DcmikError
from dcmik_cli.geometry.arms import Arm, resolve_urdf_path, urdf_arm
from dcmik_cli.io import atomic_path, command_files


def joint_table(arm: Arm) -> Table:
    """Every joint value: index, name, type and limits (degrees, metres for prismatic joints)."""
    table = Table(title=f"joints of {arm.name}", title_justify="left")
    for column, justify in (("#", "right"), ("joint", "left"), ("type", "left"), ("lower", "right")):
        table.add_column(column, justify=justify)  # type: ignore[arg-type]
    table.add_column("upper", justify="right")
    table.add_column("unit")
    for i, (name, kind, lo, hi) in enumerate(zip(arm.joint_names, arm.joint_types, arm.lower, arm.upper, strict=True)):
        unit = arm.joint_units[i]
        if unit != "rad":  # metres of a prismatic joint, newtons of a tendon
            table.add_row(str(i), name, kind, f"{lo:.4g}", f"{hi:.4g}", unit)
        else:
            table.add_row(str(i), name, kind, f"{math.degrees(lo):.2f}", f"{math.degrees(hi):.2f}", "deg")
    return table


def arm_rows(arm: Arm) -> list[tuple[str, Any]]:
    rows: list[tuple[str, Any]] = [("arm", arm.name), ("kind", arm.kind), *arm.describe()]
    if arm.angle_scale != 1.0:
        rows.append(("angle scale", f"{arm.angle_scale:g}"))
    rows.append(("embedded URDF", "yes" if getattr(arm, "urdf", None) else "no"))
    return rows


def _parquet(path: Path) -> tuple[Arm | None, list[tuple[str, Any]]]:
    import pyarrow.parquet as pq

    from dcmik_cli.data.datasets import read_arm, read_meta

    meta = read_meta(path)
    assert meta is not None
    pf = pq.ParquetFile(path)
    kind = str(meta.get("kind") or ("dataset" if "generator" in meta else "dcmik Parquet"))
    rows: list[tuple[str, Any]] = [("file", f"{kind} ({pf.metadata.num_rows:,} rows)")]
    rows.append(("columns", ", ".join(pf.schema_arrow.names)))
    if isinstance(meta.get("generator"), dict):
        rows += [(f"generator {k}", str(v)) for k, v in meta["generator"].items()]
    rows += _solver_rows(meta)
    arm = read_arm(meta, path) if "arm" in meta else None
    return arm, rows


def _solver_rows(meta: dict[str, Any]) -> list[tuple[str, Any]]:
    rows: list[tuple[str, Any]] = []
    solver = meta.get("solver")
    if isinstance(solver, dict):
        rows.append(("method", str(solver.get("method"))))
        rows.append(("iterations / restarts", f"{solver.get('iterations')} / {solver.get('restarts')}"))
    if meta.get("model"):
        rows.append(("model", str(meta["model"])))
    if isinstance(meta.get("success_rate"), (int, float)):
        rows.append(("success", f"{100 * meta['success_rate']:.1f} %"))
    return rows


def _json(path: Path) -> tuple[Arm | None, list[tuple[str, Any]]]:
    from dcmik_cli.data.datasets import read_arm
    from dcmik_cli.data.targets import _json_rows, json_meta

    meta = json_meta(path)
    rows_data = _json_rows(path, "info")
    rows: list[tuple[str, Any]] = [("file", f"{(meta or {}).get('kind', 'JSON')} ({len(rows_data):,} rows)")]
    if meta is None:
        return None, rows
    rows += _solver_rows(meta)
    return (read_arm(meta, path) if "arm" in meta else None), rows


def _csv(path: Path) -> tuple[Arm | None, list[tuple[str, Any]]]:
    from dcmik_cli.data.targets import read_table

    table = read_table(path, "info")
    return None, [
        ("file", f"CSV ({table.num_rows:,} rows; no arm description)"),
        ("columns", ", ".join(table.column_names)),
    ]


def _finite(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _count(value: Any) -> str:
    return f"{value:,}" if isinstance(value, int) and not isinstance(value, bool) else str(value)[:40]


def _checkpoint(path: Path) -> tuple[Arm, list[tuple[str, Any]]]:
    from dcmik_cli.learning.checkpoint import read_checkpoint_dict
    from dcmik_cli.learning.model import ModelConfig

    d = read_checkpoint_dict(path)
    arm = Arm.from_json(d["arm"])
    # what only info reads is shown as it is, never trusted to have the types training wrote
    mc = d["model_config"] if isinstance(d.get("model_config"), dict) else {}
    tc = d.get("train_config") if isinstance(d.get("train_config"), dict) else {}
    history = [h for h in d.get("history") or [] if isinstance(h, dict)] if isinstance(d.get("history"), list) else []
    rows: list[tuple[str, Any]] = [("file", "dcmik model checkpoint")]
    try:
        cell = ModelConfig.from_json(mc).describe()
    except DcmikError:  # described as it is; loading it says what is wrong
        cell = f"{mc.get('cell')} {mc.get('blocks')}x{mc.get('cells')} (blocks x cells per layer)"
    rows.append(("cell", cell))
    if isinstance(d.get("parameters"), int):
        rows.append(("parameters", d["parameters"]))
    if tc:
        planned = tc.get("epochs")
        rows.append(("schedule", f"{tc.get('schedule')}, batch {tc.get('batch_size')}, seed {tc.get('seed')}"))
        rows.append(("epochs", f"{len(history)}" + (f" of {planned}" if planned else "")))
        if "data" in tc:
            rows.append(("dataset", str(tc["data"])))
        if "rows" in tc:
            counts = (_count(tc["rows"]), _count(tc.get("train_rows", 0)), _count(tc.get("val_rows", 0)))
            rows.append(("dataset rows (train / val)", "{} ({} / {})".format(*counts)))
        if tc.get("init_from"):
            rows.append(("initialised from", str(tc["init_from"])))
    prior = d.get("prior")
    if isinstance(prior, dict):  # a residual over a kinematic prior
        robot = prior.get("robot") or "urdf"
        if prior.get("kind") == "pcc":  # a soft arm's piecewise-constant-curvature model
            rows.append(("kinematic prior", "PCC model of the soft arm's spec (embedded)"))
        else:
            rows.append(
                ("kinematic prior", f"{robot} URDF, {prior.get('base_link')} -> {prior.get('ee_link')} (embedded)")
            )
        rows.append(("model pose", f"prior FK + learned correction ({prior.get('representation')})"))
    finite = [h for h in history if _finite(h.get("val_mse"))]
    if finite:
        last, best = finite[-1], min(finite, key=lambda h: h["val_mse"])
        rows += validation_rows(arm, last, f"val (epoch {last.get('epoch')})")
        rows.append(("final val pose MSE", f"{last['val_mse']:.4g} (epoch {last.get('epoch')})"))
        rows.append(("best val pose MSE", f"{best['val_mse']:.4g} (epoch {best.get('epoch')})"))
        stopping = tc.get("early_stopping") if isinstance(tc, dict) else None
        if isinstance(stopping, dict):  # a residual's run: which criterion chose the weights kept
            from dcmik_cli.learning.stopping import stop_line

            try:
                rows.append(("early stopping", stop_line(stopping)))
            except (KeyError, TypeError, ValueError):
                rows.append(("early stopping", "malformed record"))
        shrinkage = tc.get("shrinkage") if isinstance(tc, dict) else None
        if isinstance(shrinkage, dict):  # a residual's L2 pull toward its start: K, n, λ
            from dcmik_cli.learning.stopping import shrink_line

            try:
                rows.append(("shrinkage", shrink_line(shrinkage)))
            except (KeyError, TypeError, ValueError):
                rows.append(("shrinkage", "malformed record"))
        seconds = sum(h["seconds"] for h in history if _finite(h.get("seconds")))
        rows.append(("training seconds", f"{seconds:.1f}"))
    return arm, rows


def _soft(path: Path) -> tuple[Arm, list[tuple[str, Any]]]:
    """A soft arm's spec: its arm and its rod at rest with slack tendons (the sag under its weight)."""
    import numpy as np

    from dcmik_cli.geometry.arms.soft import soft_arm_from_file
    from dcmik_cli.geometry.cosserat import tip_frames

    arm = soft_arm_from_file(path)
    p, _ = tip_frames(arm.spec, np.asarray(arm.lower)[None])
    g = np.asarray(arm.spec.gravity)
    down = g / np.linalg.norm(g) if np.linalg.norm(g) > 0 else np.zeros(3)
    sag = float(p[0] @ down)
    return arm, [
        ("file", f"soft arm spec {path}"),
        ("tip at rest (lowest tensions)", f"({', '.join(f'{1e3 * v:.1f}' for v in p[0])}) mm"),
        ("sag under its weight", f"{1e3 * sag:.1f} mm ({100 * sag / arm.scale:.1f} % of its length)"),
    ]


def _urdf(path: str, ee_link: str | None, base_link: str | None) -> tuple[Arm, list[tuple[str, Any]]]:
    return urdf_arm(path, ee_link=ee_link, base_link=base_link), [("file", f"URDF {resolve_urdf_path(path)}")]


def describe(
    path: str, ee_link: str | None = None, base_link: str | None = None
) -> tuple[Arm | None, list[tuple[str, Any]]]:
    """``(arm or None, rows of facts)`` of any file ``dcmik info`` reads; raises :class:`DcmikError`."""
    suffix = Path(path).suffix.lower()
    if suffix in (".pt", ".safetensors", ".parquet", ".json", ".csv"):
        if ee_link is not None or base_link is not None:
            raise DcmikError("--ee-link and --base-link apply to URDF files only")
        if not Path(path).is_file():
            raise DcmikError(f"file not found: {path}")
        if suffix == ".json":
            from dcmik_cli.geometry.soft_spec import is_soft_spec_file

            if is_soft_spec_file(path):
                return _soft(Path(path))
        readers = {".pt": _checkpoint, ".safetensors": _checkpoint, ".parquet": _parquet, ".json": _json, ".csv": _csv}
        reader = readers[suffix]
        return reader(Path(path))
    return _urdf(path, ee_link, base_link)


@command_files(inputs=[("file", "FILE")], outputs=["urdf_out"])
def info(
    file: Annotated[
        str,
        typer.Argument(
            metavar="FILE",
            help="dataset / solution (.parquet, .json, .csv), model (.pt, .safetensors), URDF or soft-arm spec (.json)",
        ),
    ],
    urdf_out: Annotated[
        Path | None, typer.Option("--urdf-out", help="write the arm's embedded URDF text to this file")
    ] = None,
    ee_link: Annotated[str | None, typer.Option("--ee-link", help="URDF only: end-effector link")] = None,
    base_link: Annotated[str | None, typer.Option("--base-link", help="URDF only: base link")] = None,
) -> None:
    """Show the arm of a dataset, model, solution or URDF: joints, limits, arm length, links, training."""
    arm, rows = describe(file, ee_link, base_link)
    if urdf_out is not None:
        if arm is None or not getattr(arm, "urdf", None):
            fail(f"--urdf-out: {file} holds no URDF ({'a chain arm' if arm is not None else 'no arm description'})")
        try:
            with atomic_path(urdf_out, "--urdf-out") as tmp:
                tmp.write_text(getattr(arm, "urdf", None))
        except OSError as exc:
            fail(f"cannot write {urdf_out}: {exc.strerror or exc}")
    console.print(summary_table(f"info {file}", [*rows, *(arm_rows(arm) if arm is not None else [])]))
    if arm is not None:
        console.print(joint_table(arm))
    if urdf_out is not None:
        console.print(f"URDF written to {urdf_out}")
