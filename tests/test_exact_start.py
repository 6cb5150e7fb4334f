"""``exact_start`` (``--exact-start``): a learned solve that begins at the exact solve's answer on the arm's
own kinematics. References: the two solves made one after the other by hand (the loop's, the plain
library's and the API's per-call path each equal theirs bit for bit), the ``.pt`` against its
``.safetensors`` with torch unimportable, and the settings each method reads."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from cli_run import ENV, ROOT, dcmik_in_process

from dcmik_cli.application.api import IK
from dcmik_cli.application.percall import SeededSolve
from dcmik_cli.cli.app import main
from dcmik_cli.errors import FieldError
from dcmik_cli.geometry.arms import urdf_arm
from dcmik_cli.learning.checkpoint import load_checkpoint, save_checkpoint
from dcmik_cli.learning.model import ModelConfig, PoseModel
from dcmik_cli.solving.solvers import SolveConfig, exact_start, loop

BLOCK = "import sys\nsys.modules['torch'] = None  # import torch: ModuleNotFoundError\n"


@pytest.fixture(scope="module")
def panda_models(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """An untrained Panda DCM (``.pt``) and its export: the solves differ from exact's, which is all it takes."""
    folder = tmp_path_factory.mktemp("exact-start")
    arm = urdf_arm("franka_panda/panda.urdf", "panda_hand")
    torch.manual_seed(0)
    model = PoseModel(ModelConfig(cell="dcm", blocks=4, cells=2, step_width=arm.step_width)).eval()
    pt, st = folder / "panda.pt", folder / "panda.safetensors"
    save_checkpoint(pt, model, arm, {"seed": 0}, [{"epoch": 1, "val_mse": 0.5}])
    try:
        main(["export", "--model", str(pt), "--out", str(st)])
    except SystemExit as exc:
        assert not exc.code, exc.code
    return pt, st


def _targets(arm, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    _, z = arm.random_targets(n, rng)
    return z, arm.sample_joints(n, rng)


def test_the_seed_reads_exacts_settings_and_the_learned_methods_own_at_their_defaults() -> None:
    config = SolveConfig(method="lm", restarts=2, damping=0.05, jacobian_every=4, inner_steps=3, exact_start=True)
    first = exact_start.exact_config(config)
    assert (first.method, first.restarts, first.damping, first.exact_start) == ("exact", 2, 0.05, False)
    assert (first.jacobian_every, first.inner_steps) == (1, 1)  # lm's own: the defaults
    assert exact_start.learned_config(config) == dataclasses.replace(config, exact_start=False)
    assert exact_start.wanted(config) and not exact_start.wanted(dataclasses.replace(config, method="exact"))


@pytest.mark.parametrize("method", ["lm", "gradient"])
def test_the_loop_is_the_exact_solve_then_the_learned_one(tiny_chain_model, method) -> None:
    loaded = load_checkpoint(tiny_chain_model)
    arm, model = loaded.arm, loaded.model
    z, start = _targets(arm, 6, 1)
    config = SolveConfig(method=method, restarts=2, iterations=60, exact_start=True)
    got = loop.solve(arm, z, config, model, start)
    seed = loop.solve(arm, z, exact_start.exact_config(config), None, start)
    then = loop.solve(arm, z, exact_start.learned_config(config), model, seed.q)
    assert np.array_equal(got.q, then.q) and np.array_equal(got.converged, then.converged)
    assert np.array_equal(got.iterations, seed.iterations + then.iterations)
    alone = loop.solve(arm, z, exact_start.learned_config(config), model, start)
    assert not np.array_equal(alone.q, got.q)  # the seed changed where the learned solve began


def test_the_api_per_call_path_runs_both_plans(panda_models) -> None:
    pt, _ = panda_models
    ik = IK.from_model(pt)
    _, start = _targets(ik.arm, 3, 2)
    xyz, quat = ik.fk(start[::-1].copy())  # reachable poses in metres, away from the starts
    poses = np.concatenate([xyz, quat], 1)
    for i in range(len(poses)):
        got = ik.solve(poses[i], method="lm", start=start[(i + 1) % 3], exact_start=True)
        assert any(isinstance(p, SeededSolve) for p in ik._plans.values())  # the per-call path ran
        seed = ik.solve(poses[i], method="exact", start=start[(i + 1) % 3])
        then = ik.solve(poses[i], method="lm", start=seed.q[0])
        assert np.array_equal(got.q, then.q) and np.array_equal(got.iterations, seed.iterations + then.iterations)
        assert got.meta["solver"]["exact_start"] is True


def test_the_exported_model_without_torch_writes_what_the_pt_writes(panda_models, tmp_path, capsys) -> None:
    pt, st = panda_models
    args = ["solve", "--method", "lm", "--exact-start", "--random", "5", "--seed", "3", "--restarts", "1"]
    ref_out, out = tmp_path / "pt.json", tmp_path / "st.json"
    code, _, err = dcmik_in_process(capsys, *args, "--model", str(pt), "--out", str(ref_out))
    assert code == 0, err
    code = f"from dcmik_cli.cli.app import main\nmain({[*args, '--model', str(st), '--out', str(out)]!r})\n"
    run = subprocess.run([sys.executable, "-c", BLOCK + code], capture_output=True, text=True, env=ENV, cwd=ROOT)
    assert run.returncode == 0, run.stderr
    assert out.read_bytes() == ref_out.read_bytes()


def test_an_arm_known_only_by_measurement_is_refused() -> None:
    measured = SimpleNamespace(has_kinematics=False, name="lab-arm")
    with pytest.raises(FieldError, match=r"exact.start.*known only by measurement"):
        exact_start.check(measured, SolveConfig(method="lm", exact_start=True))
    exact_start.check(measured, SolveConfig(method="exact", exact_start=True))  # exact ignores it, as others' settings


def test_a_measured_arms_model_is_refused_in_one_line_before_any_guidance(tmp_path, capsys) -> None:
    """The CLI's refusal comes before the warnings a solve on the model alone would print: one line, exit 2,
    nothing written (a model whose validation error draws the uncorrected-model warning)."""
    from dcmik_cli.geometry.arms.measured import measured_arm

    panda = urdf_arm("franka_panda/panda.urdf", "panda_hand")
    arm = measured_arm(panda.joint_names, panda.lower, panda.upper, panda.scale, label="lab-arm")
    torch.manual_seed(0)
    model = PoseModel(ModelConfig(cell="dcm", blocks=4, cells=2, step_width=arm.step_width)).eval()
    pt, targets, out = tmp_path / "lab.pt", tmp_path / "t.csv", tmp_path / "s.csv"
    save_checkpoint(pt, model, arm, {"seed": 0}, [{"epoch": 1, "val_mse": 0.5, "val_pos_median": 0.3}])
    targets.write_text("x,y,z\n0.3,0.1,0.5\n")
    args = ["solve", "--model", str(pt), "--method", "lm", "--targets", str(targets), "--no-feedback"]
    args += ["--out", str(out)]
    code, _, err = dcmik_in_process(capsys, *args)
    assert code == 0 and "warning" in err, err  # the guidance the refusal must not follow
    out.unlink()
    code, _, err = dcmik_in_process(capsys, *args, "--exact-start")
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: --exact-start"), err
    assert "known only by measurement" in lines[0] and not out.exists()
