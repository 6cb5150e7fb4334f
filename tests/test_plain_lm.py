"""The lm solve in the plain library (``fastkin.cpp`` built with ``-DDCMIK_PLAIN``, no torch headers):
``dcmik_lm_solve_nine`` and ``dcmik_lm_solve_metres`` against the torch extension's ``lm_solve`` and
``dcmik_lm_solve_metres``, every output to the bit, for dcm and lstm models in float32 and float64; and the
plain build's flags and cache key against what the extension is built from."""

from __future__ import annotations

import ctypes
import shlex
from pathlib import Path

import numpy as np
import pytest
import torch
from kernels import need

from dcmik_cli.geometry.arms import chain_arm, urdf_arm
from dcmik_cli.geometry.units import HALF_TURN_W
from dcmik_cli.kernels import fastkin
from dcmik_cli.learning.checkpoint import load_checkpoint
from dcmik_cli.learning.model import ModelConfig, PoseModel
from dcmik_cli.limits import MAX_COORDINATE
from dcmik_cli.solving.solutions import START_SLACK
from dcmik_cli.solving.solvers import SolveConfig, fast_exact
from dcmik_cli.solving.starts import default_start

pytestmark = pytest.mark.kernels(fastkin.ops() is not None, f"no compiled kinematics: {fastkin.build_error()}")

PANDA = ("franka_panda/panda.urdf", "panda_hand")


def _plain() -> ctypes.CDLL:
    need(fastkin.plain_library() is not None, f"the plain library did not build: {fastkin.plain_error()}")
    return fastkin.plain_library()


def _model(cell: str, dof: int, w: int, dtype: torch.dtype) -> PoseModel:
    torch.manual_seed(3)
    model = PoseModel(ModelConfig(cell=cell, blocks=5, cells=2, step_width=w)).to(dtype)
    with torch.no_grad():  # a normalisation that is not the identity, as a trained model's
        model.set_normalisation(torch.full((w,), 0.1), torch.full((w,), 1.7), torch.randn(9) * 0.1, torch.rand(9) + 0.5)
    return model.eval()


def _cases(tiny_chain_model: Path) -> list[tuple[str, object, PoseModel]]:
    panda = urdf_arm(*PANDA[:1], ee_link=PANDA[1])
    ck = load_checkpoint(tiny_chain_model)  # trained: most of its targets converge
    return [
        ("trained dcm, chain", ck.arm, ck.model),
        ("dcm float32, panda", panda, _model("dcm", 7, 1, torch.float32)),
        ("dcm float64, panda", panda, _model("dcm", 7, 1, torch.float64)),
        ("lstm float32, panda", panda, _model("lstm", 7, 1, torch.float32)),
        ("lstm float64, 2-joint chain, steps of 3", chain_arm(2), _model("lstm", 6, 3, torch.float64)),
    ]


def _net(model: PoseModel, dof: int, config: SolveConfig) -> tuple[list[np.ndarray], ctypes.Array, np.ndarray]:
    net = fast_exact.model_tensors(model, dof, config)
    assert net is not None
    arrays = [np.ascontiguousarray(t.numpy()) for t in net]
    addresses = (ctypes.c_void_p * 13)(*[a.ctypes.data if a.size else None for a in arrays])
    c = model.config
    dims = np.array([c.blocks, c.cells, c.step_width, net[0].dtype == torch.float32], dtype=np.int64)
    return arrays, addresses, dims


