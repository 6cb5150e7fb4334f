"""A hostile or careless user of exported models (``dcmik export``'s ``.safetensors``): files that lie
about themselves, read by the C API (``kernels/dcmik.h``'s dcmik_model_open), by the torch-free reader
(``learning/exported_net.py``, every ``--model`` reader's first step) and by the API. Each is refused in
one line, never hangs, never crashes, and the two readers refuse the same lies (a key twice, a hole)."""

from __future__ import annotations

import ctypes
import json
import os
import struct
import threading
from pathlib import Path

import numpy as np
import pytest
import torch
from kernels import need

from dcmik_cli.application.api import IK
from dcmik_cli.application.exported_solve import solve_group
from dcmik_cli.errors import DcmikError
from dcmik_cli.geometry.arms import urdf_arm
from dcmik_cli.kernels import fastkin
from dcmik_cli.learning.checkpoint import load_checkpoint, read_checkpoint_dict, save_checkpoint
from dcmik_cli.learning.exported import write_safetensors
from dcmik_cli.learning.exported_net import is_safetensors, read_safetensors
from dcmik_cli.learning.model import ModelConfig, PoseModel
from tests.cli_run import dcmik_in_process


@pytest.fixture(scope="module")
def export(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An exported dcm of a Panda with its solve.* group."""
    folder = tmp_path_factory.mktemp("hostile-export")
    torch.manual_seed(1)
    model = PoseModel(ModelConfig(cell="dcm", blocks=5, cells=2, step_width=1)).eval()
    panda = urdf_arm("franka_panda/panda.urdf", ee_link="panda_hand")
    pt, st = folder / "m.pt", folder / "m.safetensors"
    save_checkpoint(pt, model, panda, {"seed": 0}, [{"epoch": 1, "val_mse": 0.5}], None)
    ck = load_checkpoint(pt)
    write_safetensors(read_checkpoint_dict(pt), pt, st, solve_group(ck.arm, ck.model))
    return st


def _parts(path: Path) -> tuple[dict, bytes]:
    raw = path.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    return json.loads(raw[8 : 8 + n]), raw[8 + n :]


def _write(path: Path, text: str | bytes, data: bytes) -> Path:
    body = text.encode() if isinstance(text, str) else text
    path.write_bytes(struct.pack("<Q", len(body)) + body + data)
    return path


def _patched(export: Path, out: Path, name: str, index: int, value: float) -> Path:
    """The export with element `index` of tensor `name` set to `value` (its own dtype)."""
    header, data = _parts(export)
    entry = header[name]
    b0, b1 = entry["data_offsets"]
    dtype = {"F64": "<f8", "F32": "<f4", "I64": "<i8"}[entry["dtype"]]
    array = np.frombuffer(data[b0:b1], dtype).copy()
    array[index] = value
    return _write(out, json.dumps(header), data[:b0] + array.tobytes() + data[b1:])


def _open(path: Path) -> tuple[int, str]:
    lib = fastkin.plain_library()
    need(lib is not None, f"the plain library did not build: {fastkin.plain_error()}")
    err = ctypes.create_string_buffer(512)
    handle = lib.dcmik_model_open(str(path).encode(), err, 512)
    if handle:
        lib.dcmik_model_close(handle)
    return handle, err.value.decode(errors="replace")


def _hostile_files(export: Path, folder: Path) -> dict[str, tuple[Path, str]]:
    """name -> (file, the C reader's words); each a lie the C reader took before (or read past)."""
    header, data = _parts(export)
    text = json.dumps(header)
    lower, upper = header["solve.lower"], header["solve.upper"]
    files = {
        # a key twice: the C reader took the first, Python's json the last (different tensors, one name)
        "twice": (_write(folder / "twice.safetensors", text[:-1] + f', "solve.lower": {json.dumps(upper)}}}', data),
                  "a key twice in one object"),
        "twice-same": (_write(folder / "same.safetensors", text[:-1] + f', "solve.lower": {json.dumps(lower)}}}', data),
                       "a key twice in one object"),
    }  # fmt: skip
    moved = {k: (dict(v, data_offsets=[v["data_offsets"][0] + 8, v["data_offsets"][1] + 8]) if k != "__metadata__"
                 else v) for k, v in header.items()}  # fmt: skip
    files["hole"] = (_write(folder / "hole.safetensors", json.dumps(moved), b"\0" * 8 + data), "leave a hole")
    overlap = json.loads(text)
    overlap["solve.upper"]["data_offsets"] = list(lower["data_offsets"])
    files["overlap"] = (_write(folder / "overlap.safetensors", json.dumps(overlap), data), "overlap")
    extra = json.loads(text)
    extra["solve.checks"]["note"] = 1
    extra_file = _write(folder / "extra.safetensors", json.dumps(extra), data)
    files["extra"] = (extra_file, "is not dtype, shape and data_offsets")
    # a million and more values: the reader's memory was ~120 bytes a value, unbounded (a 100 MB header: GBs)
    shape = "[" + "0," * 1_000_000 + "0]"
    many = text[:-1] + f', "state_dict.x": {{"dtype": "F32", "data_offsets": [0, 0], "shape": {shape}}}}}'
    files["many"] = (_write(folder / "many.safetensors", many, data), "more than a million values")
    for name, index, value, words in (
        ("solve.net.0", 3, np.nan, "solve.net.0 holds a number that is not finite"),
        ("solve.net.11", 0, 0.0, "solve.net.11 (a standard deviation) is not positive"),
        ("solve.net.12", 2, -1.0, "solve.net.12 (a standard deviation) is not positive"),
        ("solve.iparams", 10, 0, "solve.iparams are not a solve's settings"),  # jacobian_every
        ("solve.iparams", 4, -1, "solve.iparams are not a solve's settings"),  # patience
        ("solve.fparams", 0, -1.0, "solve.fparams are not a solve's settings"),  # damping
        ("solve.weights", 4, -0.5, "solve.weights and solve.gains must not be negative"),
        ("solve.checks", 2, 0.0, "solve.checks [scale, max coordinate, reach"),
        ("solve.dims", 0, 20_000, "solve.dims [B, C, w, float32] do not describe"),  # beyond MAX_BLOCKS
    ):
        tag = f"{name}-{index}"
        files[tag] = (_patched(export, folder / f"{tag}.safetensors", name, index, value), words)
    return files


def test_the_c_reader_refuses_every_lie_in_one_line(export: Path, tmp_path: Path) -> None:
    handle, err = _open(export)
    assert handle and err == ""
    for name, (path, words) in _hostile_files(export, tmp_path).items():
        handle, err = _open(path)
        assert not handle, name
        assert words in err and err.startswith(str(path)) and "\n" not in err, (name, err)


def test_the_c_readers_messages_are_one_line_whatever_a_key_holds(export: Path, tmp_path: Path) -> None:
    header, data = _parts(export)
    text = json.dumps(header)[:-1] + ', "a\\nb\\u0007c": {"dtype": "F32", "shape": [0]}}'
    handle, err = _open(_write(tmp_path / "key.safetensors", text, data))
    assert not handle and "a?b?c is not dtype, shape and data_offsets" in err and "\n" not in err, err


def _opens_in_time(open_: object, path: Path) -> tuple[bool, object]:
    """(finished within 10 s, its result) of open_(path) on a thread; a FIFO left blocking is released."""
    result: list[object] = []
    worker = threading.Thread(target=lambda: result.append(open_(path)), daemon=True)
    worker.start()
    worker.join(10)
    if worker.is_alive():  # blocked in open(): a writer releases it, so the test ends
        with open(path, "wb"):
            pass
        worker.join(10)
        return False, None
    return True, result[0]


def test_a_fifo_or_a_device_is_refused_not_waited_on(export: Path, tmp_path: Path) -> None:
    fifo = tmp_path / "fifo.safetensors"
    os.mkfifo(fifo)
    done, (handle, err) = _opens_in_time(_open, fifo)  # type: ignore[misc]
    assert done and not handle and "it is not a regular file" in err, err
    done, answer = _opens_in_time(is_safetensors, fifo)
    assert done and answer is False
    zero = tmp_path / "zero.safetensors"
    zero.symlink_to("/dev/zero")
    handle, err = _open(zero)
    assert not handle and "it is not a regular file" in err
    handle, err = _open(tmp_path)
    assert not handle and "it is not a regular file" in err


def test_the_python_reader_refuses_a_key_twice_and_a_deep_header(export: Path, tmp_path: Path) -> None:
    header, data = _parts(export)
    text = json.dumps(header)
    lower = json.dumps(header["solve.lower"])
    twice = _write(tmp_path / "twice.safetensors", text[:-1] + f', "solve.lower": {lower}}}', data)
    deep = _write(tmp_path / "deep.safetensors", '{"a":' + "[" * 100_000 + "]" * 100_000 + "}", data)
    inner = dict(header["__metadata__"], dcmik="[" * 100_000 + "]" * 100_000)
    meta_deep = _write(tmp_path / "meta.safetensors", json.dumps({**header, "__metadata__": inner}), data)
    for path, words in (
        (twice, "its header is not JSON (the key 'solve.lower' twice in one object)"),
        (deep, "its header is not JSON (it is nested too deeply)"),
    ):
        with pytest.raises(DcmikError, match=r"\(") as caught:
            read_safetensors(path)
        assert words in str(caught.value)
    for path, words in ((twice, "twice in one object"), (deep, "nested too deeply"), (meta_deep, "nested too deeply")):
        with pytest.raises(DcmikError) as caught:
            IK.from_model(path)  # was a RecursionError's traceback for the deep ones
        assert words in str(caught.value) and "\n" not in str(caught.value)
        # the torch path (dcmik info, export, train --init-from) refuses them alike: it took the key twice
        with pytest.raises(DcmikError, match=words):
            load_checkpoint(path)


def test_the_cli_says_one_line_for_a_deep_header(export: Path, tmp_path: Path, capsys) -> None:
    _, data = _parts(export)
    deep = _write(tmp_path / "deep.safetensors", '{"a":' + '{"a":' * 50_000 + "1" + "}" * 50_001, data)
    out = tmp_path / "out.json"
    code, _, err = dcmik_in_process(
        capsys, "solve", "--model", str(deep), "--pose", "0.3,0.1,0.4", "--method", "lm", "--out", str(out)
    )
    assert code == 2 and "nested too deeply" in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


def test_the_c_reader_refuses_a_group_that_is_not_the_files_own_model(export: Path, tmp_path: Path) -> None:
    """The group and the weights are two copies of one model: where they differ (a damaged byte, an edit,
    a group grafted from another arm's export), dcmik solve and the C solve would answer differently."""
    header, data = _parts(export)
    b0, _ = header["solve.net.4"]["data_offsets"]
    changed = np.frombuffer(data[b0 : b0 + 4], "<f4") * np.float32(1.5) + np.float32(0.25)
    damaged = _write(
        tmp_path / "damaged.safetensors", json.dumps(header), data[:b0] + changed.tobytes() + data[b0 + 4 :]
    )
    handle, err = _open(damaged)
    assert not handle and "solve.net.4 is not its weights state_dict.layer2.weight (a damaged or edited file)" in err
    from dcmik_cli.geometry.arms import chain_arm

    pt = export.with_suffix(".pt")
    grafted = tmp_path / "grafted.safetensors"  # the same weights, the group of a 3-joint chain
    write_safetensors(read_checkpoint_dict(pt), pt, grafted, solve_group(chain_arm(3), load_checkpoint(pt).model))
    handle, err = _open(grafted)
    assert not handle and f"solve.chain has {chain_arm(3).dof} joints, its arm 7 (a damaged or edited file)" in err, err
    wide = tmp_path / "float64.safetensors"  # a float64 group of the float32 weights: the same values
    write_safetensors(
        read_checkpoint_dict(pt), pt, wide, solve_group(load_checkpoint(pt).arm, load_checkpoint(pt).model.double())
    )
    handle, err = _open(wide)
    assert handle and err == ""


def test_a_checkpoint_renamed_safetensors_is_read_by_its_contents(export: Path, tmp_path: Path) -> None:
    """torch.load hands a path ending in .safetensors to the safetensors reader: a .pt so named was refused
    ("header too large"); an export named .pt was always read as one."""
    import shutil

    pt = export.with_suffix(".pt")
    renamed, st_as_pt = tmp_path / "model.safetensors", tmp_path / "export.pt"
    shutil.copyfile(pt, renamed)
    shutil.copyfile(export, st_as_pt)
    pose = [0.3, 0.1, 0.4, 0.0, 0.0, 0.0, 1.0]
    ref = IK.from_model(pt).solve(pose, method="lm")
    for path in (renamed, st_as_pt):
        got = IK.from_model(path).solve(pose, method="lm")
        np.testing.assert_array_equal(got.q, ref.q)


@pytest.mark.parametrize("suffix", [".safetensors", ".onnx"])
def test_an_export_the_folder_refuses_is_one_line(
    export: Path, suffix: str, tmp_path: Path, capsys, monkeypatch
) -> None:
    """A folder that check_output allows but that refuses the file (/proc for root; a full disk) was an
    OSError's traceback."""
    pt = export.with_suffix(".pt")
    if suffix == ".onnx":
        pytest.importorskip("onnx")
    if Path("/proc").is_dir():
        code, _, err = dcmik_in_process(capsys, "export", "--model", str(pt), "--out", f"/proc/m{suffix}")
        assert code == 2 and len(err.strip().splitlines()) == 1 and "--out /proc/m" in err, err
    if suffix == ".safetensors":
        import safetensors.torch

        def full(*_args: object, **_kwargs: object) -> None:
            raise OSError(28, "No space left on device")

        monkeypatch.setattr(safetensors.torch, "save_file", full)
        out = tmp_path / "m.safetensors"
        code, _, err = dcmik_in_process(capsys, "export", "--model", str(pt), "--out", str(out))
        assert code == 2 and err.strip().endswith(f"cannot write --out {out}: No space left on device"), err
        assert not out.exists() and not list(tmp_path.iterdir())  # no temporary left behind


def test_an_export_is_as_readable_as_any_new_file(export: Path, tmp_path: Path) -> None:
    """safetensors' save_file made the file 0600: a controller running as another user could not open it.
    The export's mode is the umask's, as the .pt's and the .onnx's are."""
    pt = export.with_suffix(".pt")
    old = os.umask(0o022)
    try:
        out = tmp_path / "m.safetensors"
        write_safetensors(read_checkpoint_dict(pt), pt, out)
        assert out.stat().st_mode & 0o777 == 0o644
    finally:
        os.umask(old)
