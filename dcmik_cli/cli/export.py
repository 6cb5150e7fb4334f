"""``dcmik export``: a trained model for another runtime, as ``.safetensors`` or ``.onnx``.

The library is :mod:`dcmik_cli.learning.exported`; this layer checks the files, writes the output only
when the export worked, and prints what was written.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer

from dcmik_cli.cli.common import console, summary_table
from dcmik_cli.io import check_output, command_files

FORMATS = (".safetensors", ".onnx")
OUT_HELP = "FILE.safetensors (weights and a JSON header, no pickle) or FILE.onnx (the forward model)"


@command_files(inputs=["model"], outputs=["out"])
def export(
    model: Annotated[Path, typer.Option("--model", help="the trained model (.pt, or an exported .safetensors)")],
    out: Annotated[
        Path,
        typer.Option(
            "--out", help="FILE.safetensors (weights + a JSON header, no pickle) or FILE.onnx (forward model)"
        ),
    ],
) -> None:
    """Export a trained model: FILE.safetensors for dcmik and other runtimes, or FILE.onnx, the forward model (q in the arm's units -> position in metres and quaternion x, y, z, w; opset 18, dynamic batch).

    Every command that takes --model takes the .safetensors file and gives the same answers as the .pt. The .onnx file needs the export extra (pip install 'dcmik[export]').
    """  # noqa: E501 - Typer keeps a docstring's line breaks: one line per paragraph
    from dcmik_cli.errors import DcmikError
    from dcmik_cli.learning.checkpoint import load_checkpoint, read_checkpoint_dict
    from dcmik_cli.learning.exported import provenance, write_onnx, write_safetensors

    suffix = out.suffix.lower()
    if suffix not in FORMATS:
        raise DcmikError(f"--out {out}: give a file ending in {' or '.join(FORMATS)}")
    check_output(out, "--out", {"--model": model})
    t0 = time.perf_counter()
    checkpoint = load_checkpoint(model)
    try:  # the folder can refuse what check_output allowed (/proc, a full disk, a folder removed meanwhile)
        if suffix == ".safetensors":
            from dcmik_cli.application.exported_solve import solve_group

            group = solve_group(checkpoint.arm, checkpoint.model)  # the C solve's tensors, where it can run it
            write_safetensors(read_checkpoint_dict(model), model, out, group)
        else:
            write_onnx(checkpoint.model, checkpoint.arm, out, provenance(model))
    except OSError as exc:
        raise DcmikError(f"cannot write --out {out}: {exc.strerror or exc}") from None
    rows = [("model", str(model)), ("format", suffix[1:]), ("bytes", f"{out.stat().st_size:,}")]
    if suffix == ".safetensors":  # whether a C program can solve with it (kernels/dcmik.h), or why not
        rows.append(("C solve", "yes (solve.* tensors)" if group[1]["c_solve"] else f"no: {group[1]['reason']}"))
    rows.append(("seconds", f"{time.perf_counter() - t0:.2f}"))
    console.print(summary_table(f"exported {out}", rows))
