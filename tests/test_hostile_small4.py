"""Hostile input, fourth probe, the smaller cases: an option given twice, a checkpoint's unknown cell
reported as a flag the command lacks, an embedded URDF edited by hand, SIGTERM's exit status from
``train``.

Before: a second ``--tool`` silently replaced the first; ``solve`` on a checkpoint whose cell is unknown
said "``--cell 'gru'`` is unknown" (solve has no ``--cell``); a checkpoint whose stored URDF (its arm's or
its prior's) was edited loaded without a word, its model no longer its arm's; ``train`` exited 130 on
SIGTERM where every other command exits 143.
"""

from __future__ import annotations

import signal
import time
from pathlib import Path

import pytest
import torch
import typer
from cli_run import dcmik_in_process, dcmik_spawn
from test_urdf import UNSEEN_URDF

from dcmik_cli.cli.app import app
from dcmik_cli.cli.common import repeated_option


def _valued_options() -> list[tuple[str, str, bool]]:
    """``(command, flag, repeatable)`` of every option of every command that takes a value."""
    group = typer.main.get_command(app)
    rows = []
    for name, command in group.commands.items():
        for param in command.params:
            if param.param_type_name == "option" and not param.is_flag:
                rows.append((name, param.opts[0], bool(param.multiple)))
    return rows


def test_every_single_valued_option_of_every_command_given_twice_is_refused() -> None:
    """The class: what the parser would silently replace (``--tool``, ``--out``, ``--urdf`` ...), in both
    spellings; the options made to repeat (``--pose``, ``--model``) are left alone."""
    rows = _valued_options()
    assert ("solve", "--tool", False) in rows and ("solve", "--pose", True) in rows
    group = typer.main.get_command(app)
    for command, flag, repeatable in rows:
        for args in (
            [command, flag, "a", flag, "b"],
            [command, f"{flag}=a", "--", "x"],
            [command, f"{flag}=a", flag, "b"],
        ):
            why = repeated_option(group, args)
            twice = args.count(flag) + sum(a.startswith(flag + "=") for a in args) > 1
            if repeatable or not twice:
                assert why is None, (args, why)
            else:
                assert why is not None and why.startswith(f"{flag} is given twice"), (args, why)
    # a value that looks like the flag is a value, not a second flag
    assert repeated_option(group, ["solve", "--targets", "--tool", "--tool", "x"]) is None


@pytest.mark.parametrize("command", ["solve", "eval", "calibrate"])
def test_a_second_tool_is_refused(command: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = [command, "--tool", "0,0,0.1", "--tool", "0,0,0.2", "--out", str(tmp_path / "o.json")]
    code, stdout, err = dcmik_in_process(capsys, *args)
    assert (
        code == 2 and err.strip() == "error: --tool is given twice; give it once (a second one would replace the first)"
    )
    assert stdout == "" and list(tmp_path.iterdir()) == []


def test_a_checkpoints_unknown_cell_names_the_file_not_a_flag(
    tiny_chain_model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    d = torch.load(tiny_chain_model, weights_only=True)
    d["model_config"]["cell"] = "gru"
    bad = tmp_path / "gru.pt"
    torch.save(d, bad)
    for args in (
        ["solve", "--model", str(bad), "--pose", "0.5,0.1,0", "--out", str(tmp_path / "s.json")],
        ["eval", "--model", str(bad), "--targets", "2", "--out", str(tmp_path / "e")],
    ):
        code, _, err = dcmik_in_process(capsys, *args)
        assert code == 2 and len(err.strip().splitlines()) == 1, err
        assert str(bad) in err and "'cell' 'gru' is unknown" in err and "--cell" not in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["gru.pt"]


@pytest.fixture(scope="module")
def urdf_models(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A whole-pose model of a URDF arm, and a residual one over the same URDF as its prior."""
    from cli_run import dcmik_process

    folder = tmp_path_factory.mktemp("urdf-models")
    urdf = folder / "unseen.urdf"
    urdf.write_text(UNSEEN_URDF)
    data, whole, residual = folder / "d.parquet", folder / "whole.pt", folder / "residual.pt"
    tiny = ["--epochs", "1", "--blocks", "2", "--cells", "1"]
    for args in (
        ["gen-data", "--urdf", str(urdf), "--ee-link", "tool", "--samples", "300", "--out", str(data)],
        ["train", "--data", str(data), *tiny, "--out", str(whole)],
        ["train", "--data", str(data), "--prior", str(urdf), "--prior-ee-link", "tool", *tiny, "--out", str(residual)],
    ):
        run = dcmik_process(*args, timeout=600)
        assert run.returncode == 0, run.stderr[-2000:]
    return {"whole": whole, "residual": residual}


@pytest.mark.parametrize(("model", "where"), [("whole", "arm"), ("residual", "prior"), ("residual", "arm")])
def test_an_embedded_urdf_edited_by_hand_is_refused(
    urdf_models: dict[str, Path], model: str, where: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    d = torch.load(urdf_models[model], weights_only=True)
    text = d[where]["urdf"]
    assert d[where]["urdf_sha256"]  # stored by every writer
    edited = text.replace('xyz="0.1 0 0"', 'xyz="0.11 0 0"', 1)  # a link 1 cm longer
    assert edited != text
    d[where]["urdf"] = edited
    bad = tmp_path / "edited.pt"
    torch.save(d, bad)
    code, _, err = dcmik_in_process(
        capsys, "solve", "--model", str(bad), "--pose", "0.3,0.1,0.4", "--out", str(tmp_path / "s.json")
    )
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert str(bad) in err and "urdf_sha256" in err, err
    # untouched, it loads; an older file without the digest loads too (nothing to check it against)
    d[where]["urdf"] = text
    del d[where]["urdf_sha256"]
    torch.save(d, bad)
    code, _, err = dcmik_in_process(capsys, "info", str(bad))
    assert code == 0, err


def test_sigterm_ends_train_with_143_as_every_command(tmp_path: Path, tiny_chain_model: Path) -> None:
    from dcmik_cli.data.generate import GenDataConfig, generate_dataset
    from dcmik_cli.geometry.arms import chain_arm

    data, out = tmp_path / "d.parquet", tmp_path / "m.pt"
    generate_dataset(chain_arm(2), GenDataConfig(samples=2000, seed=0), data)
    proc = dcmik_spawn(
        "train", "--data", str(data), "--epochs", "100000", "--blocks", "4", "--cells", "2", "--out", str(out)
    )
    try:
        deadline = time.monotonic() + 300
        while not out.exists() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
        assert out.exists(), "no epoch finished in time"
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, stderr[-2000:]
    assert "interrupted: saved epoch" in stderr and "Traceback" not in stderr
