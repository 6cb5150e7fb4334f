"""``dcmik export``: the safetensors file is the checkpoint without pickle (the same weights to the bit, the
same answers from every command), and the ONNX graph computes torch's pose under onnxruntime."""

from __future__ import annotations

import json
import struct
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from cli_run import dcmik_in_process

from dcmik_cli.geometry.arms import chain_arm, urdf_arm
from dcmik_cli.geometry.units import pose9_to_metres
from dcmik_cli.learning.checkpoint import load_checkpoint, save_checkpoint
from dcmik_cli.learning.model import ModelConfig, PoseModel
from dcmik_cli.learning.recurrent import CELLS
from dcmik_cli.learning.residual import _prior_of_arm

PANDA = ("franka_panda/panda.urdf", "panda_hand")


def _model(arm, cell: str, seed: int) -> PoseModel:
    torch.manual_seed(seed)
    config = ModelConfig(cell=cell, blocks=4, cells=2, step_width=arm.step_width)
    if cell == "mlp":  # a feed-forward cell is sized for the arm's joints
        config = CELLS["mlp"].configure(config, SimpleNamespace(width=16, depth=2), arm)
    model = PoseModel(config)
    with torch.no_grad():  # a normalisation that is not the identity, so the export must carry it
        model.set_normalisation(
            torch.full((arm.step_width,), 0.1),
            torch.full((arm.step_width,), 0.7),
            torch.linspace(-0.2, 0.2, 9),
            torch.linspace(0.5, 1.5, 9),
        )
        model.out.bias.normal_(0, 0.3)
    return model.eval()


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("export")
    chain, panda = chain_arm(3), urdf_arm(*PANDA)
    out = {}
    for name, arm, cell, extra in (
        ("chain-dcm", chain, "dcm", None),
        ("chain-lstm", chain, "lstm", None),
        ("panda-mlp", panda, "mlp", None),
        ("panda-residual", panda, "dcm", {"prior": _prior_of_arm(panda, panda, "test").to_json()}),
    ):
        path = folder / f"{name}.pt"
        save_checkpoint(path, _model(arm, cell, len(out)), arm, {"seed": 0}, [{"epoch": 1, "val_mse": 0.5}], extra)
        out[name] = path
    return out


def test_safetensors_holds_the_checkpoint_without_pickle(models: dict[str, Path], tmp_path: Path, capsys) -> None:
    for name, pt in models.items():
        st = tmp_path / f"{name}.safetensors"
        code, _, err = dcmik_in_process(capsys, "export", "--model", str(pt), "--out", str(st))
        assert code == 0, err
        raw = st.read_bytes()  # the format by hand: an 8-byte length, a JSON header, the tensors' bytes
        (n,) = struct.unpack("<Q", raw[:8])
        header = json.loads(raw[8 : 8 + n])
        meta = json.loads(header["__metadata__"]["dcmik"])
        assert meta["kind"] == "dcmik-model" and meta["units"]["position"].startswith("metres")
        assert meta["provenance"]["source"] == str(pt) and "resume" not in meta
        # the weights, and the C solve's own tensors where it can run the model (tests/test_c_example.py)
        assert all(k.startswith(("state_dict.", "solve.")) for k in header if k != "__metadata__")
        c_solve = json.loads(header["__metadata__"]["dcmik.c_solve"])
        assert c_solve["c_solve"] == name.startswith("chain") == any(k.startswith("solve.") for k in header), name
        a, b = load_checkpoint(pt), load_checkpoint(st)
        assert a.arm == b.arm and a.history == b.history and a.extra.get("prior") == b.extra.get("prior")
        sa, sb = a.model.state_dict(), b.model.state_dict()
        assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa), name
        q = torch.as_tensor(a.arm.sample_joints(16, np.random.default_rng(1)))
        assert torch.equal(a.model(q), b.model(q)), name


def test_every_command_takes_the_exported_model(models: dict[str, Path], tmp_path: Path, capsys) -> None:
    pt = models["panda-residual"]
    st = tmp_path / "m.safetensors"
    assert dcmik_in_process(capsys, "export", "--model", str(pt), "--out", str(st))[0] == 0
    answers = []
    for model in (pt, st):
        out = tmp_path / f"sol-{model.suffix[1:]}.csv"
        code, _, err = dcmik_in_process(
            capsys, "solve", "--model", str(model), "--method", "lm", "--random", "20", "--seed", "3",
            "--iterations", "30", "--out", str(out),
        )  # fmt: skip
        assert code == 0, err
        answers.append(np.genfromtxt(out, delimiter=",", names=True))
    for column in answers[0].dtype.names:
        np.testing.assert_array_equal(answers[0][column], answers[1][column], err_msg=column)
    code, out, err = dcmik_in_process(capsys, "info", str(st))
    assert code == 0 and "panda" in out, err


def test_a_file_that_is_not_an_exported_model_is_refused(models: dict[str, Path], tmp_path: Path, capsys) -> None:
    from safetensors.torch import save_file

    foreign = tmp_path / "foreign.safetensors"
    save_file({"w": torch.zeros(3)}, str(foreign))
    st = tmp_path / "m.safetensors"
    dcmik_in_process(capsys, "export", "--model", str(models["chain-dcm"]), "--out", str(st))
    cut = tmp_path / "cut.safetensors"
    cut.write_bytes(st.read_bytes()[:-50])
    for bad, words in ((foreign, "not a dcmik model"), (cut, "not a readable safetensors file")):
        code, _, err = dcmik_in_process(capsys, "solve", "--model", str(bad), "--random", "2", "--out", "s.csv")
        assert code == 2 and words in err and len(err.strip().splitlines()) == 1, err
    for out, words in ((tmp_path / "m.txt", "give a file ending in .safetensors or .onnx"),):
        code, _, err = dcmik_in_process(capsys, "export", "--model", str(models["chain-dcm"]), "--out", str(out))
        assert code == 2 and words in err and not out.exists(), err


def test_onnx_computes_torchs_pose_under_onnxruntime(models: dict[str, Path], tmp_path: Path, capsys) -> None:
    ort = pytest.importorskip("onnxruntime")  # the export extra, which make setup installs
    for name in ("chain-dcm", "panda-residual"):  # a recurrent cell, a prior: the export takes ~10 s each
        pt = models[name]
        path = tmp_path / f"{name}.onnx"
        code, _, err = dcmik_in_process(capsys, "export", "--model", str(pt), "--out", str(path))
        assert code == 0, err
        checkpoint = load_checkpoint(pt)
        q = checkpoint.arm.sample_joints(37, np.random.default_rng(5))  # not the export's example batch
        with torch.no_grad():
            xyz, quat = pose9_to_metres(checkpoint.arm, checkpoint.model(torch.as_tensor(q)).double().numpy())
        session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        pos, qo = session.run(["position", "quaternion"], {"q": q.astype(np.float32)})
        assert pos.shape == (37, 3) and qo.shape == (37, 4)
        np.testing.assert_allclose(pos, xyz, atol=1e-5, err_msg=name)  # metres
        sign = np.where((qo * quat).sum(1, keepdims=True) < 0, -1.0, 1.0)  # q and -q are one rotation
        np.testing.assert_allclose(qo * sign, quat, atol=1e-5, err_msg=name)
        assert (qo[:, 3] >= 0).all()
        meta = session.get_modelmeta().custom_metadata_map
        assert json.loads(meta["dcmik"])["arm"] == checkpoint.arm.to_json()
