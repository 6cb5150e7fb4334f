"""The command line of measured arms and plants (issue 11), called from small hooks in ``gen-data``,
``solve`` and ``eval`` so that those modules stay as they are.

- ``dcmik gen-data --measurements FILE [--lower L,...] [--upper U,...] [--arm-length M]``: a dataset of
  a ``measured`` arm (:mod:`dcmik_cli.measurements`).
- ``--plant SPEC [--plant-ee-link LINK]`` of ``solve`` and ``eval``: the pose source of the loop
  (:mod:`dcmik_cli.plants`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dcmik_cli.cli.common import console, fail, summary_table


def gen_measured(
    out: Path,
    measurements: Path | None,
    lower: str | None,
    upper: str | None,
    arm_length: float | None,
    chain: int | None,
    urdf: str | None,
    angle_scale: float,
) -> None:
    """``gen-data --measurements``: read, check and write before printing anything."""
    import time

    from dcmik_cli.measurements import read_measurements, write_measured_dataset

    if measurements is None:
        fail("--lower, --upper and --arm-length apply to --measurements FILE only")
    if chain is not None or urdf is not None:
        fail("give either --measurements FILE or --chain / --urdf, not both")
    if angle_scale != 1.0:
        fail("--angle-scale does not apply to --measurements (give --lower / --upper)")
    t0 = time.perf_counter()
    m = read_measurements(measurements, lower, upper, arm_length)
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


def open_plant(spec: str | None, ee_link: str | None, arm: Any) -> Any:
    """The plant of ``--plant SPEC`` for ``arm``, or ``None``; ``--plant-ee-link`` needs ``--plant``."""
    if spec is None:
        if ee_link is not None:
            fail("--plant-ee-link applies to --plant PATH.urdf only")
        return None
    from dcmik_cli.plants import plant_from_spec

    return plant_from_spec(spec, arm, ee_link)


def dataset_arm(path: Path) -> Any:
    """``solve --data DATASET``: the arm of a dataset (a measured one, say) for a method without a model."""
    from dcmik_cli.datasets import read_arm, read_meta

    meta = read_meta(path)
    assert meta is not None
    return read_arm(meta, path)


class ModelPoses:
    """The open loop: the model's own prediction as the pose source of a measured arm without a plant
    (``--no-feedback`` only); success is then judged on the model, and no plant is queried."""

    def __init__(self, model: Any) -> None:
        self.model = model

    def __call__(self, q: Any) -> Any:
        import torch

        from dcmik_cli.solvers import model_dtype

        with torch.no_grad():
            return self.model(q.to(model_dtype(self.model))).to(torch.float64)


def pose_source_for(arm: Any, method: str, config: Any, model: Any, plant: Any) -> tuple[Any, str]:
    """``(pose source, judged on)`` of a solve; refuses what a measured arm cannot do, before any work.

    ``judged on`` is ``"plant"``, ``"kinematics"`` (the arm's own) or ``"model"`` (the open loop).
    """
    from dcmik_cli.solvers import SOLVERS

    cls = SOLVERS[method]
    cls.check(arm, model)  # --method exact on a measured arm, a method without its model
    if plant is not None:
        return plant, "plant"
    if arm.has_kinematics:
        return None, "kinematics"
    if not cls.needs_model:
        fail(f"--method {method} on {arm.name}, an arm known only by measurement, needs --plant for its poses")
    if config.feedback and cls.uses_feedback:
        fail(
            f"{arm.name} is known only by measurement: give --plant for the feedback, or --no-feedback to "
            "solve on the model alone"
        )
    return ModelPoses(model), "model"


def random_targets(arm: Any, n: int, rng: Any, plant: Any) -> Any:
    """``(q, pose)`` of ``n`` uniform random joint vectors, their poses measured by the plant if given."""
    if plant is None:
        if not arm.has_kinematics:
            fail(f"--random needs --plant on {arm.name}, an arm known only by measurement (or give --targets)")
        return arm.random_targets(n, rng)
    q = arm.sample_joints(n, rng)
    return q, plant.poses(q)


def plant_meta(spec: str | None, judged_on: str, result: Any, target_queries: int) -> dict[str, Any]:
    """The solution metadata of the plant: what success was judged on and the plant rows it took."""
    import numpy as np

    if judged_on != "plant" and result.plant_queries is not None:
        result.plant_queries = np.zeros_like(result.plant_queries)  # no plant was asked
    meta: dict[str, Any] = {"judged_on": judged_on}
    if spec is not None:
        meta.update(plant=spec, plant_target_queries=int(target_queries))
    return meta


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
    ]
