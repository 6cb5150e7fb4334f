"""Hostile input, third probe (issue 22), case 3: ``dcmik info`` on every artefact kind of every arm kind.

``info`` on a measured dataset, or on a model trained on one, was a traceback (``'MeasuredArm' object
has no attribute 'robot'``). Every arm kind of the registry makes its dataset, its model, its solutions
in the three formats and its trace here, through the command line; ``info`` must describe each one
(exit 0, the arm's name and joint names on stdout) and ``--urdf-out`` must write the URDF of an arm
that has one and refuse, in one line, an arm that has none. A new arm kind fails here until it has
a maker below.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pytest
import torch
from cli_run import ROOT, dcmik_in_process

from dcmik_cli.geometry.arms import ARM_KINDS, Arm, chain_arm, urdf_arm
from dcmik_cli.geometry.units import pose9_to_metres

URDF = ROOT / "data/arms/crustcrawler4.urdf"
TRAIN = ("--blocks", "2", "--cells", "2", "--epochs", "1", "--batch-size", "32")


def _measurement_file(folder: Path) -> Path:
    arm = chain_arm(2)
    q = arm.sample_joints(60, np.random.default_rng(0))
    xyz, quat = pose9_to_metres(arm, arm.forward_kinematics(torch.from_numpy(q)).numpy())
    cols = dict(zip(("x", "y", "z", "qx", "qy", "qz", "qw"), np.concatenate([xyz, quat], 1).T, strict=True))
    cols.update({f"j{k}": q[:, k] for k in range(q.shape[1])})
    pacsv.write_csv(pa.table(cols), folder / "measured.csv")
    return folder / "measured.csv"


# arm kind -> the gen-data arguments of its dataset (given a folder for its inputs)
GEN_DATA: dict[str, Callable[[Path], list[str]]] = {
    "chain": lambda folder: ["--chain", "2", "--samples", "60"],
    "urdf": lambda folder: ["--urdf", str(URDF), "--samples", "60"],
    "measured": lambda folder: ["--measurements", str(_measurement_file(folder))],
    "calibrated-urdf": lambda folder: ["--urdf", str(_calibrated_file(folder)), "--samples", "60"],
    "soft": lambda folder: ["--soft", str(ROOT / "data/soft/tendon3.json"), "--samples", "60"],
}


def _calibrated_file(folder: Path) -> Path:
    """A calibrated arm as ``calibrate --out X.json`` writes it: the URDF and its joints' terms."""
    path = folder / "calibrated.json"
    terms = {"transmission": {"shoulder_pitch": [[1, 0.002, 0.3]]}, "compliance": {"elbow_pitch": 0.01}}
    path.write_text(json.dumps({"urdf": str(URDF), **terms}))
    return path


def _arm_of(kind: str) -> Arm:
    if kind == "soft":
        from dcmik_cli.geometry.arms.soft import soft_arm_from_file

        return soft_arm_from_file(ROOT / "data/soft/tendon3.json")
    return {"chain": chain_arm(2), "urdf": urdf_arm(URDF), "calibrated-urdf": urdf_arm(URDF)}.get(kind)  # type: ignore[return-value]


@pytest.fixture(scope="module")
def artefacts(tmp_path_factory: pytest.TempPathFactory) -> dict[tuple[str, str], Path]:
    """(arm kind, artefact kind) -> file, each made by the command line."""
    capsys = _NoCapture()
    folder = tmp_path_factory.mktemp("artefacts")
    out: dict[tuple[str, str], Path] = {}
    for kind, gen in GEN_DATA.items():
        data, model = folder / f"{kind}.parquet", folder / f"{kind}.pt"
        for args in (
            ["gen-data", *gen(folder), "--out", str(data)],
            ["train", "--data", str(data), "--out", str(model), *TRAIN],
        ):
            code, err = _run(capsys, *args)
            assert code == 0, (kind, args, err)
        out[kind, "dataset"], out[kind, "model"] = data, model
        model_only = ["--targets", str(data), "--no-feedback"]  # arms without kinematics: on the model alone
        goal = model_only if kind in ("measured", "soft") else ["--random", "3"]
        for fmt in ("parquet", "csv", "json"):
            solution = folder / f"{kind}-solution.{fmt}"
            args = ["solve", "--model", str(model), *goal, "--iterations", "2", "--out", str(solution)]
            if fmt == "parquet":
                args += ["--trace", str(folder / f"{kind}-trace.parquet")]
            code, err = _run(capsys, *args)
            assert code == 0, (kind, args, err)
            out[kind, f"solution.{fmt}"] = solution
        out[kind, "trace"] = folder / f"{kind}-trace.parquet"
    out["urdf", "urdf"] = URDF
    return out


