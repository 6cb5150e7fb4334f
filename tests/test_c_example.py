"""The C interface (``dcmik_cli/kernels/dcmik.h``) and its example (``examples/solve_one.c``): a model
exported with ``dcmik export``, opened and solved in C, gives the joints that ``IK.solve(method="lm")``
gives with the ``.pt``, to the bit; a file the C solve cannot run, or a damaged one, is refused in one line.
The example is compiled here with the system ``cc`` against the header and the plain library: where it
cannot be, the tests skip, and fail where kernels are required (CI)."""

from __future__ import annotations

import copy
import ctypes
import json
import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
from cli_run import ROOT, dcmik_in_process
from kernels import need

from dcmik_cli.application.api import IK
from dcmik_cli.application.exported_solve import lm_config, solve_group
from dcmik_cli.application.percall import kernel_checks
from dcmik_cli.geometry.arms import urdf_arm
from dcmik_cli.geometry.units import pose9_to_metres
from dcmik_cli.kernels import fastkin
from dcmik_cli.learning.checkpoint import load_checkpoint, read_checkpoint_dict, save_checkpoint
from dcmik_cli.learning.exported import write_safetensors
from dcmik_cli.learning.model import ModelConfig, PoseModel
from dcmik_cli.learning.residual import _prior_of_arm
from dcmik_cli.solving.solvers import fast_exact
from dcmik_cli.solving.starts import default_start

PANDA = ("franka_panda/panda.urdf", "panda_hand")
HEADER = ROOT / "dcmik_cli" / "kernels" / "dcmik.h"
EXAMPLE = ROOT / "examples" / "solve_one.c"


def _random_model(cell: str, seed: int) -> PoseModel:
    torch.manual_seed(seed)
    model = PoseModel(ModelConfig(cell=cell, blocks=5, cells=2, step_width=1))
    with torch.no_grad():  # a normalisation that is not the identity, so the file must carry it
        model.set_normalisation(torch.full((1,), 0.1), torch.full((1,), 1.7), torch.randn(9) * 0.1, torch.rand(9) + 0.5)
    return model.eval()


@pytest.fixture(scope="module")
def example(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """examples/solve_one.c compiled with cc against dcmik.h, linked to the plain library."""
    need(fastkin.plain_library() is not None, f"the plain library did not build: {fastkin.plain_error()}")
    cc = shutil.which("cc")
    need(cc is not None, "no C compiler (cc) to build examples/solve_one.c")
    out = tmp_path_factory.mktemp("c-example") / "solve_one"
    lib = str(fastkin.plain_folder())
    command = [cc, "-std=c99", "-Wall", "-Werror", "-I", str(HEADER.parent), str(EXAMPLE)]
    run = subprocess.run(
        [*command, "-L", lib, "-ldcmik_fastkin", f"-Wl,-rpath,{lib}", "-o", str(out)], capture_output=True, text=True
    )
    assert run.returncode == 0, run.stderr  # it builds wherever the plain library did
    return out


@pytest.fixture(scope="module")
def exported(tiny_chain_model: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, Path]]:
    """(.pt, .safetensors) pairs: a trained dcm on a chain, untrained dcm and lstm on a Panda, and two
    models the C solve cannot run (an mlp cell, a residual over a prior)."""
    from types import SimpleNamespace

    from dcmik_cli.learning.recurrent import CELLS

    folder = tmp_path_factory.mktemp("c-models")
    panda = urdf_arm(*PANDA[:1], ee_link=PANDA[1])
    config = ModelConfig(cell="mlp", blocks=4, cells=2, step_width=1)
    mlp = PoseModel(CELLS["mlp"].configure(config, SimpleNamespace(width=8, depth=1), panda))
    pts = {"chain-dcm": tiny_chain_model}
    for name, model, extra in (
        ("panda-dcm", _random_model("dcm", 1), None),
        ("panda-lstm", _random_model("lstm", 2), None),
        ("panda-mlp", mlp.eval(), None),
        ("panda-residual", _random_model("dcm", 3), {"prior": _prior_of_arm(panda, panda, "test").to_json()}),
    ):
        pts[name] = folder / f"{name}.pt"
        save_checkpoint(pts[name], model, panda, {"seed": 0}, [{"epoch": 1, "val_mse": 0.5}], extra)
    out = {}
    for name, pt in pts.items():
        st = folder / f"{name}.safetensors"
        write_safetensors(read_checkpoint_dict(pt), pt, st, solve_group(*_arm_model(pt)))
        out[name] = (pt, st)
    return out


def _arm_model(path: Path) -> tuple:
    ck = load_checkpoint(path)
    return ck.arm, ck.model


