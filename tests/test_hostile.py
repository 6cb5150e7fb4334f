"""Hostile input (issue 13): files that are not the output, crashes, unbounded sizes, silently wrong
answers, tracebacks and messages. Each category has a CLI case (a subprocess: exit 2, one stderr line,
no traceback, the folder byte-identical afterwards) and in-process cases of the checks behind it."""

from __future__ import annotations

import copy
import os
import re
import signal
import socket
import stat
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from cli_run import ROOT, dcmik_process, dcmik_spawn

from dcmik_cli.data.datasets import read_dataset, read_vectors, vector_array
from dcmik_cli.data.generate import GenDataConfig, generate_dataset
from dcmik_cli.errors import DcmikError
from dcmik_cli.geometry.arms import chain_arm, urdf_arm, urdf_arm_from_text
from dcmik_cli.geometry.arms.pybullet import PyBulletArm
from dcmik_cli.geometry.urdf_checks import check_urdf_text
from dcmik_cli.io import Interrupted, atomic_path, check_output, interrupts_raise
from dcmik_cli.learning.checkpoint import check_optimizer_state, load_checkpoint, model_from_dict, read_checkpoint_dict
from dcmik_cli.learning.training import TrainConfig, make_optimizer, train_model
from dcmik_cli.limits import MEMORY_ENV, check_arm_limits, check_memory, check_size

URDF = ROOT / "data/arms/crustcrawler4.urdf"


