"""``dcmik solve`` end to end: outputs, metadata, traces, locks, and bad input (exit 2, no output)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from cli_run import dcmik_in_process

from dcmik_cli.data.datasets import write_parquet
from dcmik_cli.geometry.arms import chain_arm
from dcmik_cli.learning.checkpoint import save_checkpoint
from dcmik_cli.learning.model import ModelConfig, PoseModel
from dcmik_cli.solving.solutions import read_solutions


def run(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    """Run the CLI in this process; returns (exit status, stdout, stderr)."""
    return dcmik_in_process(capsys, "solve", *args)


class _Evil:
    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):  # a pickle that would run code when loaded
        return (Path.touch, (Path(self.marker),))


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("solve")
    arm = chain_arm(2)
    torch.manual_seed(0)
    model = PoseModel(ModelConfig(blocks=2, cells=2, step_width=3))
    paths = {"model": d / "m.pt"}
    save_checkpoint(paths["model"], model, arm, {}, [])
    q = arm.sample_joints(6, np.random.default_rng(0))
    with torch.no_grad():
        pose = arm.forward_kinematics(torch.from_numpy(q)).numpy()
    meta = {"format": 1}
    paths["targets"] = d / "targets.parquet"
    write_parquet(paths["targets"], [{"pose": pose, "q": q}], meta)
    paths["narrow"] = d / "narrow.parquet"
    write_parquet(paths["narrow"], [{"pose": pose[:, :8]}], meta)
    bad = pose.copy()
    bad[2, 5] = np.nan
    paths["nan"] = d / "nan.parquet"
    write_parquet(paths["nan"], [{"pose": bad}], meta)
    paths["start1"] = d / "start1.parquet"
    write_parquet(paths["start1"], [{"q": q[:1] * 0.5}], meta)
    paths["start3"] = d / "start3.parquet"
    write_parquet(paths["start3"], [{"q": q[:3]}], meta)
    paths["notmodel"] = d / "notmodel.pt"
    paths["notmodel"].write_bytes(b"this is not a checkpoint\n" * 10)
    paths["evil"] = d / "evil.pt"
    torch.save({"format": 1, "kind": "dcmik-model", "x": _Evil(str(d / "marker"))}, paths["evil"])
    paths["marker"] = d / "marker"
    return paths


def columns(path: Path) -> dict[str, pa.DataType]:
    schema = pq.read_schema(path)
    return {name: schema.field(name).type for name in schema.names}


def test_exact_on_a_named_chain_writes_the_solution_file(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    out = tmp_path / "sol.parquet"
    code, stdout, err = run(
        capsys,
        "--chain",
        "3",
        "--method",
        "exact",
        "--random",
        "30",
        "--restarts",
        "2",
        "--iterations",
        "100",
        "--out",
        str(out),
    )
    assert code == 0, err
    cols = columns(out)
    assert set(cols) >= {"target", "q", "pose", "pos_err", "rot_err", "iterations", "converged"}
    assert set(cols) - {"target", "q", "pose", "pos_err", "rot_err", "iterations", "converged"} == {
        "target_m",
        "target_quat",
        "pose_m",
        "quat",
        "pos_err_m",
        "position_only",
        "stalled",  # issue 21: the stall stop ended the search
    }  # issue 10: people's units
    assert cols["q"] == pa.list_(pa.float64(), 9) and cols["target"] == pa.list_(pa.float64(), 9)
    assert cols["converged"] == pa.bool_()
    sol = read_solutions(out)
    assert len(sol) == 30 and sol.converged.mean() >= 0.95
    assert sol.arm == chain_arm(3)
    meta = sol.meta
    assert meta["format"] == 1 and meta["model"] is None and meta["seconds"] > 0
    assert meta["solver"]["method"] == "exact" and meta["solver"]["restarts"] == 2
    with torch.no_grad():
        pose = chain_arm(3).forward_kinematics(torch.from_numpy(sol.q)).numpy()
    np.testing.assert_allclose(sol.pose, pose, atol=1e-12)
    for word in ("success", "targets/s", "pos err p95", "iterations median"):
        assert word in stdout


def test_exact_on_a_named_urdf_arm(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    out = tmp_path / "panda.parquet"
    code, _, err = run(
        capsys,
        "--urdf",
        "franka_panda/panda.urdf",
        "--ee-link",
        "panda_hand",
        "--method",
        "exact",
        "--random",
        "20",
        "--restarts",
        "4",
        "--iterations",
        "100",
        "--out",
        str(out),
    )
    assert code == 0, err
    sol = read_solutions(out)
    assert sol.arm.dof == 7 and sol.arm.ee_link == "panda_hand"
    assert sol.converged.mean() >= 0.95


def test_model_solve_with_targets_start_lock_and_trace(
    capsys: pytest.CaptureFixture[str], files: dict[str, Path], tmp_path: Path
) -> None:
    out, trace = tmp_path / "sol.parquet", tmp_path / "trace.parquet"
    code, _, err = run(
        capsys,
        "--model",
        str(files["model"]),
        "--targets",
        str(files["targets"]),
        "--method",
        "lm",
        "--iterations",
        "7",
        "--start",
        str(files["start1"]),
        "--lock",
        "0,4",
        "--restarts",
        "1",
        "--trace",
        str(trace),
        "--trace-q",
        "--out",
        str(out),
    )
    assert code == 0, err
    sol = read_solutions(out)
    start = pq.read_table(files["start1"]).column("q").to_pylist()[0]
    assert np.array_equal(sol.q[:, [0, 4]], np.broadcast_to(np.asarray(start)[[0, 4]], (6, 2)))
    lo, hi = chain_arm(2).limits()
    assert np.all(sol.q >= lo) and np.all(sol.q <= hi)
    assert sol.meta["model"] == str(files["model"])
    assert sol.meta["solver"]["lock"] == [0, 4]
    t = pq.read_table(trace)
    assert t.num_rows == 8 * 6
    assert set(t.column_names) == {"iteration", "target", "pos_err", "rot_err", "q"}
    last = t.filter(pa.compute.equal(t.column("iteration"), 7))
    np.testing.assert_allclose(np.asarray(last.column("pos_err")), sol.pos_err)
    assert json.loads(pq.read_schema(trace).metadata[b"dcmik"])["kind"] == "trace"


def test_gradient_and_no_feedback_run_on_random_targets(
    capsys: pytest.CaptureFixture[str], files: dict[str, Path], tmp_path: Path
) -> None:
    for extra in ([], ["--no-feedback", "--eta", "0.1", "--momentum", "0.3"]):
        out = tmp_path / f"g{len(extra)}.parquet"
        code, _, err = run(
            capsys, "--model", str(files["model"]), "--random", "4", "--iterations", "5", "--out", str(out), *extra
        )
        assert code == 0, err
        sol = read_solutions(out)
        assert len(sol) == 4 and np.all(np.isfinite(sol.q)) and np.all(sol.iterations <= 5)
        assert sol.meta["solver"]["feedback"] is (not extra)


def _bad_cases(f: dict[str, Path]) -> list[tuple[str, list[str]]]:
    m, t = str(f["model"]), str(f["targets"])
    return [
        ("targets too narrow", ["--model", m, "--targets", str(f["narrow"])]),
        ("targets with NaN", ["--model", m, "--targets", str(f["nan"])]),
        ("missing targets file", ["--model", m, "--targets", str(f["targets"]) + ".nope"]),
        ("lock out of range", ["--model", m, "--random", "3", "--lock", "0,6"]),
        ("lock malformed", ["--model", m, "--random", "3", "--lock", "1;2"]),
        ("not a checkpoint", ["--model", str(f["notmodel"]), "--random", "3"]),
        ("untrusted pickle", ["--model", str(f["evil"]), "--random", "3"]),
        ("missing checkpoint", ["--model", m + ".nope", "--random", "3"]),
        ("iterations < 1", ["--model", m, "--random", "3", "--iterations", "0"]),
        ("unknown method", ["--model", m, "--random", "3", "--method", "newton"]),
        ("neither targets nor random", ["--model", m]),
        ("both targets and random", ["--model", m, "--targets", t, "--random", "3"]),
        ("random < 1", ["--model", m, "--random", "0"]),
        ("start rows", ["--model", m, "--targets", t, "--start", str(f["start3"])]),
        ("no model", ["--random", "3"]),
        ("chain with gradient", ["--chain", "3", "--random", "3"]),
        ("negative restarts", ["--model", m, "--random", "3", "--restarts", "-1"]),
        ("step cap of nothing", ["--model", m, "--random", "3", "--step-cap", "0"]),
    ]


@pytest.mark.parametrize("case", range(18))
def test_bad_input_one_line_exit_2_no_output(
    case: int, capsys: pytest.CaptureFixture[str], files: dict[str, Path], tmp_path: Path
) -> None:
    name, args = _bad_cases(files)[case]
    out_dir = tmp_path / "out"
    out = out_dir / "sol.parquet"
    code, stdout, err = run(capsys, *args, "--out", str(out), "--trace", str(out_dir / "trace.parquet"))
    assert code == 2, (name, stdout, err)
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), (name, err)
    assert "Traceback" not in err + stdout
    assert not out.exists(), name
    assert not (out_dir.exists() and list(out_dir.iterdir())), name  # no temporary file either
    assert not files["marker"].exists(), "the pickle ran code"