def _plain_nine(arm, config, model, targets: np.ndarray, base: np.ndarray, first: int, threads: int) -> list:
    """dcmik_lm_solve_nine's raw outputs: q, pose, pos_err, rot_err, the five counters, curve, trace."""
    N, dof, L = len(targets), arm.dof, config.iterations + 1
    free, weights, gains, fparams, iparams = fast_exact._settings_arrays(arm, config)
    lo, hi = fast_exact._limits_array(arm)
    _keep, addresses, dims = _net(model, dof, config)  # the arrays alive through the call
    f, n, t = np.empty(N * (dof + 11)), np.empty(N * 5, dtype=np.int64), np.empty(L * (N + 1))
    p = [a.ctypes.data for a in (lo, hi, free, weights, gains, fparams, iparams)]
    args = fastkin.SolveArgs(
        chain=fastkin.chain_array(arm).ctypes.data, dof=dof, targets=targets.ctypes.data, N=N, W=9,
        b=base.ctypes.data, R=len(base), lo=p[0], hi=p[1], free=p[2], weights=p[3], gains=p[4], f=p[5], n=p[6],
        first=first, threads=threads, fb=f.ctypes.data, nb=n.ctypes.data, tb=t.ctypes.data, tlen=L,
        net=ctypes.addressof(addresses), dims=dims.ctypes.data,
    )  # fmt: skip
    assert _plain().dcmik_lm_solve_nine(ctypes.byref(args)) == 0
    r = fast_exact.buffers_result(f, n, t, N, dof, L, 0.0)
    counters = [r.iterations, r.restart, r.plant_queries, r.converged, r.stalled]
    return [r.q, r.pose, r.pos_err, r.rot_err, *counters, r.mse_curve, r.trace_mse]


CONFIGS = {
    "restarts": {"restarts": 2, "lazy_restarts": True, "patience": 5},
    "broyden": {"restarts": 1, "jacobian_every": 3},
    "locked": {"restarts": 1, "lock": (1,)},
}


@pytest.mark.parametrize("setting", list(CONFIGS))
def test_plain_lm_nine_is_the_extensions_lm_solve_bit_for_bit(tiny_chain_model: Path, setting: str) -> None:
    _plain()
    for name, arm, model in _cases(tiny_chain_model):
        config = SolveConfig(method="lm", iterations=40, seed=4, **CONFIGS[setting])
        if max(config.lock, default=-1) >= arm.dof:
            continue
        assert fast_exact.eligible(arm, config, torch.device("cpu"), None, model), name
        rng = np.random.default_rng(5)
        _, targets = arm.random_targets(9, rng)
        targets = np.ascontiguousarray(targets)
        free, weights, gains, fparams, iparams = fast_exact._settings(arm, config)
        lower, upper = fast_exact._limits(arm)
        net = fast_exact.model_tensors(model, arm.dof, config)
        for base in (default_start(arm)[None], arm.sample_joints(9, rng)):
            base = np.ascontiguousarray(base)
            ref = fastkin.ops().lm_solve(
                fastkin.chain_tensor(arm), torch.from_numpy(targets), torch.from_numpy(base), lower, upper,
                free, weights, gains, fparams, iparams, len(targets), 2, net, None, 0,
            )  # fmt: skip
            ref = [t.numpy() for t in ref]
            for threads in (1, 2):  # rows are independent: the threads change no answer
                got = _plain_nine(arm, config, model, targets, base, 2, threads)
                for k, (a, b) in enumerate(zip(got, ref, strict=True)):
                    np.testing.assert_array_equal(a, b.astype(a.dtype), err_msg=f"{name}, {setting}, output {k}")
            if "trained" in name and not config.lock:  # a real test: the solves get somewhere
                assert ref[7].sum() >= 3, setting


def _checks(arm) -> tuple[float, ...]:
    return (float(arm.scale), MAX_COORDINATE, 1.0, START_SLACK, HALF_TURN_W)