def _poses(arm, n: int, seed: int) -> np.ndarray:
    _, nine = arm.random_targets(n, np.random.default_rng(seed))
    xyz, quat = pose9_to_metres(arm, nine)
    return np.concatenate([xyz, quat], axis=1)


def _run(example: Path, model: Path, pose: np.ndarray) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(example), str(model), *(repr(float(v)) for v in pose)], capture_output=True, text=True)


def test_the_c_example_solves_as_the_python_api_bit_for_bit(example: Path, exported: dict) -> None:
    for name in ("chain-dcm", "panda-dcm", "panda-lstm"):
        pt, st = exported[name]
        ik = IK.from_model(pt)
        converged = 0
        for pose in _poses(ik.arm, 4, seed=len(name)):
            run = _run(example, st, pose)
            assert run.returncode == 0, run.stderr
            lines = dict(line.split(" ", 1) for line in run.stdout.strip().splitlines())
            q, achieved = (np.array([float(v) for v in lines[k].split()]) for k in ("q", "achieved"))
            ref = ik.solve(pose, method="lm")
            np.testing.assert_array_equal(q, ref.q[0], err_msg=name)  # %.17g: every bit of a double
            np.testing.assert_array_equal(achieved, np.concatenate([ref.xyz[0], ref.quat[0]]), err_msg=name)
            assert float(lines["pos_err_m"]) == ref.pos_err_m[0] and float(lines["rot_err_rad"]) == ref.rot_err[0]
            converged += bool(ref.converged[0])
        if name == "chain-dcm":  # a trained model: a real solve, not its start given back
            assert converged >= 3


def _open(path: Path) -> tuple[int, str]:
    lib = fastkin.plain_library()
    err = ctypes.create_string_buffer(512)
    return lib.dcmik_model_open(str(path).encode(), err, 512), err.value.decode()


def _solve(handle: int, dof: int, pose: np.ndarray, start: np.ndarray | None) -> tuple[int, np.ndarray, np.ndarray]:
    lib = fastkin.plain_library()
    q, achieved = np.full(dof, np.nan), np.full(7, np.nan)
    pose = np.ascontiguousarray(pose, dtype=np.float64)
    s = None if start is None else np.ascontiguousarray(start, dtype=np.float64).ctypes.data
    rc = lib.dcmik_model_solve(handle, pose.ctypes.data, s, q.ctypes.data, achieved.ctypes.data, None, None)
    return rc, q, achieved


def test_the_c_api_takes_a_start_and_a_float64_model(example: Path, exported: dict, tmp_path: Path) -> None:
    """dcmik_model_solve from a given start, and a float64 model's file (an export holds float32: this one
    is written from the model made float64), against MetresSolve on the torch extension."""
    pt, st = exported["panda-lstm"]
    arm, model = _arm_model(st)
    wide, model64 = tmp_path / "float64.safetensors", copy.deepcopy(model).double()
    write_safetensors(read_checkpoint_dict(pt), pt, wide, solve_group(arm, model64))
    for path, m in ((st, model), (wide, model64)):
        handle, err = _open(path)
        assert handle, err
        try:
            config = lm_config(arm)
            ext = fast_exact.MetresSolve.make(arm, config, default_start(arm), kernel_checks(arm), m)
            assert ext is not None
            poses = _poses(arm, 3, seed=9)
            starts = arm.sample_joints(3, np.random.default_rng(10))
            assert fastkin.plain_library().dcmik_model_dof(handle) == arm.dof
            for pose, start in zip(poses, starts, strict=True):
                rc, q, achieved = _solve(handle, arm.dof, pose, start)
                done = ext(np.ascontiguousarray(pose[None]), np.ascontiguousarray(start[None]))
                assert rc == 0 and done is not None
                np.testing.assert_array_equal(q, done[0].q[0], err_msg=str(path))
                np.testing.assert_array_equal(achieved, done[1][0], err_msg=str(path))
            # one model, several threads at once (ctypes lets go of the GIL): the same answers as one at a time
            from concurrent.futures import ThreadPoolExecutor

            with ThreadPoolExecutor(3) as pool:
                together = list(pool.map(lambda p, h=handle: _solve(h, arm.dof, p, None)[1], [*poses, *poses]))
            for k, q in enumerate(together):
                np.testing.assert_array_equal(q, _solve(handle, arm.dof, poses[k % 3], None)[1])
            bad = poses[0].copy()
            bad[3:] = 0.0  # a zero quaternion: refused, nothing written
            rc, q, _ = _solve(handle, arm.dof, bad, None)
            assert rc == 1 and np.isnan(q).all()
            far = poses[0].copy()
            far[:3] *= 50  # beyond the reach
            assert _solve(handle, arm.dof, far, None)[0] == 1
            assert (
                _solve(handle, arm.dof, poses[0], np.asarray(arm.limits()[1]) + 1.0)[0] == 1
            )  # a start past the limits
            assert fastkin.plain_library().dcmik_model_solve(handle, None, None, None, None, None, None) == 2
        finally:
            fastkin.plain_library().dcmik_model_close(handle)


