"""The learned solve without torch: ``dcmik solve --model FILE.safetensors --method lm`` (and ``IK.from_model``)
read the exported file with numpy (:mod:`dcmik_cli.learning.exported_net`) and solve in the plain compiled library
(:mod:`dcmik_cli.solving.solvers.plain`). References: the same command with the ``.pt`` (torch, its extension's
kernel): the same files byte for byte, model path and wall time aside. "Without torch" is tested with torch
unimportable (``sys.modules["torch"] = None`` in a fresh interpreter); a setting the plain engine declines
takes the torch model of the same file; a file that lies about itself is refused in one line."""

from __future__ import annotations

import json
import struct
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
from dcmik_cli.learning.checkpoint import load_checkpoint, save_checkpoint
from dcmik_cli.learning.exported_net import ExportedNet, exported_net
from dcmik_cli.learning.model import ModelConfig, PoseModel
from dcmik_cli.solving.solvers import SolveConfig, fast_exact
from dcmik_cli.solving.solvers.engines import choose

UR5 = Path(__file__).parent / "data" / "ur5.urdf"
BLOCK = "import sys\nsys.modules['torch'] = None  # import torch: ModuleNotFoundError\n"


def _plain_lm() -> bool:
    lib = fastkin.plain_library()
    return lib is not None and hasattr(lib, "dcmik_lm_solve_nine") and fastkin.ops() is not None


pytestmark = pytest.mark.kernels(_plain_lm(), f"no plain lm solve: {fastkin.plain_error() or fastkin.build_error()}")


def _model(arm, cell: str, seed: int) -> PoseModel:
    torch.manual_seed(seed)
    model = PoseModel(ModelConfig(cell=cell, blocks=4, cells=2, step_width=arm.step_width))
    with torch.no_grad():  # a normalisation that is not the identity, as a trained model's
        w = arm.step_width
        model.set_normalisation(torch.full((w,), 0.1), torch.full((w,), 0.7), torch.zeros(9), torch.ones(9) * 0.5)
    return model.eval()


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory, tiny_chain_model: Path) -> dict[str, tuple[Path, Path]]:
    """``name -> (.pt, .safetensors)``: the session's trained chain DCM, an untrained Panda DCM (and the same
    saved in float64: loaded as float32, as every checkpoint), a UR5 LSTM (full-turn joints)."""
    folder = tmp_path_factory.mktemp("exported-solve")
    pts = {"chain-dcm": tiny_chain_model}
    for name, arm, cell in (("panda-dcm", urdf_arm("franka_panda/panda.urdf", "panda_hand"), "dcm"),
                            ("ur5-lstm", urdf_arm(str(UR5), "tool0"), "lstm")):  # fmt: skip
        pts[name] = folder / f"{name}.pt"
        save_checkpoint(pts[name], _model(arm, cell, len(pts)), arm, {"seed": 0}, [{"epoch": 1, "val_mse": 0.5}])
    pts["panda-dcm64"] = folder / "panda-dcm64.pt"
    panda = load_checkpoint(pts["panda-dcm"])
    with torch.no_grad():  # float64 weights that float32 does not hold exactly
        model = panda.model.double()
        model.layer1.weight.add_(1e-9)
    save_checkpoint(pts["panda-dcm64"], model, panda.arm, {"seed": 0}, [])
    out = {}
    for name, pt in pts.items():
        st = folder / f"{name}.safetensors"
        try:
            main(["export", "--model", str(pt), "--out", str(st)])  # the command users run
        except SystemExit as exc:
            assert not exc.code, exc.code
        out[name] = (pt, st)
    return out


