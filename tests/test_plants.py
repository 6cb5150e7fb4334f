"""Plants in the loop (issue 11): counted queries, feedback from a biased real arm, the URDF plant,
fd's finite-difference Jacobian, the measured-arm rules and bad plants (one line, exit 2, no output)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from cli_run import dcmik_in_process as cli

from dcmik_cli.data.datasets import FORMAT_VERSION, read_meta, write_parquet
from dcmik_cli.errors import DcmikError
from dcmik_cli.geometry.arms import chain_arm, urdf_arm
from dcmik_cli.geometry.kinematics import pose_errors
from dcmik_cli.solving.plants import plant_from_spec
from dcmik_cli.solving.solvers import Problem, SolveConfig, feedback_gains, pose_weights, solve
from dcmik_cli.solving.solvers.fd import FiniteDifferenceSolver

BIAS = 0.05  # rad on every joint: the "real" chain's calibration error

# A plant in user code: the 2-joint chain with every joint off by BIAS, counting the rows it is asked
# for in a file beside itself (the CLI imports it in-process under a private name).
PLANT = f"""
from pathlib import Path
import numpy as np
import torch
from dcmik_cli.geometry.arms import chain_arm
from dcmik_cli.geometry.units import pose9_to_metres

ARM = chain_arm(2)
LOG = Path(__file__).with_suffix(".count")

def real(q):
    with LOG.open("a") as f:
        f.write(f"{{len(q)}}\\n")
    pose = ARM.forward_kinematics(torch.from_numpy(q + {BIAS})).numpy()
    xyz, quat = pose9_to_metres(ARM, pose)
    return np.concatenate([xyz, quat], 1)

def matrices(q):
    pose = ARM.forward_kinematics(torch.from_numpy(q)).numpy()
    R, p = ARM.end_effector(torch.from_numpy(q))
    T = np.zeros((len(q), 4, 4)); T[:, :3, :3] = R.numpy(); T[:, :3, 3] = p.numpy(); T[:, 3, 3] = 1
    return T

def raises(q):
    raise RuntimeError("the tracker lost the marker\\nsecond line")

def wrong_shape(q):
    return np.zeros((len(q), 6))

def nan(q):
    out = real(q); out[-1, 0] = np.nan
    return out

def not_rotation(q):
    T = matrices(q); T[:, 0, 0] = 2.0
    return T