def test_the_export_writes_the_solve_group_or_says_why_not(exported: dict, capsys, tmp_path: Path) -> None:
    for name, (pt, _) in exported.items():
        st = tmp_path / f"{name}.safetensors"
        code, out, err = dcmik_in_process(capsys, "export", "--model", str(pt), "--out", str(st))
        assert code == 0, err
        raw = st.read_bytes()
        (n,) = struct.unpack("<Q", raw[:8])
        header = json.loads(raw[8 : 8 + n])
        c_solve = json.loads(header["__metadata__"]["dcmik.c_solve"])
        group = sorted(k for k in header if k.startswith("solve."))
        arm, model = _arm_model(pt)
        if name in ("panda-mlp", "panda-residual"):
            assert c_solve["c_solve"] is False and not group and "C solve" in out
            assert ("'mlp'" if name == "panda-mlp" else "ResidualModel") in c_solve["reason"]
            continue
        assert c_solve == {"c_solve": True, "format": 1, "method": "lm", "settings": lm_config(arm).to_json()}
        lstm = name.endswith("lstm")
        nets = [f"solve.net.{i}" for i in range(13) if not (lstm and i in (3, 7))]
        names = ["chain", "lower", "upper", "full_turn", "checks", "dims", "start", "free", "weights", "gains"]
        assert group == sorted([*(f"solve.{k}" for k in [*names, "fparams", "iparams"]), *nets])
        dtypes = {k: header[k]["dtype"] for k in group}
        assert dtypes["solve.chain"] == "F64" and dtypes["solve.iparams"] == "I64" and dtypes["solve.free"] == "U8"
        assert all(dtypes[k] == "F32" for k in nets)
        assert header["solve.chain"]["shape"] == [arm.dof + 1, 16]
        # the arrays are the kernel's own: the chain, the settings, the model in its order
        from safetensors.numpy import load_file

        arrays = load_file(str(st))
        np.testing.assert_array_equal(arrays["solve.chain"], fastkin.chain_array(arm))
        settings = ("free", "weights", "gains", "fparams", "iparams")
        for key, value in zip(settings, fast_exact._settings_arrays(arm, lm_config(arm)), strict=True):
            np.testing.assert_array_equal(arrays[f"solve.{key}"], value.astype(arrays[f"solve.{key}"].dtype))
        np.testing.assert_array_equal(arrays["solve.start"], default_start(arm))
        tensors = fast_exact.model_tensors(model, arm.dof, lm_config(arm))
        for k in nets:
            np.testing.assert_array_equal(arrays[k], tensors[int(k.rsplit(".", 1)[1])].numpy())
        back = load_checkpoint(st)  # the reader takes the weights alone, as before
        weights, back_weights = model.state_dict(), back.model.state_dict()
        assert weights.keys() == back_weights.keys() and all(torch.equal(weights[k], back_weights[k]) for k in weights)


def test_a_file_the_c_solve_cannot_run_is_refused_in_one_line(example: Path, exported: dict, tmp_path: Path) -> None:
    pose = ["0.3", "0.1", "0.4", "0", "0", "0", "1"]
    pt, st = exported["panda-dcm"]
    raw = st.read_bytes()
    cut, garbage, foreign = tmp_path / "cut.safetensors", tmp_path / "garbage.safetensors", tmp_path / "f.safetensors"
    cut.write_bytes(raw[:-40])
    garbage.write_bytes(raw[:8] + b"{" + b"\x00" * (len(raw) - 9))
    from safetensors.torch import save_file

    save_file({"w": torch.zeros(3)}, str(foreign))
    cases = {
        exported["panda-mlp"][1]: "the C solve cannot run its model: the model's cell is 'mlp'",
        exported["panda-residual"][1]: "not a plain PoseModel",
        pt: "not a safetensors file",
        cut: "(a damaged or cut file)",
        garbage: "header is not a JSON object",
        foreign: "not a dcmik model",
        tmp_path / "missing.safetensors": "cannot open it",
    }
    for path, words in cases.items():
        run = subprocess.run([str(example), str(path), *pose], capture_output=True, text=True)
        assert run.returncode == 2 and words in run.stderr and len(run.stderr.strip().splitlines()) == 1, run.stderr
        assert run.stderr.startswith(str(path)) and not run.stdout
    run = subprocess.run([str(example), str(st), *pose[:3], "nan", *pose[4:]], capture_output=True, text=True)
    assert run.returncode == 1 and "refused" in run.stderr