def _blocked(code: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    """``code`` in a fresh interpreter where torch cannot be imported."""
    return subprocess.run(
        [sys.executable, "-c", BLOCK + code], capture_output=True, text=True, env=ENV, cwd=ROOT, timeout=timeout
    )


def _cli_blocked(*args: str) -> subprocess.CompletedProcess[str]:
    return _blocked(f"from dcmik_cli.cli.app import main\nmain({list(args)!r})\n")


def _files(out: Path) -> tuple[Any, dict]:
    """The solution file's bytes (a Parquet file's table, its metadata apart) and its metadata but the wall
    time and the model's path."""
    if out.suffix == ".parquet":
        import pyarrow.parquet as pq

        table = pq.read_table(out)
        meta = json.loads(table.schema.metadata[b"dcmik"])
        data = table.replace_schema_metadata(None)  # compared by value (Table.__eq__), column by column
    else:
        meta = json.loads(out.with_name(out.stem + ".meta.json").read_text()) if out.suffix == ".json" else {}
        data = out.read_bytes()
    for key in ("seconds", "model"):
        meta.pop(key, None)
    return data, meta


def test_the_exported_net_holds_the_torch_models_kernel_arrays(models) -> None:
    """The 13 arrays bit for bit those the torch model hands its kernel (``model_tensors``), its parameter
    count, and the torch model's Jacobian mode for every joint count."""
    for name, (pt, st) in models.items():
        net, torch_model = exported_net(st), load_checkpoint(pt).model
        assert isinstance(net, ExportedNet), name
        ref = fast_exact.model_tensors(torch_model, net.arm.dof, SolveConfig(method="lm"))
        assert ref is not None and len(ref) == len(net.net) == 13
        for a, b in zip(net.net, ref, strict=True):
            assert a.dtype == b.numpy().dtype and a.shape == tuple(b.shape) and np.array_equal(a, b.numpy()), name
        assert net.weights == sum(p.numel() for p in torch_model.parameters())
        w = net.step_width
        for dof in range(w, 31, w):
            assert net.jacobian_mode(dof) == torch_model.jacobian_mode(dof), (name, dof)
        assert net.arm == load_checkpoint(pt).arm


SOLVES = [
    ("--random", "5", "--seed", "1"),
    ("--random", "7", "--seed", "2", "--restarts", "2", "--eager-restarts", "--iterations", "40"),
    ("--random", "3", "--seed", "4", "--position-only", "--lock", "0"),
]


@pytest.mark.parametrize("name", ["chain-dcm", "panda-dcm", "ur5-lstm", "panda-dcm64"])
@pytest.mark.parametrize("extra", SOLVES)
def test_the_lm_solve_without_torch_writes_what_the_pt_writes(models, name, extra, tmp_path, capsys) -> None:
    pt, st = models[name]
    args = ["solve", "--method", "lm", *extra]
    ref_out, out = tmp_path / "pt" / "s.json", tmp_path / "st" / "s.json"
    ref_out.parent.mkdir(), out.parent.mkdir()
    code, _, err = dcmik_in_process(capsys, *args, "--model", str(pt), "--out", str(ref_out))
    assert code == 0, err
    run = _cli_blocked(*args, "--model", str(st), "--out", str(out))  # torch unimportable: the plain engine ran
    assert run.returncode == 0, run.stderr
    assert _files(out) == _files(ref_out)


def test_a_pose_from_the_shell_and_a_csv(models, tmp_path, capsys) -> None:
    pt, st = models["panda-dcm"]
    for suffix, extra in ((".json", ("--pose", "0.5,0.1,0.4,1,0,0,0")), (".csv", ("--pose", "0.4,0.1,0.5"))):
        ref_out, out = tmp_path / f"pt{suffix}", tmp_path / f"st{suffix}"
        code, _, err = dcmik_in_process(
            capsys, "solve", "--method", "lm", *extra, "--model", str(pt), "--out", str(ref_out)
        )
        assert code == 0, err
        run = _cli_blocked("solve", "--method", "lm", *extra, "--model", str(st), "--out", str(out))
        assert run.returncode == 0, run.stderr
        assert out.read_bytes() == ref_out.read_bytes()


def test_more_targets_than_the_kernel_takes_solve_as_the_pt_does(models, tmp_path, capsys) -> None:
    """Above ``LM_MAX_TARGETS`` the torch model's lm runs in the loop: so does the exported one's (torch
    imported), with the same answers; the kernel's would differ in their rounding."""
    pt, st = models["chain-dcm"]
    n = fast_exact.LM_MAX_TARGETS + 2
    net = exported_net(st)
    assert choose(net.arm, SolveConfig(method="lm"), "cpu", None, net, n) == "loop"
    assert choose(net.arm, SolveConfig(method="lm"), "cpu", None, net, n - 3) == "plain"
    outs = []
    for model in (pt, st):
        out = tmp_path / f"{model.suffix[1:]}.json"
        args = ("solve", "--method", "lm", "--random", str(n), "--iterations", "30", "--model", str(model))
        code, _, err = dcmik_in_process(capsys, *args, "--out", str(out))
        assert code == 0, err
        outs.append(_files(out))
    assert outs[0] == outs[1]
    # ... unless its Jacobians are few: the kernel takes any count then, and so does the plain library
    args = ("solve", "--method", "lm", "--random", str(n), "--iterations", "30", "--jacobian-every", "5")
    code, _, err = dcmik_in_process(capsys, *args, "--model", str(pt), "--out", str(tmp_path / "pt5.json"))
    assert code == 0, err
    run = _cli_blocked(*args, "--model", str(st), "--out", str(tmp_path / "st5.json"))
    assert run.returncode == 0, run.stderr
    assert _files(tmp_path / "st5.json") == _files(tmp_path / "pt5.json")


DECLINED = [
    ("--method", "gradient", "--iterations", "20", "--no-feedback"),  # the plain gradient's: feedback only
    ("--method", "gradient", "--iterations", "20", "--inner-steps", "2"),
    ("--method", "lm", "--start-pool", "16"),  # the pool is ranked by the torch model
    ("--method", "lm", "--inner-steps", "2"),
    ("--method", "lm", "--no-feedback"),
    ("--method", "lm", "--tool", "0,0,0.1"),
]


@pytest.mark.parametrize("extra", DECLINED)
def test_settings_the_plain_engine_declines_take_the_torch_model(models, extra, tmp_path, capsys) -> None:
    pt, st = models["panda-dcm"]
    outs = []
    for model in (pt, st):
        out = tmp_path / f"{model.suffix[1:]}.json"
        args = ("solve", *extra, "--random", "4", "--seed", "3", "--model", str(model), "--out", str(out))
        code, _, err = dcmik_in_process(capsys, *args)
        assert code == 0, err
        outs.append(_files(out))
    assert outs[0] == outs[1]
    run = _cli_blocked(*args)  # the exported model's: the torch path, which cannot import torch here
    assert run.returncode != 0 and "torch" in run.stderr, run.stderr


def test_a_trace_takes_the_torch_model_and_a_plant_solves_as_the_pt(models, tmp_path, capsys) -> None:
    """A trace takes the torch model of the file; a plant (model-first) the plain library's keyed search
    (tests/test_exported_plant.py runs it without torch): either answers as the `.pt`."""
    pt, st = models["panda-dcm"]
    plant = tmp_path / "plant.py"
    plant.write_text(
        "import numpy as np\nimport torch\nfrom dcmik_cli.geometry.arms import urdf_arm\n"
        "from dcmik_cli.geometry.units import pose9_to_metres\n"
        "ARM = urdf_arm('franka_panda/panda.urdf', ee_link='panda_hand')\n"
        "def f(q):\n    xyz, quat = pose9_to_metres(ARM, ARM.forward_kinematics(torch.from_numpy(q + 0.01)).numpy())\n"
        "    return np.concatenate([xyz, quat], 1)\n"
    )
    for extra in (("--trace", "TRACE"), ("--plant", f"{plant}:f", "--iterations", "20")):
        outs = []
        for model in (pt, st):
            out = tmp_path / f"{model.suffix[1:]}.json"
            trace = tmp_path / f"{model.suffix[1:]}-trace.parquet"
            args = [a.replace("TRACE", str(trace)) for a in extra]
            code, _, err = dcmik_in_process(
                capsys, "solve", "--method", "lm", *args, "--random", "3", "--model", str(model), "--out", str(out)
            )
            assert code == 0, err
            outs.append((_files(out), _files(trace) if trace.exists() else None))
        assert outs[0] == outs[1], extra
    run = _cli_blocked(
        "solve", "--method", "gradient", "--no-feedback", "--random", "2", "--model", str(st),
        "--out", str(tmp_path / "g.json"),
    )  # fmt: skip
    assert run.returncode != 0 and "torch" in run.stderr  # open-loop gradient needs torch: not importable here


API = """
import json, numpy as np
from dcmik_cli.application.api import IK
ik = IK.from_model({st!r})
poses = np.array({poses!r})
out = {{}}
for n in (2, 70):  # the per-call path (at most FAST_ROWS poses) and the application layer's
    sol = ik.solve(poses[:n], method="lm", iterations=30)
    out[n] = {{k: getattr(sol, k).tolist() for k in {fields!r}}}
out["plans"] = [type(plan).__name__ for plan in ik._plans.values()]  # the per-call path's, for the 2 poses
print(json.dumps(out))
"""


def test_the_api_without_torch_answers_as_the_pt(models, capsys) -> None:
    from dcmik_cli.application.api import IK
    from dcmik_cli.geometry.units import pose9_to_metres

    pt, st = models["panda-dcm"]
    ik = IK.from_model(pt)
    xyz, quat = pose9_to_metres(ik.arm, ik.arm.random_targets(70, np.random.default_rng(5))[1])
    poses = np.concatenate([xyz, quat], 1)
    fields = ("q", "converged", "pos_err_m", "rot_err", "xyz", "quat", "iterations")
    run = _blocked(API.format(st=str(st), poses=poses.tolist(), fields=fields))
    assert run.returncode == 0, run.stderr
    got = json.loads(run.stdout.strip().splitlines()[-1])
    assert got.pop("plans") == ["PlainMetresSolve"]  # 2 poses: one call of the plain library's metres solve
    for n in (2, 70):
        sol = ik.solve(poses[:n], method="lm", iterations=30)
        for key, value in got[str(n)].items():
            assert np.array_equal(np.asarray(value), getattr(sol, key)), (n, key)


def _header(st: Path) -> tuple[dict, bytes]:
    raw = st.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    return json.loads(raw[8 : 8 + n]), raw[8 + n :]


def _write(path: Path, header: dict, data: bytes) -> Path:
    text = json.dumps(header).encode()
    path.write_bytes(struct.pack("<Q", len(text)) + text + data)
    return path


def test_a_file_that_lies_is_refused_in_one_line_without_torch(models, tmp_path, capsys) -> None:
    st = models["chain-dcm"][1]
    header, data = _header(st)
    name = next(k for k in header if k.endswith("layer1.weight"))
    bad = {}
    bad["cut"] = tmp_path / "cut.safetensors"
    bad["cut"].write_bytes(st.read_bytes()[:-50])
    lie = json.loads(json.dumps(header))
    lie[name]["data_offsets"][1] += 4
    bad["offsets"] = _write(tmp_path / "offsets.safetensors", lie, data)
    wrong = json.loads(json.dumps(header))
    wrong[name]["dtype"] = "F64"
    bad["dtype"] = _write(tmp_path / "dtype.safetensors", wrong, data)
    unknown = json.loads(json.dumps(header))
    unknown[name]["dtype"] = "Q7"
    bad["unknown"] = _write(tmp_path / "unknown.safetensors", unknown, data)
    overlap = json.loads(json.dumps(header))
    other = next(k for k in header if k.endswith("out.bias"))
    overlap[other]["data_offsets"] = overlap[name]["data_offsets"][:1] * 1 + [overlap[name]["data_offsets"][0] + 36]
    bad["overlap"] = _write(tmp_path / "overlap.safetensors", overlap, data)
    bad["shape"] = _write(tmp_path / "shape.safetensors", {**header, name: {**header[name], "shape": [-1]}}, data)
    for why, path in bad.items():
        out = tmp_path / f"{why}.json"
        run = _cli_blocked("solve", "--method", "lm", "--random", "2", "--model", str(path), "--out", str(out))
        lines = run.stderr.strip().splitlines()
        assert run.returncode == 2 and len(lines) == 1 and "not a readable safetensors file" in lines[0], (
            why,
            run.stderr,
        )
        assert not out.exists()


def test_make_bench_times_the_exported_lm_solve_beside_the_pt() -> None:
    """``make bench``'s start-up rows (pipelines/bench_startup.py): the exported model's lm solve judged by the
    goal, the ``.pt``'s timed beside it as the reference."""
    from pipelines import bench_goals
    from pipelines.bench_startup import startup_commands

    commands = startup_commands(Path("one.json"), Path("/tmp/panda-model.pt"))
    assert [(label.split()[:4], judged) for label, _, judged in commands[2:]] == [
        (["dcmik", "solve", "--model", "panda-model.safetensors"], True),
        (["dcmik", "solve", "--model", "panda-model.pt"], False),
    ]
    assert "/tmp/panda-model.safetensors" in commands[2][1] and "lm" in commands[2][1]
    rows = [{"command": label, "wall_s": 0.7, "cpu_s": 0.6, "runs": 5, "judged": j} for label, _, j in commands]
    rows[3]["wall_s"] = 2.5  # the torch path's start-up: not judged
    goal = bench_goals._startup_goal(rows)
    assert goal["met"] and "exported model's one-target lm solve 0.70 s" in goal["detail"], goal
    rows[2]["wall_s"] = 1.2
    assert not bench_goals._startup_goal(rows)["met"]


def test_the_bench_rows_run_from_the_shell(models) -> None:
    """The start-up rows with a model (one run each): the export made inside the bench run, all four timed."""
    from pipelines.bench_startup import startup_rows

    rows = startup_rows(runs=1, model=models["panda-dcm"][0])
    assert [(r["command"].split()[2], r["judged"]) for r in rows[2:]] == [
        ("--model", True),
        ("--model", False),
    ] and "safetensors" in rows[2]["command"]
    assert all(r["wall_s"] > 0 and r["cpu_s"] > 0 and r["runs"] == 1 for r in rows)
