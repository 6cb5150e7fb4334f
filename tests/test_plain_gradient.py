"""The gradient method in the plain library (``dcmik_gradient_solve_nine``: solvers/gradient.py's step in
fastkin.cpp's loop, feedback and one inner step) against the reference torch loop (``loop.solve`` with the torch
model, the compiled engine turned off), and ``dcmik solve --model FILE.safetensors --method gradient`` without torch
against the ``.pt``'s solve, which runs the same function (the extension's build, the torch model's arrays): to the
bit. How far that moved the ``.pt``'s gradient answers from the loop's (few targets): below.

How close they can be: the arithmetic is not the same. Between metric refreshes the loop back-propagates
through the model, the kernel multiplies its forward-mode Jacobian (``Jᵀ M (y − z̃)``, the same gradient to
rounding); the metric's eigenpairs are LAPACK's there and a Jacobi solve's here; and in float32 the two
Jacobians are two float32 computations. Measured (Panda, untrained models, 8–12 targets): float64 models stay
within 1e-9 rad of the loop for the first dozen iterations (3e-11 to 9e-10), with every counter equal, and then
drift apart as the solve amplifies rounding (1e-8 to 4e-8 after 25 iterations, radians for searches that never
converge); float32 models differ by 1e-6 rad after the first step already (the two float32 Jacobians) and by up
to 3e-4 rad after 25. The tests hold each to what it reaches, and say so: 1e-9 where the arithmetic allows it."""

from __future__ import annotations

import ctypes
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from cli_run import ENV, ROOT, dcmik_in_process
from kernels import need

from dcmik_cli.cli.app import main
from dcmik_cli.geometry.arms import urdf_arm
from dcmik_cli.kernels import fastkin
from dcmik_cli.learning.checkpoint import load_checkpoint
from dcmik_cli.learning.exported_net import exported_net
from dcmik_cli.learning.model import ModelConfig, PoseModel
from dcmik_cli.solving.solvers import SolveConfig, fast_exact
from dcmik_cli.solving.solvers.engines import choose
from dcmik_cli.solving.solvers.loop import solve
from dcmik_cli.solving.starts import default_start

pytestmark = pytest.mark.kernels(fastkin.ops() is not None, f"no compiled kinematics: {fastkin.build_error()}")

PANDA = ("franka_panda/panda.urdf", "panda_hand")
COUNTERS = ("iterations", "converged", "restart", "stalled", "plant_queries")
SETTINGS = {
    "defaults": {},  # metric_every 10
    "metric every iteration": {"metric_every": 1},
    "lazy restarts": {"restarts": 2, "lazy_restarts": True, "patience": 3},
    "a locked joint": {"lock": (1,), "restarts": 1},
}


def _plain() -> ctypes.CDLL:
    lib = fastkin.plain_library()
    need(lib is not None, f"the plain library did not build: {fastkin.plain_error()}")
    return lib


def _model(cell: str, dtype: torch.dtype) -> PoseModel:
    torch.manual_seed(3)
    model = PoseModel(ModelConfig(cell=cell, blocks=5, cells=2, step_width=1)).to(dtype)
    with torch.no_grad():  # a normalisation that is not the identity, as a trained model's
        model.set_normalisation(torch.full((1,), 0.1), torch.full((1,), 1.7), torch.randn(9) * 0.1, torch.rand(9) + 0.5)
    return model.eval()


def _plain_gradient(arm, config: SolveConfig, model, targets: np.ndarray, base: np.ndarray, feedback: int = 1):
    """dcmik_gradient_solve_nine's answers (a SolveResult; whole turns are the caller's: Panda has none),
    the torch model's 13 arrays passed as the exported model's are; ``(rc, result)``."""
    N, dof, L = len(targets), arm.dof, config.iterations + 1
    free, weights, gains, fparams, iparams = fast_exact._settings_arrays(arm, config)
    assert len(fparams) == 9 and len(iparams) == 14  # gradient's settings appended to lm's
    iparams = iparams.copy()
    iparams[12] = feedback
    lo, hi = fast_exact._limits_array(arm)
    net = fast_exact.model_tensors(model, dof, SolveConfig(method="lm"))
    arrays = [np.ascontiguousarray(t.numpy()) for t in net]
    addresses = (ctypes.c_void_p * 13)(*[a.ctypes.data if a.size else None for a in arrays])
    c = model.config
    dims = np.array([c.blocks, c.cells, c.step_width, net[0].dtype == torch.float32], dtype=np.int64)
    f, n, t = np.empty(N * (dof + 11)), np.empty(N * 5, dtype=np.int64), np.empty(L * (N + 1))
    p = [a.ctypes.data for a in (lo, hi, free, weights, gains, fparams, iparams)]
    args = fastkin.SolveArgs(
        chain=fastkin.chain_array(arm).ctypes.data, dof=dof, targets=targets.ctypes.data, N=N, W=9,
        b=base.ctypes.data, R=len(base), lo=p[0], hi=p[1], free=p[2], weights=p[3], gains=p[4], f=p[5], n=p[6],
        first=0, threads=1, fb=f.ctypes.data, nb=n.ctypes.data, tb=t.ctypes.data, tlen=L,
        net=ctypes.addressof(addresses), dims=dims.ctypes.data,
    )  # fmt: skip
    rc = _plain().dcmik_gradient_solve_nine(ctypes.byref(args))
    return rc, fast_exact.buffers_result(f, n, t, N, dof, L, 0.0)


