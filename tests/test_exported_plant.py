"""The exported model with a plant in the loop, without torch: ``dcmik solve --model F.safetensors --plant P``
(and ``IK.from_model("F.safetensors").solve(plant=...)``) run the model-first policy's numpy rounds around the
plain library's keyed search (:mod:`dcmik_cli.solving.solvers.model_first`) and never import torch. References:
the same solve with the ``.pt`` (its search in the extension's build of the same C functions): the same joints,
moves per target and plant rows, to the bit; the keyed kernels against the reference loop with the same keys;
what stays torch's (the per-step policy) refused in one line. "Without torch": a fresh interpreter whose import
of torch fails (an import hook, so that ``torch`` is never in ``sys.modules``)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from cli_run import ENV, ROOT, dcmik_in_process

from dcmik_cli.cli.app import main
from dcmik_cli.geometry.arms import urdf_arm
from dcmik_cli.kernels import fastkin
from dcmik_cli.learning.checkpoint import save_checkpoint
from dcmik_cli.learning.model import ModelConfig, PoseModel
from dcmik_cli.solving.solvers import SolveConfig, solve
from dcmik_cli.solving.solvers import loop as loop_module
from dcmik_cli.solving.solvers.model_first import target_keys
from dcmik_cli.solving.solvers.plain import solve_plain

BLOCK = """import sys
class _NoTorch:
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ImportError("torch is blocked in this test")
sys.meta_path.insert(0, _NoTorch())
"""
TAIL = "\nassert 'torch' not in sys.modules, 'torch was imported'\n"


def _ready() -> bool:
    lib = fastkin.plain_library()
    return lib is not None and hasattr(lib, "dcmik_gradient_solve_nine") and fastkin.ops() is not None


pytestmark = pytest.mark.kernels(_ready(), f"no plain library: {fastkin.plain_error() or fastkin.build_error()}")


def _panda():
    return urdf_arm("franka_panda/panda.urdf", "panda_hand")


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory, tiny_chain_model: Path) -> dict[str, tuple[Path, Path]]:
    """``name -> (.pt, .safetensors)``: an untrained Panda DCM and the session's trained 2-joint chain DCM."""
    folder = tmp_path_factory.mktemp("exported-plant")
    arm = _panda()
    torch.manual_seed(3)
    model = PoseModel(ModelConfig(cell="dcm", blocks=4, cells=2, step_width=arm.step_width))
    with torch.no_grad():
        model.set_normalisation(torch.full((1,), 0.1), torch.full((1,), 0.7), torch.zeros(9), torch.ones(9) * 0.5)
    pts = {"panda": folder / "panda.pt", "chain": tiny_chain_model}
    save_checkpoint(pts["panda"], model.eval(), arm, {"seed": 0}, [{"epoch": 1, "val_mse": 0.5}])
    out = {}
    for name, pt in pts.items():
        st = folder / f"{name}.safetensors"
        try:
            main(["export", "--model", str(pt), "--out", str(st)])
        except SystemExit as exc:
            assert not exc.code, exc.code
        out[name] = (pt, st)
    return out


