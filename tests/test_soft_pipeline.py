"""`make soft`'s helpers (pipelines/soft_report.py): the prefix spec of the curriculum over segments, the
hand-over (the prefix DCM's output normalisation refitted to the whole arm), a DCM of the prefix continued on
the whole arm (train --init-from), the open-loop tip errors against the rod, and
the report read from the files a run leaves (rows not run say so, never a number)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dcmik_cli.data.datasets import read_dataset
from dcmik_cli.geometry.soft_spec import read_spec
from dcmik_cli.learning.checkpoint import load_checkpoint
from pipelines import soft_report

SPEC = Path("data/soft/tendon3.json")
TINY = ["--blocks", "4", "--cells", "2", "--epochs", "1"]


def _cli(args: list[str]) -> None:
    from dcmik_cli.cli.app import main

    try:
        main(args)
    except SystemExit as exc:
        assert not exc.code, args


def test_prefix_is_the_spec_of_the_first_segments(tmp_path: Path) -> None:
    out = tmp_path / "first2.json"
    soft_report.prefix(SPEC, 2, out)
    full, first = read_spec(SPEC), read_spec(out)
    assert len(first.segments) == 2 and first.segments == full.segments[:2]
    assert first.joint_names == full.joint_names[:6]
    assert first.gravity == full.gravity and first.elements == full.elements
    for k in (0, 3):  # no segment, or all of them: not a curriculum stage
        with pytest.raises(SystemExit, match=r"K must lie in 1\.\.2"):
            soft_report.prefix(SPEC, k, tmp_path / f"bad{k}.json")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny `make soft` run of tendon3 laid out as soft.mk lays it out."""
    d = tmp_path_factory.mktemp("soft-run")
    a = d / "tendon3"
    a.mkdir()
    soft_report.prefix(SPEC, 1, a / "prefix.json")
    _cli(
        ["gen-data", "--soft", str(a / "prefix.json"), "--samples", "64", "--seed", "0", "--out", str(a / "p.parquet")]
    )
    _cli(["gen-data", "--soft", str(SPEC), "--samples", "64", "--seed", "0", "--out", str(a / "train.parquet")])
    _cli(["gen-data", "--soft", str(SPEC), "--samples", "40", "--seed", "1", "--out", str(a / "held.parquet")])
    _cli(["train", "--data", str(a / "p.parquet"), "--out", str(a / "prefix-dcm.pt"), *TINY])
    soft_report.refit(a / "prefix-dcm.pt", a / "train.parquet", a / "prefix-init.pt")
    init = ["--init-from", str(a / "prefix-init.pt")]
    _cli(["train", "--data", str(a / "train.parquet"), "--out", str(a / "dcm.pt"), *init])
    _cli(["train", "--data", str(a / "train.parquet"), "--out", str(a / "res.pt"), "--prior", str(SPEC), *TINY])
    return d


def test_refit_takes_the_whole_arms_output_normalisation_and_keeps_the_rest(run_dir: Path) -> None:
    import torch

    from dcmik_cli.learning.training import split_indices

    a = run_dir / "tendon3"
    pre, init = load_checkpoint(a / "prefix-dcm.pt").model, load_checkpoint(a / "prefix-init.pt").model
    ds = read_dataset(a / "train.parquet")
    rows = ds.pose[split_indices(len(ds), 0.1, 0)[0]]
    np.testing.assert_allclose(init.out_mean.numpy(), rows.mean(axis=0), atol=1e-6)
    np.testing.assert_allclose(init.out_std.numpy(), rows.std(axis=0), rtol=1e-5)
    assert not np.allclose(pre.out_std.numpy(), init.out_std.numpy())  # the prefix's tips spread otherwise
    for k, v in pre.state_dict().items():
        if not k.startswith("out_"):
            assert torch.equal(v, init.state_dict()[k]), k


def test_the_prefix_model_continues_on_the_whole_arm(run_dir: Path) -> None:
    a = run_dir / "tendon3"
    pre, full = load_checkpoint(a / "prefix-dcm.pt"), load_checkpoint(a / "dcm.pt")
    assert pre.arm.dof == 3 and full.arm.dof == 9
    assert full.train_config["init_from"] == str(a / "prefix-init.pt")
    assert (full.config.blocks, full.config.cells) == (4, 2)  # the architecture is the prefix model's


def test_openloop_measures_every_model_against_the_rod(run_dir: Path) -> None:
    a = run_dir / "tendon3"
    out = a / "openloop.json"
    soft_report.openloop(SPEC, a / "held.parquet", [f"dcm={a / 'dcm.pt'}", f"res={a / 'res.pt'}"], out)
    d = json.loads(out.read_text())
    assert d["samples"] == len(read_dataset(a / "held.parquet")) == 40
    assert set(d["rows"]) == {"pcc", "dcm", "res"}
    for r in d["rows"].values():
        assert 0 < r["median_mm"] <= r["p95_mm"] <= r["max_mm"] and np.isfinite(r["max_mm"])
    # PCC ignores gravity: on this horizontal arm its tip is off by about the rod's sag (20 mm)
    assert 10 < d["rows"]["pcc"]["median_mm"] < 40


def test_report_reads_the_files_and_says_what_was_not_run(run_dir: Path, tmp_path: Path) -> None:
    a = run_dir / "tendon3"
    soft_report.openloop(SPEC, a / "held.parquet", [f"dcm={a / 'dcm.pt'}"], a / "openloop.json")
    _cli(["gen-data", "--soft", str(SPEC), "--samples", "3", "--seed", "2", "--out", str(a / "targets.parquet")])
    solve = ["solve", "--model", str(a / "dcm.pt"), "--targets", str(a / "targets.parquet"), "--plant", str(SPEC)]
    _cli(
        [
            *solve,
            "--position-only",
            "--iterations",
            "5",
            "--restarts",
            "0",
            "--out",
            str(a / "loop-dcm-model-first.parquet"),
        ]
    )
    soft_report.report(run_dir, ["tendon3"], "a tiny run", tmp_path)
    text = (tmp_path / "README.md").read_text()
    results = json.loads((tmp_path / "results.json").read_text())["tendon3"]
    mf = results["loop"]["dcm/model-first"]
    assert mf["targets"] == 3 and 0 <= mf["success"] <= 1 and mf["moves_max"] >= 1
    assert f"| tendon3 | DCM | model-first | gradient | 3 | {100 * mf['success']:.1f} % |" in text
    assert "| tendon3 | fd (model-free) | — | not run |" in text  # a missing file is a row that says so
    assert results["loop"]["fd"] is None and "a tiny run" in text
