"""The soft arm kind through every command: gen-data --soft, info SPEC.json, train (and --prior SPEC.json),
solve --model open loop and with the rod in the loop (--plant SPEC.json, moves counted), solve --method fd
--plant SPEC.json; bad specs and plants refused with one line, exit 2, nothing written.

The solutions' poses are held to a fresh equilibrium of the returned tensions (the plant's answer, not a
solver's estimate) and the plant's counted rows to the metadata's total.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from cli_run import dcmik_in_process as cli

from dcmik_cli.data.datasets import read_dataset
from dcmik_cli.geometry.arms import Arm
from dcmik_cli.geometry.arms.soft import SoftArm
from dcmik_cli.geometry.cosserat import tip_frames
from dcmik_cli.geometry.soft_spec import read_spec

SPEC = "data/soft/tendon3.json"
TINY = ("--blocks", "4", "--cells", "2", "--epochs", "2")


@pytest.fixture(scope="module")
def soft_files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    from dcmik_cli.cli.app import main

    d = tmp_path_factory.mktemp("soft")
    files = {"data": d / "data.parquet", "targets": d / "targets.parquet", "model": d / "dcm.pt", "res": d / "res.pt"}
    runs = [
        ["gen-data", "--soft", SPEC, "--samples", "400", "--seed", "0", "--out", str(files["data"])],
        ["gen-data", "--soft", SPEC, "--samples", "6", "--seed", "1", "--out", str(files["targets"])],
        ["train", "--data", str(files["data"]), "--out", str(files["model"]), "--blocks", "6", "--epochs", "3"],
        ["train", "--data", str(files["data"]), "--out", str(files["res"]), "--prior", SPEC, *TINY],
    ]
    for args in runs:
        try:
            main(args)
        except SystemExit as exc:
            assert not exc.code, args
    return files


def _meta(path: Path) -> dict:
    return json.loads(pq.read_schema(path).metadata[b"dcmik"])


def test_gen_data_soft_describes_itself(soft_files: dict[str, Path]) -> None:
    meta = _meta(soft_files["data"])
    assert meta["arm"]["kind"] == "soft" and meta["generator"]["pose_source"] == "cosserat"
    ds = read_dataset(soft_files["data"])
    arm = Arm.from_json(meta["arm"])
    assert isinstance(arm, SoftArm) and arm.joint_units == ("N",) * 9 and arm.step_width == 3
    assert arm.spec == read_spec(SPEC) and arm.scale == pytest.approx(0.3)
    lo, hi = arm.limits()
    assert (ds.q >= lo).all() and (ds.q <= hi).all() and ds.q.max() > 0.9 * hi.max()  # newtons, the full range
    p, R = tip_frames(read_spec(SPEC), ds.q[:20])
    assert np.abs(ds.pose[:20, :3] * 0.3 - p).max() < 1e-12 and np.abs(ds.pose[:20, 3:6] - R[:, :, 2]).max() < 1e-12


def test_info_of_a_spec_and_of_a_soft_model(soft_files: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = cli(capsys, "info", SPEC)
    assert code == 0 and "sag under its weight" in out and "6.7 % of its length" in out and "s2_t2" in out
    code, out, _ = cli(capsys, "info", str(soft_files["res"]))
    assert code == 0 and "PCC model of the soft arm" in out and "soft" in out


def test_solve_open_loop_and_in_the_loop(
    soft_files: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    common = ["--targets", str(soft_files["targets"]), "--position-only", "--iterations", "30", "--restarts", "0"]
    out = tmp_path / "open.parquet"
    code, _, err = cli(
        capsys, "solve", "--model", str(soft_files["model"]), *common, "--no-feedback", "--out", str(out)
    )
    assert code == 0, err
    assert _meta(out)["judged_on"] == "model" and "plant_queries" not in pq.read_schema(out).names
    for model in ("model", "res"):
        out = tmp_path / f"loop-{model}.parquet"
        args = ["--model", str(soft_files[model]), "--plant", SPEC, "--method", "lm", "--inner-steps", "5"]
        code, _, err = cli(capsys, "solve", *args, *common, "--out", str(out))
        assert code == 0, err
        _check_judged_on_the_rod(out)


def test_fd_with_the_rod_as_its_plant(soft_files: dict[str, Path], tmp_path: Path, capsys) -> None:
    out = tmp_path / "fd.parquet"
    args = ["--method", "fd", "--plant", SPEC, "--targets", str(soft_files["targets"]), "--position-only"]
    code, _, err = cli(capsys, "solve", *args, "--iterations", "40", "--out", str(out))
    assert code == 0, err
    t = _check_judged_on_the_rod(out)
    assert np.mean(t["converged"]) == 1.0  # fd reaches every reachable target at 1 mm
    assert min(t["plant_queries"]) > 9  # it pays one row per tendon for its Jacobian


def _check_judged_on_the_rod(out: Path) -> dict:
    t = pq.read_table(out).to_pydict()
    meta = _meta(out)
    assert meta["judged_on"] == "plant" and meta["plant"] == SPEC
    assert meta["plant_queries"] == sum(t["plant_queries"]) > 0
    q = np.array(t["q"])
    p, _ = tip_frames(read_spec(SPEC), q)  # an independent equilibrium of the returned tensions
    assert np.abs(np.array(t["pose_m"]) - p).max() < 1e-9
    err = np.linalg.norm(p - np.array(t["target_m"]), axis=1)
    assert np.abs(err - np.array(t["pos_err_m"])).max() < 1e-9
    assert (np.array(t["converged"]) == (err <= 1e-3)).all()
    return t


def _bad(tmp_path: Path, edit) -> Path:
    d = json.loads(Path(SPEC).read_text())
    edit(d)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))
    return path


@pytest.mark.parametrize(
    ("edit", "words"),
    [
        (lambda d: d["segments"][0].update(length=-0.1), "segments[0].length must be positive"),
        (lambda d: d["segments"][1].update(youngs_modulus=0), "segments[1].youngs_modulus must be positive"),
        (lambda d: d["segments"][2]["tendons"][1].update(offset=0.02), "lies outside the rod of segments[0]"),
        (lambda d: d.update(stiffness=3), "unknown field 'stiffness'"),
    ],
)
def test_bad_specs_refused_by_every_command(tmp_path: Path, capsys, edit, words) -> None:
    bad = _bad(tmp_path, edit)
    out = tmp_path / "out.parquet"
    for args in (
        ["gen-data", "--soft", str(bad), "--samples", "5", "--out", str(out)],
        ["info", str(bad)],
        ["solve", "--method", "fd", "--plant", str(bad), "--pose", "0,0,0.3", "--out", str(out)],
    ):
        code, _, err = cli(capsys, *args)
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and words in lines[0] and "Traceback" not in err, (args, err)
        assert not out.exists()


def test_plant_of_another_arm_is_refused(soft_files: dict[str, Path], tmp_path: Path, capsys) -> None:
    out = tmp_path / "sol.parquet"
    args = ["solve", "--model", str(soft_files["model"]), "--plant", "data/soft/trunk10.json"]
    code, _, err = cli(capsys, *args, "--targets", str(soft_files["targets"]), "--out", str(out))
    assert code == 2 and "has tendon s3_t0, s3_t1" in err and "which the arm lacks" in err and not out.exists()