def test_plain_lm_metres_is_the_extensions_bit_for_bit(tiny_chain_model: Path) -> None:
    """MetresSolve (the API's per-call path) on the plain library's dcmik_lm_solve_metres and on the
    extension's: the same checks, solve, whole turns and conversions, every output equal."""
    plain = _plain()
    for name, arm, model in _cases(tiny_chain_model):
        config = SolveConfig(method="lm", iterations=40, seed=1, restarts=1)
        base = default_start(arm)
        ext = fast_exact.MetresSolve.make(arm, config, base, _checks(arm), model)
        assert ext is not None and ext._kernel is not plain.dcmik_lm_solve_metres
        ours = fast_exact.MetresSolve(arm, config, base, _checks(arm), plain.dcmik_lm_solve_metres, model)
        _, nine = arm.random_targets(6, np.random.default_rng(7))
        poses = np.ascontiguousarray(fastkin.pose_to_xyzquat(nine, arm.scale, HALF_TURN_W))
        for start in (None, np.ascontiguousarray(arm.sample_joints(6, np.random.default_rng(8)))):
            a, b = ours(poses, start), ext(poses, start)
            assert a is not None and b is not None, name
            for field in ("q", "pose", "pos_err", "rot_err", "iterations", "restart", "converged", "stalled"):
                np.testing.assert_array_equal(getattr(a[0], field), getattr(b[0], field), err_msg=f"{name} {field}")
            np.testing.assert_array_equal(a[0].trace_mse, b[0].trace_mse, err_msg=name)
            np.testing.assert_array_equal(a[1], b[1], err_msg=name)
            np.testing.assert_array_equal(a[2], b[2], err_msg=name)
        bad = poses.copy()
        bad[0, 0] = np.nan  # a check refuses in both
        assert ours(bad, None) is None and ext(bad, None) is None


def test_plain_lm_refuses_a_model_it_cannot_take() -> None:
    plain = _plain()
    arm = urdf_arm(*PANDA[:1], ee_link=PANDA[1])
    config = SolveConfig(method="lm", iterations=5)
    model = _model("dcm", 7, 1, torch.float32)
    _, addresses, dims = _net(model, 7, config)
    targets = np.ascontiguousarray(arm.random_targets(2, np.random.default_rng(0))[1])
    base = np.ascontiguousarray(default_start(arm)[None])
    for broken in ("width", "null"):
        d = dims.copy()
        if broken == "width":
            d[2] = 2  # 7 joint values are not steps of 2
        a = (ctypes.c_void_p * 13)(*addresses)
        if broken == "null":
            a[0] = None
        args = fastkin.SolveArgs(
            chain=fastkin.chain_array(arm).ctypes.data, dof=7, targets=targets.ctypes.data, N=2, W=9,
            b=base.ctypes.data, R=1, net=ctypes.addressof(a), dims=d.ctypes.data, threads=1,
        )  # fmt: skip
        assert plain.dcmik_lm_solve_nine(ctypes.byref(args)) == 2, broken
        assert plain.dcmik_lm_solve_metres(ctypes.byref(args)) == 2, broken


def test_the_plain_build_takes_the_extensions_flags_and_hashes_its_includes() -> None:
    """The plain library's compile flags are the extension's build line's (torch's and dcmik's, without
    the torch defines and include paths), and its cache key covers every file the sources include."""
    _plain()
    build = Path(fastkin._state["library"]).parent / "build.ninja"
    cflags = next(line.split("=", 1)[1] for line in build.read_text().splitlines() if line.startswith("cflags"))
    words, kept, skip = shlex.split(cflags), [], False
    for word in words:
        if skip:
            skip = False
        elif word == "-isystem":
            skip = True
        elif not word.startswith(("-DTORCH_", "-DPYBIND11_", "-D_GLIBCXX_USE_CXX11_ABI", "-I")):
            kept.append(word)
    assert kept == fastkin.plain_flags()[1:] and fastkin.plain_flags()[0] == "-DDCMIK_PLAIN"
    read = set(fastkin.PLAIN_SOURCES) | set(fastkin.INCLUDES)
    for source in list(read):
        for line in source.read_text().splitlines():
            if line.startswith('#include "'):
                assert source.with_name(line.split('"')[1]) in read, (source.name, line)
    assert fastkin.plain_folder().name.startswith("dcmik_fastkin_plain_")
    # and an installed dcmik has them all: the package data names every source and header
    import tomllib

    from dcmik_cli.kernels import fastcell

    root = Path(fastkin.__file__).parents[1]
    patterns = tomllib.loads((root.parent / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    for source in read | {fastcell.SOURCE, fastcell.KERNELS}:
        assert any(source.relative_to(root).match(p) for p in patterns["dcmik_cli"]), source.name
