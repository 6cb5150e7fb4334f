"""Hostile input, third probe (issue 22), case 1: every writer of every command against every input.

Each command declares its files once (:func:`dcmik_cli.io.command_files`); these tests read the
declarations and the commands' own options from the Typer app, so a new command, or a new file option,
is covered (or fails here until it declares its files) without a line added to this file.
"""

from __future__ import annotations

import itertools
import os
import re
from pathlib import Path
from typing import Any

import pytest
import typer
from cli_run import dcmik_in_process

from dcmik_cli.cli.app import COMMANDS, app, command_function
from dcmik_cli.errors import DcmikError
from dcmik_cli.io import atomic_path, command_files, files_of_command

# An option that names a file: a Path, or a text option whose name or help speaks of files and paths.
PATHISH = re.compile(r"\bfile\b|\bFILE\b|\bPATH\b|\bpath\b|\.(urdf|py|parquet|csv|json|pt)\b")
FILE_NAMES = re.compile(r"(^|_)(out|file|path|urdf|plant|prior|data|model|targets|start|trace|measurements)($|_)")
NOT_FILES = {"plant_ee_link", "plant_policy"}  # a link name ("with --plant PATH.urdf: its end-effector link"); a choice
VICTIM = b"precious input bytes"


def _commands() -> dict[str, tuple[Any, Any]]:
    """command name -> (the registered function, its click command)."""
    group = typer.main.get_command(app)
    registered = {name: command_function(name) for name in COMMANDS}
    return {name: (registered[name], cmd) for name, cmd in group.commands.items()}


def _is_file_option(param: Any) -> bool:
    annotation = repr(param.type_descriptor.annotation)
    if param.name in NOT_FILES or param.name.endswith("_link") or not ("Path" in annotation or "str" in annotation):
        return False
    if "Path" in annotation:
        return True
    text = " ".join(str(x) for x in (param.help or "", param.metavar or ""))
    return bool(PATHISH.search(text) or FILE_NAMES.search(param.name))


def test_every_file_option_of_every_command_is_declared() -> None:
    commands = _commands()
    assert {"gen-data", "train", "solve", "eval", "info"} <= set(commands)
    for name, (fn, cmd) in commands.items():
        files = getattr(fn, "dcmik_files", None)
        assert files is not None, f"dcmik {name} does not declare its files (dcmik_cli.io.command_files)"
        file_params = {p.name for p in cmd.params if _is_file_option(p)}
        undeclared = file_params - files.parameters
        assert not undeclared, f"dcmik {name}: file options {sorted(undeclared)} are neither inputs nor outputs"
        assert files.outputs or files.folders, name


def _args(cmd: Any, values: dict[str, str]) -> list[str]:
    """Command-line arguments giving each parameter in ``values`` (and a dummy for each other required one)."""
    args: list[str] = []
    positional: list[str] = []
    for p in cmd.params:
        value = values.get(p.name or "")
        if value is None and p.required:
            value = f"unused-{p.name}.parquet"
        if value is None:
            continue
        if p.param_type_name == "argument":
            positional.append(value)
        else:
            args += [p.opts[0], value]
    return [*args, *positional]


def _pairs() -> list[tuple[str, str, str]]:
    """(command, writer parameter, parameter it must not destroy): every output against every input and
    every other output of its command."""
    out = []
    for name, (fn, cmd) in sorted(_commands().items()):
        files = getattr(fn, "dcmik_files", None)
        if files is None:  # undeclared (refused above): writers guessed by name, so the pairs still run
            names = [p.name for p in cmd.params if _is_file_option(p)]
            writers = [n for n in names if n in ("out", "trace") or n.endswith("_out")]
            inputs = [n for n in names if n not in writers]
        else:
            writers = [p for p, _ in (*files.outputs, *files.folders)]
            inputs = [p for p, _ in files.inputs]
        for writer, other in itertools.product(writers, inputs + writers):
            if writer != other:
                out.append((name, writer, other))
    return out


@pytest.mark.parametrize(("command", "writer", "other"), _pairs())
def test_no_writer_destroys_an_input_of_its_command(
    command: str, writer: str, other: str, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: Any
) -> None:
    """``info FILE --urdf-out FILE`` replaced its input with URDF text and exited 0; every pair of every
    command is refused before any work (the victim need not even be a valid file)."""
    monkeypatch.chdir(tmp_path)
    victim = tmp_path / "victim.parquet"
    victim.write_bytes(VICTIM)
    _, cmd = _commands()[command]
    for spelling in ("victim.parquet", str(victim), "./sub/../victim.parquet"):
        (tmp_path / "sub").mkdir(exist_ok=True)
        code, _, err = dcmik_in_process(capsys, command, *_args(cmd, {writer: spelling, other: "victim.parquet"}))
        assert code == 2, (command, writer, other, err)
        assert err.startswith("error: ") and err.count("\n") == 1 and "same file" in err, err
        assert victim.read_bytes() == VICTIM
        assert sorted(p.name for p in tmp_path.iterdir()) == ["sub", "victim.parquet"]


