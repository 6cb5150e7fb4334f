"""The command line of measured arms and plants, called from small hooks in ``gen-data``,
``solve`` and ``eval`` so that those modules stay as they are (the plant, the pose source and the
measured arm of a solve are resolved by :mod:`dcmik_cli.application.service`).

- ``dcmik gen-data --measurements FILE [FILE ...] [--lower L,...] [--upper U,...] [--arm-length M]``: a dataset of
  a ``measured`` arm (:mod:`dcmik_cli.data.measurements`).
- ``--plant SPEC [--plant-ee-link LINK]`` of ``solve`` and ``eval``: the pose source of the loop
  (:mod:`dcmik_cli.solving.plants`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dcmik_cli.cli.common import console, fail, summary_table


def given_settings(ctx: Any, settings: dict[str, Any]) -> tuple[str, ...]:
    """The flags of ``settings`` typed on the command line of ``ctx`` (a ``typer.Context``), not left at
    their defaults, e.g. ``("--samples",)``."""
    typed = [n for n in settings if getattr(ctx.get_parameter_source(n), "name", "DEFAULT") != "DEFAULT"]
    return tuple("--" + n.replace("_", "-") for n in typed)


def gen_measured(
    out: Path,
    measurements: list[Path] | None,
    lower: str | None,
    upper: str | None,
    arm_length: float | None,
    chain: int | None,
    urdf: str | None,
    angle_scale: float,
    given: tuple[str, ...] = (),
) -> None:
    """``gen-data --measurements``: read, check and write before printing anything (``given``: the sampling
    flags typed, which do not apply: every measured row is written, in file order; several files are
    one dataset, their rows in the order given)."""
    import time

    from dcmik_cli.data.measurements import check_arm_length, read_measurements, write_measured_dataset

    if given:
        fail(
            f"{' and '.join(given)} do{'es' if len(given) == 1 else ''} not apply to --measurements: every "
            "measured row is written, in file order (select rows in the file)"
        )

    if measurements is None:
        fail("--lower, --upper and --arm-length apply to --measurements FILE only")
    if chain is not None or urdf is not None:
        fail("give either --measurements FILE or --chain / --urdf, not both")
    if angle_scale != 1.0:
        fail("--angle-scale does not apply to --measurements (give --lower / --upper)")
    t0 = time.perf_counter()
    m = read_measurements(measurements, lower, upper, arm_length)
    check_arm_length(m, arm_length)
    rows = write_measured_dataset(m, out)
    console.print(
        summary_table(
            f"dataset {out}",
            [
                ("arm", f"{m.arm.name} (measured)"),
                ("rows", rows),
                ("dof", m.arm.dof),
                ("joints", ", ".join(m.arm.joint_names)),
                ("arm length (m)", m.arm.scale),
                ("file size", f"{out.stat().st_size / 1e6:.2f} MB"),
                ("seconds", time.perf_counter() - t0),
            ],
        )
    )


def plant_rows(judged_on: str, result: Any) -> list[tuple[str, Any]]:
    """Summary-table rows of a solve with a plant."""
    import numpy as np

    if judged_on == "model":
        return [("judged on", "the model alone (no plant)")]
    if judged_on != "plant" or result.plant_queries is None:
        return []
    pq = result.plant_queries
    return [
        ("judged on", "the plant"),
        ("plant queries", int(pq.sum())),
        ("plant queries median", f"{np.median(pq):g}"),
        ("plant queries p95", f"{np.percentile(pq, 95):g}"),
        ("plant queries max", int(pq.max()) if len(pq) else 0),
        *([] if result.out_of_moves is None else [("out of moves", int(result.out_of_moves.sum()))]),
    ]