@pytest.fixture(scope="module")
def real_panda(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The "real" Panda: PyBullet's, its first joint's origin 2 mm off (a plant the model misses)."""
    import pybullet_data

    data = Path(pybullet_data.getDataPath()) / "franka_panda"
    text = (data / "panda.urdf").read_text().replace("package://meshes", str(data / "meshes"))
    assert 'xyz="0 0 0.333"' in text
    path = tmp_path_factory.mktemp("plant") / "real_panda.urdf"
    path.write_text(text.replace('xyz="0 0 0.333"', 'xyz="0.002 -0.001 0.335"'))
    return path


def _blocked(code: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", BLOCK + code + TAIL], capture_output=True, text=True, env=ENV, cwd=ROOT, timeout=timeout
    )


def _cli_blocked(*args: str) -> subprocess.CompletedProcess[str]:
    return _blocked(f"from dcmik_cli.cli.app import main\ntry:\n    main({list(args)!r})\nexcept SystemExit as e:\n"
                    "    assert not e.code, e.code\n")  # fmt: skip


def _solution(out: Path) -> tuple[Any, dict]:
    """A Parquet solution's table (every column: joints, errors, plant queries) and its metadata but the wall
    time and the model's path."""
    import pyarrow.parquet as pq

    table = pq.read_table(out)
    meta = json.loads(table.schema.metadata[b"dcmik"])
    for key in ("seconds", "model"):
        meta.pop(key, None)
    return table.replace_schema_metadata(None), meta


def _pt_and_st(capsys, models, name: str, tmp_path: Path, *args: str) -> tuple[tuple[Any, dict], tuple[Any, dict]]:
    """The solve with the ``.pt`` in this process (its searches in the extension's keyed kernel: asserted) and
    with the ``.safetensors`` where torch cannot be imported."""
    pt, st = models[name]
    ref_out, out = tmp_path / "pt.parquet", tmp_path / "st.parquet"
    calls: list[int] = []
    real = loop_module.keyed_kernel
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(loop_module, "keyed_kernel", lambda *a: calls.append(len(a[2])) or real(*a))
        code, _, err = dcmik_in_process(capsys, "solve", *args, "--model", str(pt), "--out", str(ref_out))
    assert code == 0, err
    assert calls, "the .pt's model-first search did not run the keyed kernel"
    run = _cli_blocked("solve", *args, "--model", str(st), "--out", str(out))
    assert run.returncode == 0, run.stderr
    return _solution(ref_out), _solution(out)


@pytest.mark.parametrize("method", ["lm", "gradient"])
def test_a_urdf_plant_without_torch_moves_as_the_pt(models, real_panda, method, tmp_path, capsys) -> None:
    args = ("--method", method, "--random", "4", "--seed", "2", "--iterations", "80", "--plant", str(real_panda))
    (ref_table, ref_meta), (table, meta) = _pt_and_st(capsys, models, "panda", tmp_path, *args)
    assert table.equals(ref_table) and meta == ref_meta  # q, errors, plant queries per target: bit for bit
    assert meta["plant_policy"] == "model-first" and meta["judged_on"] == "plant"
    queries = np.asarray(table.column("plant_queries").to_pylist())
    assert queries.min() >= 1 and meta["plant_rows"] == queries.sum() + 4  # the plant's own count (+ targets)


def test_a_function_plant_without_torch_moves_as_the_pt(models, tmp_path, capsys) -> None:
    """The trained chain model and a ``FILE.py:FUNCTION`` plant (numpy: the chain's joints 0.02 rad off), which
    counts the rows it is asked for in a file of its own; lm and gradient."""
    count = tmp_path / "rows.txt"
    plant = tmp_path / "plant.py"
    plant.write_text(
        "import numpy as np\nfrom dcmik_cli.geometry.arms import chain_arm\nfrom dcmik_cli.kernels import fastkin\n"
        "from dcmik_cli.geometry.units import pose9_to_metres\nARM = chain_arm(2)\n"
        f"def real(q):\n    with open({str(count)!r}, 'a') as f:\n        f.write(f'{{len(q)}}\\n')\n"
        "    xyz, quat = pose9_to_metres(ARM, fastkin.plain_fk(ARM, q + 0.02))\n"
        "    return np.concatenate([xyz, quat], 1)\n"
    )
    for method in ("lm", "gradient"):
        rows = []
        results = []
        for model in models["chain"]:
            count.write_text("")
            out = tmp_path / f"{method}-{model.suffix[1:]}.parquet"
            args = ["solve", "--method", method, "--random", "5", "--seed", "4", "--position-only", "--pos-tol", "2e-3"]
            args += ["--plant", f"{plant}:real", "--model", str(model), "--out", str(out)]
            if model.suffix == ".pt":
                code, _, err = dcmik_in_process(capsys, *args)
                assert code == 0, err
            else:
                run = _cli_blocked(*args)
                assert run.returncode == 0, run.stderr
            rows.append(sum(int(n) for n in count.read_text().split()))
            results.append(_solution(out))
        (ref_table, ref_meta), (table, meta) = results
        assert table.equals(ref_table) and meta == ref_meta, method
        queries = np.asarray(table.column("plant_queries").to_pylist())
        assert rows[0] == rows[1] == meta["plant_rows"] == queries.sum() + 5, method  # the plant's own count
        assert np.asarray(table.column("converged").to_pylist()).mean() >= 0.6, method  # a trained model's answers


API = """
import json, numpy as np
from dcmik_cli.application.api import IK
from dcmik_cli.geometry.units import pose9_to_metres
ik = IK.from_model({st!r})
from dcmik_cli.kernels import fastkin
rows = []
def real(q):
    rows.append(len(q))
    xyz, quat = pose9_to_metres(ik.arm, fastkin.plain_fk(ik.arm, q + 0.02))
    return np.concatenate([xyz, quat], 1)
sol = ik.solve(np.array({poses!r}), method="lm", position_only=True, pos_tol_m=2e-3, plant=real)
print(json.dumps({{"q": sol.q.tolist(), "queries": sol.result.plant_queries.tolist(), "rows": sum(rows)}}))
"""


def test_the_api_with_a_plant_without_torch_answers_as_the_pt(models) -> None:
    from dcmik_cli.application.api import IK
    from dcmik_cli.geometry.units import pose9_to_metres

    pt, st = models["chain"]
    ik = IK.from_model(pt)
    xyz, _ = pose9_to_metres(ik.arm, ik.arm.random_targets(4, np.random.default_rng(6))[1])
    rows: list[int] = []

    def real(q: np.ndarray) -> np.ndarray:
        rows.append(len(q))
        a, b = pose9_to_metres(ik.arm, fastkin.plain_fk(ik.arm, q + 0.02))
        return np.concatenate([a, b], 1)

    sol = ik.solve(xyz, method="lm", position_only=True, pos_tol_m=2e-3, plant=real)
    run = _blocked(API.format(st=str(st), poses=xyz.tolist()))
    assert run.returncode == 0, run.stderr
    got = json.loads(run.stdout.strip().splitlines()[-1])
    assert np.array_equal(np.asarray(got["q"]), sol.q)
    assert got["queries"] == sol.result.plant_queries.tolist()
    assert got["rows"] == sum(rows) == sol.result.plant_queries.sum()  # the callable's own count: every move


def test_the_per_step_policy_is_refused_for_an_exported_model(models, real_panda, tmp_path) -> None:
    out = tmp_path / "s.parquet"
    args = ["solve", "--method", "lm", "--random", "2", "--plant", str(real_panda), "--plant-policy", "per-step"]
    args += ["--model", str(models["panda"][1]), "--out", str(out)]
    run = _blocked(f"from dcmik_cli.cli.app import main\nmain({args!r})")
    assert run.returncode == 2 and not out.exists(), run.stderr
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: --plant-policy per-step") and ".pt" in lines[0], lines


def _kinematics(arm):
    """The arm's own kinematics as a pose source: the reference loop's measurement of the kernels' (a pose
    source keeps the solve in the loop)."""
    return lambda q: arm.forward_kinematics(q)


@pytest.mark.parametrize("method", ["exact", "lm"])
def test_the_keyed_kernels_draw_the_loops_restarts(method: str) -> None:
    """Targets keyed by their own poses: the extension's keyed call (``loop.keyed_kernel``), the plain library's
    (``solve_plain``) and the reference loop with the same ``target_keys`` draw the same restarts (which restart
    won, the answers to rounding); the keys are what decides (the index keys win elsewhere), and a target's
    answer is the same alone."""
    arm = _panda()
    torch.manual_seed(0)
    model = None
    if method == "lm":
        model = PoseModel(ModelConfig(cell="dcm", blocks=4, cells=2, step_width=1)).eval()
    q = arm.sample_joints(12, np.random.default_rng(7))
    with torch.no_grad():
        z = arm.forward_kinematics(torch.from_numpy(q)).numpy()
    config = SolveConfig(method=method, restarts=4, iterations=60, patience=5, lazy_restarts=False, pos_tol=1e-6,
                         rot_tol=1e-5)  # fmt: skip
    keys = target_keys(z, config.seed)
    calls: list[str] = []
    real = loop_module.keyed_kernel
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(loop_module, "keyed_kernel", lambda *a: calls.append("keyed") or real(*a))
        kernel = solve(arm, z, config, model=model, target_keys=keys)
    assert calls == ["keyed"]  # the compiled call ran, with the keys
    loop = solve(arm, z, config, model=model, target_keys=keys, pose_source=_kinematics(arm))
    assert np.array_equal(kernel.restart, loop.restart) and (kernel.restart > 0).any()
    # exact: float64 throughout; lm: the model's float32 Jacobians, the loop's to rounding that 60 steps grow
    np.testing.assert_allclose(kernel.q, loop.q, rtol=0, atol=1e-7 if method == "exact" else 1e-4)
    np.testing.assert_array_equal(kernel.plant_queries, loop.plant_queries)
    indexed = solve(arm, z, config, model=model)
    assert not np.array_equal(indexed.q, kernel.q)  # the index keys draw other restarts
    alone = solve(arm, z[5:6], config, model=model, target_keys=keys[5:6])
    assert np.array_equal(alone.q[0], kernel.q[5]) and alone.restart[0] == kernel.restart[5]
    if method == "exact":  # the plain library's keyed call: the extension's build, bit for bit
        plain = solve_plain(arm, z, config, target_keys=keys)
        assert plain is not None and np.array_equal(plain.q, kernel.q) and np.array_equal(plain.restart, kernel.restart)


@pytest.mark.parametrize("suffix", [".pt", ".safetensors"])
def test_a_trace_of_the_model_first_policy_is_refused_before_the_plant_moves(models, suffix, tmp_path, capsys) -> None:
    """Model-first has no per-step trace to write: ``--trace`` is refused in one line before the plant is
    asked for a row (the plant counts its rows in a file of its own), with either model file."""
    count, plant = tmp_path / "rows.txt", tmp_path / "plant.py"
    plant.write_text(
        "import numpy as np\n"
        f"def real(q):\n    open({str(count)!r}, 'a').write(f'{{len(q)}}\\n')\n"
        "    return np.tile([0.1, 0.0, 0.2, 0.0, 0.0, 0.0, 1.0], (len(q), 1))\n"
    )
    out, trace = tmp_path / "s.parquet", tmp_path / "t.parquet"
    args = ["solve", "--method", "lm", "--random", "2", "--position-only", "--plant", f"{plant}:real"]
    args += ["--model", str(models["chain"][suffix == ".safetensors"]), "--out", str(out)]
    code, _, err = dcmik_in_process(capsys, *args, "--trace", str(trace))
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: --trace"), err
    assert "--plant-policy per-step" in lines[0] and not out.exists() and not trace.exists()
    assert not count.exists(), "the plant moved before the refusal"
    code, _, err = dcmik_in_process(capsys, *args)  # the same solve without a trace moves it
    assert code == 0 and count.read_text().strip(), err


def test_fd_on_a_measured_arm_with_an_exported_model_measures_as_the_pt(real_panda, tmp_path, capsys) -> None:
    """``fd`` on an arm known only by measurement runs per-step on the plant and never steps through the
    model: the ``.safetensors`` of the arm's model is not refused for it, and answers as its ``.pt``."""
    from dcmik_cli.geometry.arms.measured import measured_arm

    panda = _panda()
    arm = measured_arm(panda.joint_names, panda.lower, panda.upper, panda.scale, label="lab-arm")
    torch.manual_seed(1)
    model = PoseModel(ModelConfig(cell="dcm", blocks=4, cells=2, step_width=arm.step_width)).eval()
    pt, st = tmp_path / "lab.pt", tmp_path / "lab.safetensors"
    save_checkpoint(pt, model, arm, {"seed": 0}, [{"epoch": 1, "val_mse": 0.5}])
    assert dcmik_in_process(capsys, "export", "--model", str(pt), "--out", str(st))[0] == 0
    args = ["solve", "--method", "fd", "--random", "2", "--iterations", "20", "--plant", str(real_panda)]
    args += ["--plant-ee-link", "panda_hand"]
    got = []
    for model_file in (pt, st):
        out = tmp_path / f"{model_file.suffix[1:]}.parquet"
        code, _, err = dcmik_in_process(capsys, *args, "--model", str(model_file), "--out", str(out))
        assert code == 0, err
        got.append(_solution(out))
    (table, meta), (ref_table, ref_meta) = got
    assert table.equals(ref_table) and meta == ref_meta and meta["plant_policy"] == "per-step"
