"""``dcmik info`` and the CLI's manners (issue 10).

Joint names, limits and links are checked against the URDF XML read here with the standard library;
the URDF written by ``--urdf-out`` is parsed back with yourdfpy; the version against importlib.metadata.
"""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from importlib.metadata import version
from pathlib import Path

import numpy as np
import pytest
import torch
import yourdfpy
from cli_run import dcmik_in_process as run

from dcmik_cli.cli.app import app, tidy_help
from dcmik_cli.cli.help import EXAMPLES
from dcmik_cli.data.datasets import dataset_meta, write_parquet
from dcmik_cli.geometry.arms import chain_arm, resolve_urdf_path, urdf_arm, urdf_arm_from_text
from dcmik_cli.learning.checkpoint import save_checkpoint
from dcmik_cli.learning.model import ModelConfig, PoseModel
from dcmik_cli.solving.solutions import solution_meta, write_solutions
from dcmik_cli.solving.solvers import SolveConfig, solve


def xml_limits(urdf_text: str) -> dict[str, tuple[str, float, float]]:
    """Joint name -> (type, lower, upper) straight from the XML."""
    out = {}
    for joint in ET.fromstring(urdf_text).iter("joint"):
        limit = joint.find("limit")
        if joint.get("type") in ("revolute", "prismatic") and limit is not None:
            out[joint.get("name")] = (joint.get("type"), float(limit.get("lower")), float(limit.get("upper")))
    return out


PRISMATIC_URDF = """<robot name="slider">
  <link name="base"/><link name="carriage"/><link name="arm"/><link name="tip"/>
  <joint name="slide" type="prismatic"><parent link="base"/><child link="carriage"/>
    <origin xyz="0 0 0.2"/><axis xyz="1 0 0"/><limit lower="-0.25" upper="0.5" effort="1" velocity="1"/></joint>
  <joint name="turn" type="revolute"><parent link="carriage"/><child link="arm"/>
    <origin xyz="0 0 0.1"/><axis xyz="0 0 1"/><limit lower="-1.5" upper="2" effort="1" velocity="1"/></joint>
  <joint name="tool" type="fixed"><parent link="arm"/><child link="tip"/><origin xyz="0.3 0 0"/></joint>
</robot>"""


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("info")
    panda = urdf_arm("franka_panda/panda.urdf", ee_link="panda_hand")
    q = panda.sample_joints(8, np.random.default_rng(0))
    with torch.no_grad():
        pose = panda.forward_kinematics(torch.from_numpy(q)).numpy()
    paths = {"dataset": d / "panda.parquet", "dir": d}
    write_parquet(paths["dataset"], [{"q": q, "pose": pose}], dataset_meta(panda, {"samples": 8, "seed": 0}))
    config = SolveConfig(method="exact", iterations=30)
    result = solve(panda, pose, config)
    meta = solution_meta(panda, config, result, None)
    for ext in ("parquet", "json", "csv"):
        paths[f"sol_{ext}"] = d / f"sol.{ext}"
        write_solutions(paths[f"sol_{ext}"], pose, result, meta, arm=panda)
    torch.manual_seed(0)
    model = PoseModel(ModelConfig(blocks=4, cells=2, step_width=3))
    history = [
        {"epoch": 1, "train_loss": 0.5, "val_mse": 0.04, "lr": 1e-3, "seconds": 1.5},
        {"epoch": 2, "train_loss": 0.2, "val_mse": 0.0123, "lr": 1e-3, "seconds": 1.25},
        {"epoch": 3, "train_loss": 0.1, "val_mse": 0.0189, "lr": 1e-3, "seconds": 1.0},
    ]
    train_config = {"cell": "dcm", "epochs": 5, "schedule": "default", "batch_size": 64, "seed": 3}
    train_config.update(data="chain2.parquet", rows=1234, train_rows=1110, val_rows=124)
    paths["model"] = d / "m.pt"
    save_checkpoint(paths["model"], model, chain_arm(2), train_config, history)
    paths["slider"] = d / "slider.urdf"
    paths["slider"].write_text(PRISMATIC_URDF)
    return paths


def test_info_of_a_urdf_dataset_and_urdf_out(capsys: pytest.CaptureFixture[str], files: dict) -> None:
    out_urdf = files["dir"] / "back.urdf"
    code, out, err = run(capsys, "info", str(files["dataset"]), "--urdf-out", str(out_urdf))
    assert code == 0, err
    text = resolve_urdf_path("franka_panda/panda.urdf").read_text()
    limits = xml_limits(text)
    for i in range(1, 8):
        kind, lo, hi = limits[f"panda_joint{i}"]
        row = next(line for line in out.splitlines() if f" panda_joint{i} " in line)
        assert kind in row and f"{math.degrees(lo):.2f}" in row and f"{math.degrees(hi):.2f}" in row, row
    assert "panda_finger_joint1" not in out  # not on the path to the hand
    for word in ("panda_link0", "panda_hand", "dataset (8 rows)", "deg", "panda_leftfinger"):
        assert word in out, word
    scale = sum(
        np.linalg.norm([float(v) for v in j.find("origin").get("xyz").split()])
        for j in ET.fromstring(text).iter("joint")
        if j.get("name") in {f"panda_joint{i}" for i in range(1, 8)} | {"panda_joint8", "panda_hand_joint"}
    )
    printed = re.search(r"arm length\s*│\s*([0-9.e+-]+) m", out)
    assert printed and float(printed.group(1)) == pytest.approx(scale, rel=1e-12)  # printed in full
    # the written URDF is the embedded one: the same robot for yourdfpy, and the same arm for dcmik
    robot = yourdfpy.URDF.load(str(out_urdf), build_scene_graph=False, load_meshes=False)
    assert {j.name for j in robot.robot.joints} >= {f"panda_joint{i}" for i in range(1, 8)}
    back = urdf_arm_from_text(out_urdf.read_text(), ee_link="panda_hand")
    assert back.joint_names == tuple(f"panda_joint{i}" for i in range(1, 8))
    assert not list(files["dir"].glob(".*.tmp"))