"""


@pytest.fixture()
def plant_file(tmp_path: Path) -> Path:
    path = tmp_path / "myplant.py"
    path.write_text(PLANT)
    return path


def counted(plant_file: Path) -> int:
    log = plant_file.with_suffix(".count")
    return sum(int(line) for line in log.read_text().split()) if log.exists() else 0


def real_targets(n: int, seed: int = 3) -> np.ndarray:
    """Reachable targets of the biased real chain (joints kept inside the nominal limits)."""
    arm = chain_arm(2)
    q = arm.sample_joints(n, np.random.default_rng(seed)) * 0.8
    return arm.forward_kinematics(torch.from_numpy(q + BIAS)).numpy()


def targets_file(path: Path, pose: np.ndarray) -> Path:
    write_parquet(path, [{"pose": pose}], {"format": FORMAT_VERSION, "kind": "targets"})
    return path


def test_function_plant_counts_and_converts(plant_file: Path) -> None:
    arm = chain_arm(2)
    q = arm.sample_joints(5, np.random.default_rng(0))
    plant = plant_from_spec(f"{plant_file}:real", arm)
    pose = plant(torch.from_numpy(q))
    truth = arm.forward_kinematics(torch.from_numpy(q + BIAS))
    torch.testing.assert_close(pose, truth, atol=1e-12, rtol=0)
    assert plant.queries == 5 == counted(plant_file)
    # (B, 4, 4) matrices mean the same pose
    torch.testing.assert_close(
        plant_from_spec(f"{plant_file}:matrices", arm)(torch.from_numpy(q)), arm.forward_kinematics(torch.from_numpy(q))
    )


def test_feedback_from_the_plant_corrects_a_biased_arm(plant_file: Path) -> None:
    """The nominal kinematics as the model: alone it misses the biased real arm; with the plant's
    measured pose as feedback (eq. 4) lm and gradient reach it, and every plant row is counted."""
    arm = chain_arm(2)
    z = real_targets(20)
    model = arm.forward_kinematics  # a perfect model of the *nominal* arm
    open_loop = solve(arm, z, SolveConfig(method="lm", feedback=False, iterations=100), model=model)
    with torch.no_grad():
        u = arm.forward_kinematics(torch.from_numpy(open_loop.q) + BIAS)
    pe, _ = pose_errors(u, torch.from_numpy(z))
    assert float(pe.min()) > 1e-2  # the bias moves every answer by centimetres
    for method, extra in (("lm", {}), ("gradient", {"iterations": 300})):
        plant = plant_from_spec(f"{plant_file}:real", arm)
        before = counted(plant_file)
        r = solve(arm, z, SolveConfig(method=method, **{"iterations": 100, **extra}), model=model, pose_source=plant)
        assert r.success_rate >= 0.95, (method, r.success_rate)
        # success is judged on the plant: re-measure the answers on the real arm
        with torch.no_grad():
            pe, re = pose_errors(arm.forward_kinematics(torch.from_numpy(r.q) + BIAS), torch.from_numpy(z))
        assert np.array_equal((pe <= 1e-3) & (re <= 0.01), r.converged)
        assert r.plant_queries is not None and int(r.plant_queries.sum()) == plant.queries
        assert plant.queries == counted(plant_file) - before


def test_cli_solve_total_equals_the_plants_count(
    plant_file: Path, tiny_chain_model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    targets = targets_file(tmp_path / "t.parquet", real_targets(6))
    for method, arm_args in (("lm", ["--model", str(tiny_chain_model)]), ("fd", ["--chain", "2"])):
        out = tmp_path / f"{method}.parquet"
        before = counted(plant_file)
        code, stdout, err = cli(
            capsys,
            "solve",
            *arm_args,
            "--method",
            method,
            "--plant",
            f"{plant_file}:real",
            "--targets",
            str(targets),
            "--iterations",
            "30",
            "--restarts",
            "1",
            "--out",
            str(out),
        )
        assert code == 0, err
        calls = counted(plant_file) - before
        meta = read_meta(out)
        assert meta is not None and meta["plant_queries"] == calls and meta["judged_on"] == "plant"
        rows = pq.read_table(out, columns=["plant_queries"]).column(0).to_numpy()
        assert int(rows.sum()) == calls and (rows > 0).all()
        assert "plant queries" in stdout
    # --random targets come from the plant too: counted apart, the total still adds up
    out = tmp_path / "random.json"
    before = counted(plant_file)
    code, _, err = cli(
        capsys,
        "solve",
        "--chain",
        "2",
        "--method",
        "fd",
        "--plant",
        f"{plant_file}:real",
        "--random",
        "4",
        "--iterations",
        "20",
        "--out",
        str(out),
    )
    assert code == 0, err
    rows = [r["plant_queries"] for r in json.loads(out.read_text())]
    meta = json.loads(out.with_name("random.meta.json").read_text())
    assert meta["plant_target_queries"] == 4
    assert sum(rows) + 4 == counted(plant_file) - before == meta["plant_queries"] + 4


def _problem(arm: object, n: int, pose_source: object = None) -> Problem:
    f64 = torch.float64
    return Problem(
        arm=arm,  # type: ignore[arg-type]
        config=SolveConfig(method="fd"),
        model=None,
        model_dtype=f64,
        targets=torch.zeros(n, 9, dtype=f64),
        lower=torch.tensor(arm.lower, dtype=f64),  # type: ignore[attr-defined]
        upper=torch.tensor(arm.upper, dtype=f64),  # type: ignore[attr-defined]
        free=torch.ones(arm.dof, dtype=torch.bool),  # type: ignore[attr-defined]
        locked_values=torch.zeros(n, 0, dtype=f64),
        weights=pose_weights(0.5, f64, "cpu"),
        gains=feedback_gains(1.0, 1.0, f64, "cpu"),
        queries=torch.zeros(n, dtype=torch.long),
        pose_source=pose_source,  # type: ignore[arg-type]
    )


@pytest.mark.parametrize("which", ["chain", "panda-pybullet"])
def test_fd_jacobian_matches_the_analytic_one(which: str) -> None:
    if which == "chain":
        arm, source, tol = chain_arm(3), None, 5e-4
    else:  # PyBullet as the plant: its poses are float32, so the difference quotient is coarser
        arm = urdf_arm("franka_panda/panda.urdf", ee_link="panda_hand")
        source, tol = plant_from_spec("franka_panda/panda.urdf", arm), 5e-3
    q = torch.from_numpy(arm.sample_joints(6, np.random.default_rng(1)) * 0.9)
    problem = _problem(arm, 6, source)
    solver = FiniteDifferenceSolver(problem)
    rows = torch.arange(6)
    u = arm.forward_kinematics(q) if source is None else source(q)
    J = solver.measured_jacobian(rows, q, u)
    _, J_true = arm.jacobian(q)
    torch.testing.assert_close(J, J_true, atol=tol, rtol=0)
    assert problem.queries.tolist() == [arm.dof] * 6  # one perturbed row per joint


def test_urdf_plant_matches_the_arm_by_joint_name(tmp_path: Path) -> None:
    arm = urdf_arm("franka_panda/panda.urdf", ee_link="panda_hand")
    q = arm.sample_joints(4, np.random.default_rng(2))
    with plant_from_spec("franka_panda/panda.urdf", arm) as plant:
        pose = plant(torch.from_numpy(q))
    torch.testing.assert_close(pose, arm.forward_kinematics(torch.from_numpy(q)), atol=1e-6, rtol=0)
    with pytest.raises(DcmikError, match="matched to"):
        plant_from_spec("data/arms/crustcrawler4.urdf", arm)
    with pytest.raises(DcmikError, match="unknown plant_ee_link 'nowhere'") as info:  # the field, not the flag
        plant_from_spec("franka_panda/panda.urdf", arm, ee_link="nowhere")
    assert info.value.fields == ("plant", "plant_ee_link")  # the CLI names both by their flags


@pytest.mark.parametrize(
    "spec, fragment",
    [
        (":raises", "raised RuntimeError: the tracker lost the marker"),
        (":wrong_shape", "returned shape (3, 6)"),
        (":nan", "NaN or infinite values in row 2"),
        (":not_rotation", "not a homogeneous rigid transform"),
        (":missing", "has no function 'missing'"),
        ("nofile.py:real", "file not found"),
        ("plant.txt", "is not a plant"),
    ],
)
def test_bad_plants_are_one_line(
    spec: str, fragment: str, plant_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    full = f"{plant_file}{spec}" if spec.startswith(":") else str(tmp_path / spec)
    out = tmp_path / "sol.parquet"
    code, _, err = cli(
        capsys,
        "solve",
        "--chain",
        "2",
        "--method",
        "fd",
        "--plant",
        full,
        "--random",
        "3",
        "--iterations",
        "5",
        "--out",
        str(out),
    )
    assert code == 2 and err.startswith("error: ") and err.count("\n") == 1 and fragment in err, err
    assert not out.exists()


def test_plant_that_fails_to_import(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "broken.py"
    bad.write_text("import nonexistent_module_xyz\n")
    code, _, err = cli(
        capsys,
        "solve",
        "--chain",
        "2",
        "--method",
        "fd",
        "--plant",
        f"{bad}:f",
        "--random",
        "2",
        "--out",
        str(tmp_path / "s.parquet"),
    )
    assert code == 2 and "ModuleNotFoundError" in err and err.count("\n") == 1


def test_measured_arm_rules(plant_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A model of a measured arm: --no-feedback alone without a plant; exact refused; fd needs a plant."""
    from dcmik_cli.geometry.arms.measured import measured_arm
    from dcmik_cli.learning.checkpoint import save_checkpoint
    from dcmik_cli.learning.model import ModelConfig, PoseModel

    chain = chain_arm(2)
    arm = measured_arm(chain.joint_names, chain.lower, chain.upper, 1.0, label="real-chain")
    model = tmp_path / "m.pt"
    save_checkpoint(model, PoseModel(ModelConfig(blocks=4, cells=1, step_width=1)), arm, {}, [])
    targets = targets_file(tmp_path / "t.parquet", real_targets(3))
    base = ["solve", "--model", str(model), "--targets", str(targets), "--iterations", "3"]
    out = tmp_path / "s.parquet"
    for extra, fragment in (
        ([], "--no-feedback"),
        (["--method", "exact"], "known only by measurement"),
        (["--method", "fd"], "needs --plant"),
    ):
        code, _, err = cli(capsys, *base, *extra, "--out", str(out))
        assert code == 2 and fragment in err and err.count("\n") == 1 and not out.exists(), err
    code, _, err = cli(capsys, *base, "--no-feedback", "--out", str(out))
    assert code == 0, err
    meta = read_meta(out)
    assert meta is not None and meta["judged_on"] == "model" and "plant_queries" not in meta
    code, _, err = cli(capsys, *base, "--method", "lm", "--plant", f"{plant_file}:real", "--out", str(out))
    assert code == 0, err
    # the arm of a measured dataset serves fd without any model
    data = tmp_path / "d.parquet"
    from dcmik_cli.data.datasets import dataset_meta

    write_parquet(data, [{"q": np.zeros((2, 6)), "pose": real_targets(2)}], dataset_meta(arm, {}))
    code, _, err = cli(
        capsys,
        "solve",
        "--data",
        str(data),
        "--method",
        "fd",
        "--plant",
        f"{plant_file}:real",
        "--targets",
        str(targets),
        "--iterations",
        "30",
        "--out",
        str(out),
    )
    assert code == 0, err
    assert read_meta(out)["arm"]["kind"] == "measured"  # type: ignore[index]


def test_eval_with_a_plant(
    plant_file: Path, tiny_chain_model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "eval"
    code, _, err = cli(
        capsys,
        "eval",
        "--model",
        str(tiny_chain_model),
        "--out",
        str(out),
        "--targets",
        "4",
        "--iterations",
        "10",
        "--methods",
        "lm,fd",
        "--plant",
        f"{plant_file}:real",
    )
    assert code == 0, err
    m = json.loads((out / "metrics.json").read_text())
    assert m["judged_on"] == "plant" and set(m["methods"]) == {"lm", "fd"}
    assert all(v["plant_queries_median"] > 0 for v in m["methods"].values())