def _loop(arm, config: SolveConfig, model, targets: np.ndarray, base: np.ndarray):
    """The reference loop's solve with the torch model (which the compiled engine would otherwise take)."""
    assert choose(arm, config, torch.device("cpu"), None, model, len(targets), plain=False) == "compiled"
    with pytest.MonkeyPatch.context() as m:
        m.setattr(fast_exact, "eligible", lambda *a, **k: False)
        return solve(arm, torch.from_numpy(targets), config, model, torch.from_numpy(base))


def _compare(arm, model, config: SolveConfig, targets: np.ndarray, base: np.ndarray) -> float:
    """The largest joint difference of the plain solve and the loop's; every counter equal."""
    rc, got = _plain_gradient(arm, config, model, targets, base)
    assert rc == 0  # the plain library's gradient solve ran
    ref = _loop(arm, config, model, targets, base)
    for field in COUNTERS:
        np.testing.assert_array_equal(getattr(got, field), getattr(ref, field), err_msg=field)
    return float(np.abs(got.q - ref.q).max())


@pytest.mark.parametrize("setting", list(SETTINGS))
def test_the_plain_gradient_solve_follows_the_loop(setting: str) -> None:
    """Every row's path for a dozen iterations (a metric refresh at iteration 10 included): float64 models
    within 1e-9 rad, float32 models within their two Jacobians' rounding (measured up to 1.2e-4 rad)."""
    _plain()
    arm = urdf_arm(PANDA[0], ee_link=PANDA[1])
    rng = np.random.default_rng(5)
    targets = np.ascontiguousarray(arm.random_targets(8, rng)[1])
    config = SolveConfig(method="gradient", iterations=12, seed=4, **SETTINGS[setting])
    largest = {torch.float64: 0.0, torch.float32: 0.0}
    for cell in ("dcm", "lstm"):
        for dtype in largest:
            model = _model(cell, dtype)
            for base in (default_start(arm)[None], arm.sample_joints(8, rng)):
                d = _compare(arm, model, config, targets, np.ascontiguousarray(base))
                largest[dtype] = max(largest[dtype], d)
    print(setting, {str(k): f"{v:.2g}" for k, v in largest.items()})
    assert largest[torch.float64] <= 1e-9 and largest[torch.float32] <= 1e-3, largest
    # one step: only the metric's eigen solve and the cancelled y tell them apart in float64
    one = dataclasses.replace(config, iterations=1)
    assert _compare(arm, _model("dcm", torch.float64), one, targets, default_start(arm)[None]) <= 1e-11