def dcmik(*args: str, env: dict[str, str] | None = None, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return dcmik_process(*args, env=env, timeout=timeout)


def snapshot(folder: Path) -> dict[str, Any]:
    """Every entry under ``folder``: the bytes of regular files, the kind and target of the rest
    (a FIFO is never opened: reading it would block)."""
    out: dict[str, Any] = {}
    for p in sorted(folder.rglob("*")):
        st = p.lstat()
        key = str(p.relative_to(folder))
        if stat.S_ISLNK(st.st_mode):
            out[key] = ("link", os.readlink(p))
        elif stat.S_ISREG(st.st_mode):
            out[key] = p.read_bytes()
        else:
            out[key] = ("special", stat.S_IFMT(st.st_mode))
    return out


def assert_refused(r: subprocess.CompletedProcess[str], before: dict[str, Any], folder: Path, *words: str) -> None:
    """Exit 2, exactly one stderr line starting ``error:`` (with ``words``), no traceback, the folder
    unchanged: no new file (temporary ones included) and every old one byte-identical."""
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    lines = r.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr[-2000:]
    assert "Traceback" not in r.stderr + r.stdout and "\x1b[" not in r.stderr
    for word in words:
        assert word in lines[0], lines[0]
    assert snapshot(folder) == before


def strip_comments(text: str) -> str:
    return re.sub(r"<!--.*?-->", "", text, flags=re.S)


CRUST = strip_comments(URDF.read_text())
# name -> (mutation of crustcrawler4, words of the refusal)
URDF_CASES = {
    "duplicate_joint": (lambda t: t.replace('name="elbow_pitch"', 'name="shoulder_pitch"'), "two joints"),
    "duplicate_link": (lambda t: t.replace("</robot>", '<link name="forearm_link"/></robot>'), "two links"),
    "nan_origin": (lambda t: t.replace('xyz="0 0 0.17"', 'xyz="0 0 nan"'), "not finite"),
    "inf_origin": (lambda t: t.replace('xyz="0 0 0.17"', 'xyz="0 0 inf"'), "not finite"),
    "nan_inertial_origin": (lambda t: t.replace('xyz="0 0 0.03"', 'xyz="0 0 nan"', 1), "link 'base_link'"),
    "nan_axis": (lambda t: t.replace('<axis xyz="0 1 0"/>', '<axis xyz="0 nan 1"/>', 1), "not finite"),
    "two_value_axis": (lambda t: t.replace('<axis xyz="0 1 0"/>', '<axis xyz="0 1"/>', 1), "2 value(s)"),
    "zero_axis": (lambda t: t.replace('<axis xyz="0 1 0"/>', '<axis xyz="0 0 0"/>', 1), "zero axis"),
    "infinite_limit": (lambda t: t.replace('lower="-2.094"', 'lower="-inf"'), "not finite"),
    "huge_limit": (lambda t: t.replace('upper="2.094"', 'upper="1e300"'), "beyond"),
    "lower_above_upper": (lambda t: t.replace('lower="-2.094" upper="2.094"', 'lower="2" upper="1"'), "above"),
    "mimic": (
        lambda t: t.replace('<limit lower="-2.094"', '<mimic joint="shoulder_pitch"/><limit lower="-2.094"'),
        "mimic",
    ),
}


@pytest.fixture(scope="module")
def base(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A 2-joint chain dataset and a 1-epoch model with its training state (for --resume)."""
    d = tmp_path_factory.mktemp("hostile")
    paths = {"data": d / "data.parquet", "model": d / "model.pt"}
    generate_dataset(chain_arm(2), GenDataConfig(samples=200, seed=0), paths["data"])
    torch.manual_seed(0)
    train_model(paths["data"], paths["model"], TrainConfig(blocks=3, cells=2, epochs=1, batch_size=64))
    return paths


def tampered(src: Path, dst: Path, change: Any) -> Path:
    d = torch.load(src, weights_only=True)
    change(d)
    torch.save(d, dst)
    return dst


def retag(src: Path, dst: Path, change: Any) -> Path:
    """A copy of a dcmik Parquet file with its ``dcmik`` metadata changed."""
    import json

    t = pq.read_table(src)
    meta = json.loads(t.schema.metadata[b"dcmik"])
    change(meta)
    pq.write_table(t.replace_schema_metadata({b"dcmik": json.dumps(meta).encode()}), dst)
    return dst


# --- the CLI cases of every category, run side by side (each subprocess spends seconds importing torch) -
def _shrink_optimizer_state(d: dict[str, Any]) -> None:
    for entry in d["resume"]["optimizer"]["state"].values():  # wrong shapes: the fused step segfaulted
        entry["exp_avg"] = torch.zeros(1)
        entry["exp_avg_sq"] = torch.zeros(1)


def _cli_cases(base: dict[str, Path], d: Path) -> dict[str, tuple[list[str], tuple[str, ...]]]:
    """case -> (arguments, words of the one stderr line); inputs are made in ``d``."""
    os.mkfifo(d / "fifo.parquet")
    (d / "arm.urdf").write_text(URDF.read_text())
    (d / "dup.urdf").write_text(URDF_CASES["duplicate_joint"][0](CRUST))
    (d / "inf.urdf").write_text(URDF_CASES["infinite_limit"][0](CRUST))
    tampered(base["model"], d / "resume.pt", _shrink_optimizer_state)
    tampered(
        base["model"], d / "std.pt", lambda c: c["state_dict"].__setitem__("in_std", 0 * c["state_dict"]["in_std"])
    )
    retag(base["data"], d / "joints.parquet", lambda m: m["arm"].update(joints=10**8, dof=3 * 10**8))
    (d / "model.pt").write_bytes(base["data"].read_bytes())
    gen = ["gen-data", "--samples", "10"]
    out = str(d / "o.parquet")
    too_long = str(d / ("n" * (os.pathconf(d, "PC_NAME_MAX") + 1)))
    return {
        # 1. files that are not the output (was: the FIFO / the URDF replaced by a dataset)
        "fifo": ([*gen, "--chain", "2", "--out", str(d / "fifo.parquet")], ("FIFO",)),
        "out_is_the_urdf": ([*gen, "--urdf", str(d / "arm.urdf"), "--out", str(d / "." / "arm.urdf")], ("--urdf",)),
        # 2. crashes (was: exit -11, no message)
        "duplicate_joint": ([*gen, "--urdf", str(d / "dup.urdf"), "--out", out], ("two joints named",)),
        "optimizer_state": (
            ["train", "--data", str(base["data"]), "--out", str(d / "resume.pt"), "--resume", "--epochs", "2"],
            ("unusable optimizer state", "exp_avg"),
        ),
        # 3. unbounded sizes (was: 4.6 GB and minutes building a 10^8-joint arm)
        "absurd_joints": (
            ["train", "--data", str(d / "joints.parquet"), "--out", str(d / "m.pt"), "--epochs", "1"],
            ("'dof'", "more than"),
        ),
        # 4. silently wrong answers (was: exit 0 with a NaN model / a NaN dataset and RuntimeWarnings)
        "zero_in_std": (
            ["solve", "--model", str(d / "std.pt"), "--random", "3", "--iterations", "2", "--out", out],
            ("in_std",),
        ),
        "infinite_limit": ([*gen, "--urdf", str(d / "inf.urdf"), "--out", out], ("not finite",)),
        # 5. tracebacks on ordinary input
        "negative_seed": ([*gen, "--chain", "2", "--seed", "-1", "--out", out], ("--seed",)),
        "name_too_long": ([*gen, "--chain", "2", "--out", too_long], ("longer than the file system allows",)),
        # 6. messages (was: torch's advice to reload with weights_only=False)
        "parquet_as_model": (
            ["solve", "--model", str(d / "model.pt"), "--random", "3", "--out", out],
            ("not a checkpoint",),
        ),
    }


@pytest.fixture(scope="module")
def cli_runs(base: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Every CLI case started at once; case -> (result, snapshot before, its folder, words)."""
    started = {}
    for case in _cli_cases(base, tmp_path_factory.mktemp("probe")):
        folder = tmp_path_factory.mktemp(case)
        args, words = _cli_cases(base, folder)[case]
        before = snapshot(folder)
        proc = dcmik_spawn(*args)
        started[case] = (proc, args, before, folder, words)
    runs = {}
    for case, (proc, args, before, folder, words) in started.items():
        stdout, stderr = proc.communicate(timeout=300)
        runs[case] = (subprocess.CompletedProcess(args, proc.returncode, stdout, stderr), before, folder, words)
    return runs


@pytest.mark.parametrize(
    "case",
    [
        "fifo",
        "out_is_the_urdf",
        "duplicate_joint",
        "optimizer_state",
        "absurd_joints",
        "zero_in_std",
        "infinite_limit",
        "negative_seed",
        "name_too_long",
        "parquet_as_model",
    ],
)
def test_cli_refuses_hostile_input(case: str, cli_runs: dict[str, Any]) -> None:
    r, before, folder, words = cli_runs[case]
    assert_refused(r, before, folder, *words)
    assert "Warning" not in r.stderr and "weights_only" not in r.stderr


# --- 1. files that are not the output ----------------------------------------------------------
def _special_files(tmp_path: Path) -> dict[str, Path]:
    files = {"dir": tmp_path / "adir", "fifo": tmp_path / "fifo", "devnull_link": tmp_path / "null"}
    files["dir"].mkdir()
    os.mkfifo(files["fifo"])
    files["devnull_link"].symlink_to(os.devnull)
    sock_path = tmp_path / "s"
    if len(str(sock_path)) < 100:  # AF_UNIX paths are limited to ~108 bytes
        sock = socket.socket(socket.AF_UNIX)
        sock.bind(str(sock_path))
        sock.close()
        files["socket"] = sock_path
    try:
        os.mknod(tmp_path / "chardev", stat.S_IFCHR | 0o600, os.makedev(1, 3))  # a second /dev/null
        files["chardev"] = tmp_path / "chardev"
    except (PermissionError, OSError):
        pass  # not root, or the container forbids devices
    return files


def test_non_regular_outputs_are_refused_before_anything_is_written(tmp_path: Path) -> None:
    files = _special_files(tmp_path)
    assert {"dir", "fifo", "devnull_link"} <= set(files)
    before = snapshot(tmp_path)
    for name, path in files.items():
        with pytest.raises(DcmikError, match=r"is (a|not a)"):
            check_output(path)
        with pytest.raises(DcmikError), atomic_path(path) as tmp:
            tmp.write_bytes(b"x")  # pragma: no cover - never reached
        assert snapshot(tmp_path) == before, name
    assert Path(os.devnull).is_char_device()


def test_an_output_that_is_an_input_is_refused(tmp_path: Path) -> None:
    data = tmp_path / "data.parquet"
    data.write_bytes(b"input")
    (tmp_path / "hard").hardlink_to(data)
    (tmp_path / "soft").symlink_to(data)
    for alias in (data, tmp_path / "hard", tmp_path / "soft", tmp_path / "sub" / ".." / "data.parquet"):
        (tmp_path / "sub").mkdir(exist_ok=True)
        with pytest.raises(DcmikError, match="same file as --data"):
            check_output(alias, "--out", {"--data": data, "--init-from": None})
    # --trace equal to --out, neither existing yet: the same resolved path
    with pytest.raises(DcmikError, match="same file as --out"):
        check_output(tmp_path / "t.parquet", "--trace", [("--out", Path(os.path.relpath(tmp_path)) / "t.parquet")])
    check_output(tmp_path / "other.parquet", "--out", {"--data": data})  # a different file is fine
    assert data.read_bytes() == b"input"


def test_names_up_to_the_file_system_limit_work_and_temporary_names_are_no_longer(tmp_path: Path) -> None:
    name_max = os.pathconf(tmp_path, "PC_NAME_MAX")
    for length in (1, 9, 16, 40, name_max):
        name = ("x" * (length - 3) + ".pt") if length > 3 else "x" * length
        with atomic_path(tmp_path / name) as tmp:
            assert len(tmp.name.encode()) <= max(len(name.encode()), 16), tmp.name
            assert tmp.parent == tmp_path and tmp.exists()
            tmp.write_bytes(b"ok")
        assert (tmp_path / name).read_bytes() == b"ok"
        assert oct((tmp_path / name).stat().st_mode & 0o777) == oct(0o666 & ~_umask())
    multibyte = "é" * (name_max // 2)  # 2 bytes each: a temporary name must cut on a character boundary
    with atomic_path(tmp_path / multibyte) as tmp:
        tmp.write_bytes(b"ok")
    with pytest.raises(DcmikError, match="longer than the file system allows"):
        check_output(tmp_path / ("y" * (name_max + 1)))
    files = sorted(p.name for p in tmp_path.iterdir())
    assert not [f for f in files if f.endswith(".tmp")], files


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_unwritable_outputs_are_refused_up_front(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(DcmikError, match="cannot write"):
        check_output(blocker / "out.parquet")  # ENOTDIR
    with pytest.raises(DcmikError, match="not a folder"):
        check_output(blocker / "deeper" / "out.parquet")
    check_output(tmp_path / "new" / "folder" / "out.parquet")  # folders are made later, by atomic_path
    assert not (tmp_path / "new").exists()
    if os.geteuid() != 0:  # root writes into read-only folders
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o555)
        try:
            with pytest.raises(DcmikError, match="permission denied"):
                check_output(ro / "out.parquet")
        finally:
            ro.chmod(0o755)


def test_interrupts_remove_the_temporary_file(tmp_path: Path) -> None:
    previous = signal.getsignal(signal.SIGTERM)
    with pytest.raises(Interrupted) as info, interrupts_raise() as received, atomic_path(tmp_path / "x.pt") as tmp:
        tmp.write_bytes(b"partial")
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)  # pragma: no cover - the signal arrives first
    assert isinstance(info.value, KeyboardInterrupt) and received == [signal.SIGTERM]
    assert signal.getsignal(signal.SIGTERM) is previous
    assert list(tmp_path.iterdir()) == []


def test_cli_sigterm_leaves_no_file(tmp_path: Path) -> None:
    out = tmp_path / "big.parquet"
    args = ["gen-data", "--chain", "40", "--samples", "2000000", "--out", str(out)]
    proc = dcmik_spawn(*args, stdout=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while not list(tmp_path.iterdir()) and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)  # wait for the temporary file: the work has begun
        assert list(tmp_path.iterdir()), "gen-data never started writing"
        time.sleep(1.0)
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, stderr
    assert stderr.splitlines() == ["error: interrupted"], stderr
    assert list(tmp_path.iterdir()) == []


# --- 2. crashes ----------------------------------------------------------------------------------
@pytest.mark.parametrize("case", sorted(URDF_CASES))
def test_hostile_urdfs_are_refused(case: str) -> None:
    mutate, words = URDF_CASES[case]
    text = mutate(CRUST)
    assert text != CRUST, "the mutation did not apply"
    path_joints = ("base_yaw", "shoulder_pitch", "elbow_pitch", "wrist_pitch")
    with pytest.raises(DcmikError, match=re.escape(words)):
        check_urdf_text(text, "arm.urdf", path_joints)
    if case == "mimic":  # refused where the arm's path is known: by PyBulletArm (gen-data)
        with pytest.raises(DcmikError, match="mimic"):
            PyBulletArm(urdf_arm_from_text(text, source="arm.urdf"))
        check_urdf_text(text, "arm.urdf", ["base_yaw"])  # a mimic joint off the path does not matter
    else:
        with pytest.raises(DcmikError, match=re.escape(words)):  # the arm parser runs the same check first
            urdf_arm_from_text(text, source="arm.urdf")


@pytest.mark.parametrize(
    ("path", "ee"),
    [(URDF, None), ("franka_panda/panda.urdf", "panda_hand"), ("kuka_iiwa/model.urdf", None), ("r2d2.urdf", "head")],
)
def test_real_urdfs_pass_the_checks(path: Path | str, ee: str | None) -> None:
    arm = urdf_arm(path, ee_link=ee)
    check_urdf_text(arm.urdf or "", str(path), arm.joint_names)
    # what passed the checks loads in PyBullet with the kinematics dcmik reads from the same file
    q = arm.sample_joints(4, np.random.default_rng(0))
    with PyBulletArm(arm) as sim:
        poses = sim.poses(q)
    np.testing.assert_allclose(poses, arm.forward_kinematics(torch.from_numpy(q)).numpy(), atol=1e-5)


def _optimizer_cases() -> dict[str, Any]:
    def state(d: dict[str, Any]) -> dict[Any, Any]:
        return d["resume"]["optimizer"]["state"]

    def group(d: dict[str, Any]) -> dict[str, Any]:
        return d["resume"]["optimizer"]["param_groups"][0]

    return {
        "bigger exp_avg": lambda d: state(d)[0].__setitem__("exp_avg", torch.zeros(1000)),
        "vector step": lambda d: state(d)[0].__setitem__("step", torch.zeros(5)),
        "int64 exp_avg": lambda d: state(d)[0].__setitem__("exp_avg", state(d)[0]["exp_avg"].long()),
        "nan exp_avg_sq": lambda d: state(d)[1].__setitem__("exp_avg_sq", state(d)[1]["exp_avg_sq"] * np.nan),
        "missing key": lambda d: state(d)[0].pop("exp_avg_sq"),
        "unknown parameter": lambda d: state(d).__setitem__(999, dict(state(d)[0])),
        "fewer params": lambda d: group(d).__setitem__("params", [0]),
        "string betas": lambda d: group(d).__setitem__("betas", "abc"),
        "amsgrad flipped": lambda d: group(d).__setitem__("amsgrad", True),
        "not a dict": lambda d: d["resume"].__setitem__("optimizer", {"state": [], "param_groups": []}),
    }


@pytest.mark.parametrize("case", sorted(_optimizer_cases()))
def test_tampered_optimizer_states_are_refused(case: str, base: dict[str, Path], tmp_path: Path) -> None:
    d = read_checkpoint_dict(base["model"])
    model = model_from_dict(d, base["model"]).train()
    config = TrainConfig.from_json(d["train_config"])
    # the untampered state passes and loads (so the check is not simply refusing everything)
    check_optimizer_state(d["resume"]["optimizer"], make_optimizer(config, model), base["model"])
    make_optimizer(config, model).load_state_dict(d["resume"]["optimizer"])
    bad = copy.deepcopy(d)
    _optimizer_cases()[case](bad)
    with pytest.raises(DcmikError, match="optimizer state"):
        check_optimizer_state(bad["resume"]["optimizer"], make_optimizer(config, model), base["model"])


@pytest.mark.parametrize("epoch", ["abc", -3, 2.5, True])
def test_tampered_resume_fields_are_refused(epoch: Any, base: dict[str, Path], tmp_path: Path) -> None:
    path = tampered(base["model"], tmp_path / "m.pt", lambda d: d["resume"].__setitem__("epoch", epoch))
    with pytest.raises(DcmikError, match="malformed training state"):
        read_checkpoint_dict(path)


# --- 3. unbounded sizes --------------------------------------------------------------------------
def test_a_tiny_parquet_of_many_rows_is_refused_before_it_is_read(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    n = 1_000_000
    bomb = tmp_path / "bomb.parquet"
    pq.write_table(pa.table({"pose": vector_array(np.tile(np.arange(9.0), (n, 1)))}), bomb, compression="zstd")
    # the file's size depends on the installed pyarrow's encoder, so the test does not assert it; what
    # it asserts is that the refusal comes from the row count in the footer, before any column is read
    assert bomb.stat().st_size < 72_000_000 // 10  # far smaller than what it unpacks to, on any pyarrow
    assert read_vectors(bomb, "pose", 9).shape == (n, 9)  # fits without a cap
    monkeypatch.setenv(MEMORY_ENV, "50M")

    def no_read(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("the column was read before its size was checked")

    monkeypatch.setattr(pq.ParquetFile, "read", no_read)
    with pytest.raises(DcmikError, match=r"1,000,000 rows\) needs about 216.0 MB in memory, but only 52.4 MB"):
        read_vectors(bomb, "pose", 9)


def test_checkpoint_sizes_are_bounded_before_a_model_is_built(base: dict[str, Path], tmp_path: Path) -> None:
    cases = {
        "blocks": (lambda d: d["model_config"].update(blocks=10**7), "'blocks' is 10,000,000"),
        "cells": (lambda d: d["model_config"].update(cells=10**6), "'cells' is 1,000,000"),
        "fits the bounds, not memory": (lambda d: d["model_config"].update(blocks=9000, cells=900), "needs about"),
        "joints": (lambda d: d["arm"].update(joints=10**7, dof=3 * 10**7), "'dof' is 30,000,000"),
        "string blocks": (lambda d: d["model_config"].update(blocks="24"), "must be an integer"),
    }
    for name, (change, words) in cases.items():
        path = tampered(base["model"], tmp_path / "m.pt", change)
        with pytest.raises(DcmikError, match=re.escape(words)):
            load_checkpoint(path)
        assert name


def test_limits_helpers() -> None:
    assert check_size("--restarts", 4, 10) == 4
    assert check_size("--restarts", 4.0, 10) == 4
    for bad in (0, 11, "3", 2.5, True, float("nan"), None):
        with pytest.raises(DcmikError, match="--restarts"):
            check_size("--restarts", bad, 10)
    check_memory(1000, "--random 10")
    with pytest.raises(DcmikError, match=r"^--random 1e18 needs about"):
        check_memory(1e18, "--random 1e18")
    with pytest.raises(DcmikError, match="unbounded"):
        check_memory(float("inf"), "--iterations")


# --- 4. silently wrong answers -------------------------------------------------------------------
@pytest.mark.parametrize(
    ("lower", "upper", "words"),
    [
        (2.0, 0.5, "above its upper"),
        (-1e300, 1.0, "beyond"),
        (float("nan"), 1.0, "finite"),
        (-1.0, float("inf"), "finite"),
        ("a", 1.0, "not a number"),
    ],
)
def test_limits_in_artefacts_are_checked(
    lower: Any, upper: Any, words: str, base: dict[str, Path], tmp_path: Path
) -> None:
    def change(arm: dict[str, Any]) -> None:
        arm["lower"][1], arm["upper"][1] = lower, upper

    data = retag(base["data"], tmp_path / "d.parquet", lambda m: change(m["arm"]))
    with pytest.raises(DcmikError, match=re.escape(words)):
        read_dataset(data)
    model = tampered(base["model"], tmp_path / "m.pt", lambda d: change(d["arm"]))
    with pytest.raises(DcmikError, match=re.escape(words)):
        load_checkpoint(model)
    with pytest.raises(DcmikError, match=re.escape(words)):
        check_arm_limits([0.0, lower], [1.0, upper], "x")
    check_arm_limits([0.0, -1.0], [0.0, 1.0], "x")  # equal limits (a locked joint) are fine


@pytest.mark.parametrize("name", ["in_std", "out_std"])
@pytest.mark.parametrize("value", [0.0, -1.0, float("nan")])
def test_bad_normalisation_and_weights_are_refused(
    name: str, value: float, base: dict[str, Path], tmp_path: Path
) -> None:
    path = tampered(base["model"], tmp_path / "m.pt", lambda d: d["state_dict"][name].__setitem__(0, value))
    with pytest.raises(DcmikError, match=name):
        load_checkpoint(path)
    path = tampered(base["model"], tmp_path / "w.pt", lambda d: d["state_dict"]["out.weight"].__setitem__(0, np.inf))
    with pytest.raises(DcmikError, match="NaN or infinite weights"):
        load_checkpoint(path)
    assert load_checkpoint(base["model"]).model is not None


# --- 5. tracebacks on ordinary input -------------------------------------------------------------
# --- 6. messages ---------------------------------------------------------------------------------
def test_refusals_never_quote_torch_advice(tmp_path: Path) -> None:
    class Evil:
        def __reduce__(self) -> tuple[Any, tuple[str]]:
            return (os.system, ("true",))

    torch.save({"format": 1, "kind": "dcmik-model", "x": Evil()}, tmp_path / "evil.pt")
    import pickle

    with open(tmp_path / "old.pkl", "wb") as f:
        pickle.dump({"kind": "dcmik-model"}, f, protocol=4)
    for name, words in (("evil.pt", "GLOBAL posix.system"), ("old.pkl", "not a checkpoint")):
        with pytest.raises(DcmikError) as info:
            load_checkpoint(tmp_path / name)
        message = str(info.value)
        assert words in message and "weights_only" not in message and "\n" not in message, message


def test_negative_seed_is_refused_by_the_config() -> None:
    with pytest.raises(DcmikError, match="seed must be a non-negative integer"):
        GenDataConfig(samples=10, seed=-1)
    GenDataConfig(samples=10, seed=0)