def test_info_of_a_urdf_with_a_prismatic_joint(capsys: pytest.CaptureFixture[str], files: dict) -> None:
    code, out, err = run(capsys, "info", str(files["slider"]))
    assert code == 0, err
    slide = next(line for line in out.splitlines() if " slide " in line)
    assert "prismatic" in slide and "-0.25" in slide and "0.5" in slide and " m " in slide
    turn = next(line for line in out.splitlines() if " turn " in line)
    assert f"{math.degrees(-1.5):.2f}" in turn and f"{math.degrees(2):.2f}" in turn and "deg" in turn
    assert f"{0.2 + 0.1 + 0.3!r} m" in out  # in full: 0.6000000000000001
    assert "tip" in out and "base" in out


def test_info_of_a_model(capsys: pytest.CaptureFixture[str], files: dict) -> None:
    code, out, err = run(capsys, "info", str(files["model"]))
    assert code == 0, err
    for word in ("dcm 4x2", "3 of 5", "1,234 (1,110 / 124)", "0.0123 (epoch 2)", "0.0189 (epoch 3)", "chain2", "3.8"):
        assert word in out, word
    assert "j1_c" in out and "-45.00" in out and "90.00" in out


def test_info_of_solutions(capsys: pytest.CaptureFixture[str], files: dict) -> None:
    for ext in ("parquet", "json"):
        code, out, err = run(capsys, "info", str(files[f"sol_{ext}"]))
        assert code == 0, err
        assert "solutions (8 rows)" in out and "exact" in out and "success" in out and "panda_joint7" in out
    code, out, err = run(capsys, "info", str(files["sol_csv"]))
    assert code == 0, err
    assert "CSV (8 rows" in out and "pos_err_m" in out


class _Evil:
    def __reduce__(self):  # a pickle that would run code when loaded
        return (Path.touch, (Path("/nonexistent/evil"),))


@pytest.mark.parametrize(
    "case", ["missing", "chain urdf-out", "unknown ee", "ee on a model", "junk model", "evil model", "urdf-out dir"]
)
def test_info_bad_input_is_one_line(capsys: pytest.CaptureFixture[str], files: dict, tmp_path: Path, case: str) -> None:
    target = tmp_path / "out.urdf"
    (tmp_path / "junk.pt").write_bytes(b"junk")
    torch.save({"kind": _Evil()}, tmp_path / "evil.pt")
    args = {
        "missing": ["info", str(tmp_path / "absent.parquet")],
        "chain urdf-out": ["info", str(files["model"]), "--urdf-out", str(target)],
        "unknown ee": ["info", "franka_panda/panda.urdf", "--ee-link", "nope"],
        "ee on a model": ["info", str(files["model"]), "--ee-link", "panda_hand"],
        "junk model": ["info", str(tmp_path / "junk.pt")],
        "evil model": ["info", str(tmp_path / "evil.pt")],
        "urdf-out dir": ["info", str(files["dataset"]), "--urdf-out", str(tmp_path)],
    }[case]
    code, out, err = run(capsys, *args)
    assert code == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert not target.exists() and not list(tmp_path.glob(".*.tmp"))


# --- CLI manners --------------------------------------------------------------------------------------
def test_version_and_bare_dcmik(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run(capsys, "--version")
    assert code == 0 and out.strip() == f"dcmik {version('dcmik')}" and err == ""
    code, out, err = run(capsys)
    assert code == 0 and "Usage: dcmik" in out and "info" in out and err == ""


COMMANDS = ["gen-data", "train", "solve", "eval", "info"]


@pytest.mark.parametrize("command", ["", *COMMANDS])
def test_help_shows_no_bool_metavar_and_each_default_once(capsys: pytest.CaptureFixture[str], command: str) -> None:
    code, out, err = run(capsys, *([command] if command else []), "--help")
    assert code == 0, err
    assert "<bool>" not in out
    flat = " ".join(out.split())  # rich wraps the help column
    options = re.split(r"(?= --[a-z])", flat)
    for option in options:
        assert not ("(default" in option and "[default:" in option), option
    assert "--help" in out


def test_info_help_has_the_pose_layout_and_examples(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(capsys, "info", "--help")
    assert code == 0
    out = " ".join(out.split())  # rich wraps the epilog to the terminal width
    assert "qx,qy,qz,qw" in out and "x, y, z, w order" in out and "Examples:" in out
    assert "[x, y, z / arm length" in out  # Rich markup escaped, shown as written


# Flags the examples may name before the lead wires them into `dcmik solve` (issue 10).
PENDING = {"solve": {"--pose"}}


@pytest.mark.parametrize("command", COMMANDS)
def test_examples_are_real_commands(command: str) -> None:
    lines = [line.strip() for line in EXAMPLES[command].splitlines() if line.strip().startswith("dcmik ")]
    assert len(lines) >= 2
    click_command = tidy_help(__import__("typer").main.get_command(app)).commands[command]
    known = {opt for p in click_command.params for opt in (*p.opts, *p.secondary_opts)}
    for line in lines:
        words = line.split()
        assert words[1] == command
        flags = {w for w in words if w.startswith("--")}
        unknown = flags - known - PENDING.get(command, set())
        assert not unknown, (line, unknown)