def test_long_solves_of_a_trained_model_agree_where_they_take_one_path(tiny_chain_model: Path) -> None:
    """A trained model's whole solves (200 iterations, lazy restarts): the same successes and, on the solved
    targets whose searches run the same iterations from the same start, the same joints to 1e-3 rad (float32: the
    gradients' rounding, amplified; as the compiled lm is held to the loop, tests/test_fast_lm.py; measured
    3.4e-4) and to 1e-9 rad in float64 (measured 1.1e-10; 1.8e-13 with a metric refreshed every iteration, and
    then on every target). Unsolved targets' best poses may part by millimetres: rounding sends their searches
    elsewhere."""
    _plain()
    ck = load_checkpoint(tiny_chain_model)
    arm = ck.arm
    targets = np.ascontiguousarray(arm.random_targets(30, np.random.default_rng(2))[1])
    base = np.ascontiguousarray(default_start(arm)[None])
    lazy = SolveConfig(method="gradient", iterations=200, restarts=2, lazy_restarts=True, patience=10, seed=1)
    for dtype, config, tol in (
        (torch.float32, lazy, 1e-3),
        (torch.float64, lazy, 1e-9),
        (torch.float64, dataclasses.replace(lazy, metric_every=1), 1e-9),
    ):
        model = ck.model.to(dtype)
        rc, got = _plain_gradient(arm, config, model, targets, base)
        assert rc == 0
        ref = _loop(arm, config, model, targets, base)
        assert ref.converged.mean() > 0.6  # a real test: the solves get somewhere
        assert (got.converged == ref.converged).mean() >= 0.9, dtype
        same = (got.iterations == ref.iterations) & (got.restart == ref.restart) & ref.converged
        assert same.sum() >= 0.8 * ref.converged.sum(), dtype
        d = np.abs(got.q - ref.q).max(1)
        print(dtype, config.metric_every, f"converged, one path: {d[same].max():.2g}; all: {d.max():.2g}")
        assert d[same].max() <= tol, (dtype, config.metric_every, d[same].max())


def test_the_kernel_declines_what_it_does_not_run() -> None:
    arm = urdf_arm(PANDA[0], ee_link=PANDA[1])
    targets = np.ascontiguousarray(arm.random_targets(2, np.random.default_rng(0))[1])
    base = np.ascontiguousarray(default_start(arm)[None])
    rc, _ = _plain_gradient(arm, SolveConfig(method="gradient", iterations=3), _model("dcm", torch.float32), targets,
                            base, feedback=0)  # fmt: skip
    assert rc == 2  # without feedback: the loop's


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory, tiny_chain_model: Path) -> tuple[Path, Path]:
    st = tmp_path_factory.mktemp("plain-gradient") / "chain.safetensors"
    try:
        main(["export", "--model", str(tiny_chain_model), "--out", str(st)])
    except SystemExit as exc:
        assert not exc.code, exc.code
    return tiny_chain_model, st


def test_the_plain_engine_takes_gradient_with_an_exported_model(exported) -> None:
    pt, st = exported
    net, torch_model = exported_net(st), load_checkpoint(pt).model
    config = SolveConfig(method="gradient")
    assert choose(net.arm, config, "cpu", None, net, 20) == "plain"
    assert choose(net.arm, config, "cpu", None, torch_model, 20) == "compiled"  # the .pt's: the same C function
    for change in ({"feedback": False}, {"inner_steps": 2}, {"trace": True}, {"iterations": 200_000}):
        for model in (net, torch_model):
            assert choose(net.arm, dataclasses.replace(config, **change), "cpu", None, model, 20) == "loop", change
    for model in (net, torch_model):
        assert choose(net.arm, config, "cpu", None, model, fast_exact.LM_MAX_TARGETS + 1) == "loop"
    assert choose(net.arm, config, "cuda", None, torch_model, 20) == "loop"