def test_a_plant_file_is_an_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    plant = tmp_path / "plant.py"
    plant.write_text("def f(q):\n    return q\n")
    before = plant.read_bytes()
    code, _, err = dcmik_in_process(
        capsys, "solve", "--model", "m.pt", "--random", "2", "--plant", f"{plant}:f", "--out", str(plant)
    )
    assert code == 2 and "same file as --plant" in err, err
    assert plant.read_bytes() == before


def test_the_companion_files_of_an_output_are_checked_too(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``solve --out NAME.json`` also writes ``NAME.meta.json``: it may not be an input either."""
    start = tmp_path / "s.meta.json"
    start.write_bytes(VICTIM)
    code, _, err = dcmik_in_process(
        capsys, "solve", "--model", "m.pt", "--random", "2", "--start", str(start), "--out", str(tmp_path / "s.json")
    )
    assert code == 2 and "same file as --start" in err, err
    assert start.read_bytes() == VICTIM and sorted(p.name for p in tmp_path.iterdir()) == ["s.meta.json"]


def test_hard_links_and_symlinks_onto_an_input_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    data = tmp_path / "data.parquet"
    data.write_bytes(VICTIM)
    (tmp_path / "hard.urdf").hardlink_to(data)
    (tmp_path / "soft.urdf").symlink_to(data)
    for alias in ("hard.urdf", "soft.urdf"):
        code, _, err = dcmik_in_process(capsys, "info", str(data), "--urdf-out", str(tmp_path / alias))
        assert code == 2 and "same file as FILE" in err, err
    assert data.read_bytes() == VICTIM


def test_writes_inside_a_command_are_checked_against_its_inputs(tmp_path: Path, monkeypatch: Any) -> None:
    """The second line of defence: a writer that was handed an input path by mistake, a path the command
    never declared, and relative paths after user code changed the working folder."""
    monkeypatch.chdir(tmp_path)
    data = tmp_path / "data.parquet"
    data.write_bytes(VICTIM)

    @command_files(inputs=["data"], outputs=["out"], folders=["report"])
    def command(data: Path, out: Path, report: Path) -> None:
        os.chdir(tmp_path / "elsewhere")  # what a plant may do
        with atomic_path("o.parquet", "--out") as tmp:
            tmp.write_bytes(b"ok")
        with atomic_path(Path("reports") / "r.md", "report") as tmp:
            tmp.write_bytes(b"ok")
        with pytest.raises(DcmikError, match="same file as --data"), atomic_path("data.parquet", "--out"):
            pass  # pragma: no cover
        with pytest.raises(RuntimeError, match="does not declare"), atomic_path("stray.parquet", "stray"):
            pass  # pragma: no cover

    (tmp_path / "elsewhere").mkdir()
    command(data=Path("data.parquet"), out=Path("o.parquet"), report=Path("reports"))
    assert (tmp_path / "o.parquet").read_bytes() == b"ok" and (tmp_path / "reports" / "r.md").exists()
    assert sorted(p.name for p in (tmp_path / "elsewhere").iterdir()) == []
    assert data.read_bytes() == VICTIM
    with files_of_command(command.dcmik_files, {"data": data, "out": tmp_path / "x.parquet"}):
        pass
    with atomic_path(tmp_path / "free.parquet") as tmp:  # outside a command (the API): no declaration needed
        tmp.write_bytes(b"ok")


def test_inputs_that_are_not_regular_files_are_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Probed beyond the issue: a FIFO or a folder given as an input was "file not found"."""
    os.mkfifo(tmp_path / "fifo.parquet")
    (tmp_path / "folder.parquet").mkdir()
    for name, kind in (("fifo.parquet", "a FIFO"), ("folder.parquet", "a directory")):
        args = ["train", "--data", str(tmp_path / name), "--out", str(tmp_path / "m.pt")]
        code, _, err = dcmik_in_process(capsys, *args)
        assert code == 2 and f"--data {tmp_path / name} is {kind}" in err and err.count("\n") == 1, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fifo.parquet", "folder.parquet"]
