"""Dataset generation (``dcmik gen-data``): uniform joint samples and their true poses, streamed to
Parquet in row groups so memory stays bounded whatever the sample count.

The configuration is checked when it is made (``--samples`` at least 1, ``--seed`` a non-negative
integer, as numpy's generator needs) and the output path before any sample is drawn
(:func:`dcmik_cli.io.check_output`), so bad input costs no work and writes nothing."""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from dcmik_cli.data.datasets import dataset_meta, write_parquet
from dcmik_cli.errors import ref
from dcmik_cli.geometry.arms import Arm
from dcmik_cli.io import check_output
from dcmik_cli.settings import at_least, setting, validate

SAMPLER = "uniform"


@dataclass(frozen=True)
class GenDataConfig:
    """Settings of one dataset; every field a :func:`~dcmik_cli.settings.setting`, from which ``dcmik
    gen-data``'s ``--samples`` and ``--seed`` are made (docs/design.md §9.3)."""

    samples: int = setting(20_000, "number of samples", check=at_least(1))
    seed: int = setting(0, "random seed", check=at_least(0))
    chunk: int = setting(50_000, "rows per Parquet row group and per sampling batch", check=at_least(1), flag=None)

    def __post_init__(self) -> None:
        validate(self)


@dataclass(frozen=True)
class GenDataStats:
    rows: int
    dof: int
    bytes: int
    seconds: float

    @property
    def samples_per_s(self) -> float:
        return self.rows / max(self.seconds, 1e-9)


def generate_dataset(
    arm: Arm,
    config: GenDataConfig,
    out: str | os.PathLike[str],
    on_progress: Callable[[int], None] | None = None,
    inputs: Mapping[str, str | os.PathLike[str] | None] | None = None,
) -> GenDataStats:
    """Draw ``config.samples`` uniform joint vectors within the arm's limits, compute their poses and
    write them to ``out`` (docs/design.md §2.1). Same seed and arguments give the same bytes of q and pose.

    ``inputs`` are the files the dataset is made from (``{ref("urdf"): path}``): ``out`` may not be one."""
    check_output(out, ref("out"), inputs or {})
    start = time.perf_counter()
    rng = np.random.default_rng(config.seed)
    poses_of, close, pose_source = arm.dataset_poses()
    generator = {"sampler": SAMPLER, **asdict(config)}
    generator.pop("chunk")
    generator["pose_source"] = pose_source

    def batches() -> Iterator[dict[str, np.ndarray]]:
        done = 0
        while done < config.samples:
            n = min(config.chunk, config.samples - done)
            q = arm.sample_joints(n, rng)
            yield {"q": q, "pose": poses_of(q)}
            done += n
            if on_progress is not None:
                on_progress(n)

    try:
        rows = write_parquet(out, batches(), dataset_meta(arm, generator), flag=ref("out"), inputs=inputs or {})
    finally:
        close()
    return GenDataStats(rows=rows, dof=arm.dof, bytes=Path(out).stat().st_size, seconds=time.perf_counter() - start)