def _joints(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rows = json.loads(path.read_text())
    keys = [k for k in rows[0] if k.startswith("j")]
    q = np.array([[r[k] for k in keys] for r in rows])
    return q, np.array([r["converged"] for r in rows]), np.array([r["iterations"] for r in rows])


def _spy(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """The names of the C functions that fast_exact.exact_solve's gradient branch calls (the kernel ran)."""
    names: list[str] = []
    real = fastkin.c_function

    def spy(name: str):
        names.append(name)
        return real(name)

    monkeypatch.setattr(fastkin, "c_function", spy)
    return names


def _cli_pt(capsys, monkeypatch, pt: Path, out: Path, args: list[str], *, loop: bool = False) -> None:
    with monkeypatch.context() as m:
        if loop:  # the reference loop with the torch model (no kernel)
            m.setattr(fast_exact, "eligible", lambda *a, **k: False)
        names = _spy(m)
        code, _, err = dcmik_in_process(capsys, *args, "--model", str(pt), "--out", str(out))
    assert code == 0, err
    assert ("dcmik_gradient_solve_nine" in names) != loop  # the kernel ran, or (the loop's) did not


def _blocked_cli(args: list[str], st: Path, out: Path) -> None:
    blocked = "import sys\nsys.modules['torch'] = None\nfrom dcmik_cli.cli.app import main\n"
    run = subprocess.run(
        [sys.executable, "-c", blocked + f"main({[*args, '--model', str(st), '--out', str(out)]!r})"],
        capture_output=True, text=True, env=ENV, cwd=ROOT, timeout=300,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr  # torch unimportable: the plain engine ran


def test_the_gradient_solve_without_torch_answers_as_the_pt(exported, tmp_path, capsys, monkeypatch) -> None:
    """``dcmik solve --model F.safetensors --method gradient --random 20`` with torch unimportable and the ``.pt``'s
    solve: one C function (``dcmik_gradient_solve_nine``, the plain library's and the extension's build), the
    same arrays: the same files but the metadata's model path and wall time, to the bit."""
    pt, st = exported
    args = ["solve", "--method", "gradient", "--random", "20", "--seed", "3"]
    _cli_pt(capsys, monkeypatch, pt, tmp_path / "pt.json", args)
    _blocked_cli(args, st, tmp_path / "st.json")
    got, ref = (json.loads((tmp_path / f"{k}.json").read_text()) for k in ("st", "pt"))
    assert len(got) == len(ref) == 20 and np.mean([r["converged"] for r in ref]) > 0.6
    assert got == ref  # every row's joints, pose, errors, iterations, flags: bit for bit (json's repr)


def test_how_far_the_pt_gradient_answers_moved_from_the_loop(exported, tmp_path, capsys, monkeypatch) -> None:
    """The ``.pt``'s gradient solve of few targets moved from the reference loop to the kernel: the same
    successes on 90 % of the targets, and the same joints to 1e-2 rad on the solved ones whose searches run the
    same iterations (a float32 checkpoint: the two float32 gradients' rounding, amplified; 1.9e-3 measured);
    the kernel is held to the loop above, as tests/test_fast_lm.py holds lm's."""
    pt, _ = exported
    args = ["solve", "--method", "gradient", "--random", "20", "--seed", "3"]
    _cli_pt(capsys, monkeypatch, pt, tmp_path / "kernel.json", args)
    _cli_pt(capsys, monkeypatch, pt, tmp_path / "loop.json", args, loop=True)
    q, converged, iterations = _joints(tmp_path / "kernel.json")
    q_ref, converged_ref, iterations_ref = _joints(tmp_path / "loop.json")
    assert converged_ref.mean() > 0.6
    assert (converged == converged_ref).mean() >= 0.9
    same = (iterations == iterations_ref) & converged & converged_ref
    assert same.sum() >= 0.8 * converged_ref.sum()
    d = np.abs(q - q_ref).max(1)
    print(f"CLI: solved, one path: {d[same].max():.2g} rad; all: {d.max():.2g} rad")
    assert d.max() > 0 and d[same].max() <= 1e-2  # moved (not the loop's bits), by rounding only


API = """
import json, sys
sys.modules["torch"] = None
import numpy as np
from dcmik_cli.application.api import IK
ik = IK.from_model({st!r})
poses = np.array({poses!r})
out = {{}}
for n in (2, 30):  # a few poses (the API's per-call path declines gradient) and more
    sol = ik.solve(poses[:n], method="gradient")
    out[n] = [sol.q.tolist(), sol.converged.tolist(), sol.iterations.tolist()]
print(json.dumps(out))
"""


def test_the_api_solves_gradient_without_torch_as_the_pt(exported, monkeypatch) -> None:
    """``IK.from_model(F.safetensors).solve(method="gradient")`` with torch unimportable: the plain gradient
    solve (not the per-call path's metres solves, which have no gradient step), the ``.pt``'s answers (the
    extension's build of the same function, the kernel run) to the bit."""
    from dcmik_cli.application.api import IK
    from dcmik_cli.geometry.units import pose9_to_metres

    pt, st = exported
    ik = IK.from_model(pt)
    xyz, quat = pose9_to_metres(ik.arm, ik.arm.random_targets(30, np.random.default_rng(6))[1])
    poses = np.concatenate([xyz, quat], 1)
    run = subprocess.run(
        [sys.executable, "-c", API.format(st=str(st), poses=poses.tolist())],
        capture_output=True, text=True, env=ENV, cwd=ROOT, timeout=300,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    got = json.loads(run.stdout.strip().splitlines()[-1])
    names = _spy(monkeypatch)
    for n in (2, 30):
        names.clear()
        ref = ik.solve(poses[:n], method="gradient")
        assert "dcmik_gradient_solve_nine" in names, n  # the .pt's: the kernel
        assert ref.converged.mean() > 0.6, n
        assert got[str(n)] == [ref.q.tolist(), ref.converged.tolist(), ref.iterations.tolist()], n