class _NoCapture:
    """A stand-in for pytest's capsys in a module fixture: the commands' output is thrown away."""

    def readouterr(self) -> tuple[str, str]:
        return "", ""


def _run(capsys: object, *args: str) -> tuple[int, str]:
    code, _, err = dcmik_in_process(capsys, *args)  # type: ignore[arg-type]
    return code, err


ARTEFACTS = ("dataset", "model", "solution.parquet", "solution.csv", "solution.json", "trace")


def test_every_arm_kind_has_a_maker() -> None:
    assert set(GEN_DATA) == set(ARM_KINDS)


@pytest.mark.parametrize("artefact", ARTEFACTS)
@pytest.mark.parametrize("kind", sorted(ARM_KINDS))
def test_info_describes_every_artefact_of_every_arm_kind(
    kind: str, artefact: str, artefacts: dict[tuple[str, str], Path], capsys: pytest.CaptureFixture[str]
) -> None:
    path = artefacts[kind, artefact]
    code, out, err = dcmik_in_process(capsys, "info", str(path))
    assert code == 0 and err == "", err
    assert "Traceback" not in out
    if artefact == "trace" or artefact == "solution.csv":
        return  # a trace and a CSV carry no arm description: rows and columns only
    assert re.search(rf"│ kind\s+│\s+{kind} │", out), out
    assert "joints of" in out
    if kind == "measured":
        for name in ("j0", "j1"):
            assert name in out
    else:
        for name in _arm_of(kind).joint_names:
            assert name in out


@pytest.mark.parametrize("kind", sorted(ARM_KINDS))
def test_urdf_out_of_every_arm_kind(
    kind: str, artefacts: dict[tuple[str, str], Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    for artefact in ("dataset", "model"):
        target = tmp_path / f"{kind}-{artefact}.urdf"
        code, _, err = dcmik_in_process(capsys, "info", str(artefacts[kind, artefact]), "--urdf-out", str(target))
        if kind in ("urdf", "calibrated-urdf"):  # a calibrated arm holds its geometry as a URDF
            assert code == 0, err
            assert urdf_arm(target).joint_names == urdf_arm(URDF).joint_names
        else:
            assert code == 2 and err.count("\n") == 1 and "holds no URDF" in err, err
            assert not target.exists()


def test_info_and_loading_survive_tampered_training_records(
    artefacts: dict[tuple[str, str], Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Probed beyond the issue: a history entry that is not a record was an AttributeError traceback in
    ``info``, a string where a count or a time was expected a ValueError."""
    from dcmik_cli.errors import DcmikError
    from dcmik_cli.learning.checkpoint import load_checkpoint

    d = torch.load(artefacts["chain", "model"], weights_only=True)
    d["history"] = [*d["history"], 7, "x", {"val_mse": "abc"}, {"val_mse": 1.0, "seconds": "x", "epoch": [1]}]
    d["train_config"].update(rows="abc", train_rows=None)
    torch.save(d, tmp_path / "m.pt")
    code, out, err = dcmik_in_process(capsys, "info", str(tmp_path / "m.pt"))
    assert code == 0 and err == "" and "dataset rows" in out, err
    with pytest.raises(DcmikError, match="malformed"):
        load_checkpoint(tmp_path / "m.pt")
