"""A trained model for other runtimes (``dcmik export``): safetensors weights and an ONNX forward model.

- ``FILE.safetensors``: the checkpoint without pickle — every weight a named tensor (``state_dict.<name>``)
  and everything else (arm, model config, normalisation, prior, training history, units, provenance) one
  JSON object under the header's ``__metadata__["dcmik"]``. The optimizer state of ``--resume`` is left
  out. :func:`read_exported_dict` gives back the same plain dict that :func:`~dcmik_cli.learning.checkpoint.
  read_checkpoint_dict` reads from a ``.pt``, so every command that takes ``--model`` takes this file and
  builds, checks and solves with the same model (the same weights, bit for bit). Beside the weights, a
  model that the C solve can run has the ``solve.*`` tensors (:mod:`dcmik_cli.application.exported_solve`
  makes them; ``kernels/dcmik.h`` reads them), and the header's ``__metadata__["dcmik.c_solve"]`` says
  whether it has them and, where not, why; the reader here leaves both alone.
- ``FILE.onnx``: the forward model as an ONNX graph, opset :data:`ONNX_OPSET`: input ``q`` float32
  ``(batch, dof)`` (joint values in the arm's units: radians, metres for prismatic joints), outputs
  ``position`` ``(batch, 3)`` in metres in the base frame and ``quaternion`` ``(batch, 4)``, x, y, z, w with
  ``w >= 0``, of the end effector; ``batch`` is dynamic. A residual model's prior is part of the graph. The
  arm's JSON and the units are in the model's metadata (``dcmik``). Needs the ``export`` extra (``onnx``).
"""

from __future__ import annotations

import contextlib
import copy
import datetime as dt
import hashlib
import json
import logging
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from dcmik_cli.errors import DcmikError
from dcmik_cli.io import atomic_path
from dcmik_cli.learning.exported_net import (  # the file's layout, one place (the torch-free reader's)
    METADATA_KEY,
    PREFIX,
    SOLVE_PREFIX,
    is_safetensors,
)
from dcmik_cli.limits import check_memory

SOLVE_METADATA_KEY = "dcmik.c_solve"
ONNX_OPSET = 18
SAFETENSORS_SUFFIX = ".safetensors"


def units(arm_json: dict[str, Any]) -> dict[str, Any]:
    """What the exported model's numbers mean, for a reader who has only the file."""
    return {
        "joints": arm_json.get("joint_units") or "radians (metres for prismatic joints)",
        "position": "metres, base frame",
        "quaternion": "x, y, z, w (w >= 0)",
        "pose9": "[p / scale (3), z axis (3), x axis (3)], base frame (the model's internal output)",
    }


def provenance(source: str | os.PathLike[str]) -> dict[str, Any]:
    from dcmik_cli import __version__

    digest = hashlib.sha256(Path(source).read_bytes()).hexdigest()
    now = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")
    return {"source": str(source), "source_sha256": digest, "dcmik": __version__, "exported": now}


def write_safetensors(
    d: dict[str, Any],
    source: str | os.PathLike[str],
    out: str | os.PathLike[str],
    solve: tuple[dict[str, np.ndarray], dict[str, Any]] | None = None,
) -> None:
    """Write the checkpoint dict ``d`` (from ``read_checkpoint_dict(source)``) as ``out`` (atomically);
    ``solve``: the C solve's tensors (named ``solve.*``) and the ``dcmik.c_solve`` header object
    (:func:`dcmik_cli.application.exported_solve.solve_group`)."""
    from safetensors.torch import save_file

    tensors = {PREFIX + k: v.detach().cpu().contiguous() for k, v in d["state_dict"].items()}
    rest = {k: v for k, v in d.items() if k not in ("state_dict", "resume")}
    rest["units"] = units(d["arm"])
    rest["provenance"] = provenance(source)
    meta = {METADATA_KEY: json.dumps(rest, allow_nan=True)}
    if solve is not None:
        arrays, c_solve = solve
        assert all(k.startswith(SOLVE_PREFIX) for k in arrays)
        tensors.update({k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in arrays.items()})
        meta[SOLVE_METADATA_KEY] = json.dumps(c_solve)
    with atomic_path(out) as tmp:
        save_file(tensors, str(tmp), metadata=meta)


def read_exported_dict(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The plain checkpoint dict of an exported ``.safetensors`` file (checked as a ``.pt``'s is by the
    caller, :func:`~dcmik_cli.learning.checkpoint.read_checkpoint_dict`)."""
    from safetensors import SafetensorError, safe_open

    if not is_safetensors(path):
        raise DcmikError(f"{path} is not a safetensors file")
    check_memory(2 * Path(path).stat().st_size, f"model {path}")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            names = list(f.keys())  # safe_open has no iterator
            tensors = {k: f.get_tensor(k) for k in names if k.startswith(PREFIX)}  # solve.*: the C solve's
    except (SafetensorError, OSError, ValueError) as exc:
        raise DcmikError(f"{path} is not a readable safetensors file: {str(exc).splitlines()[0][:160]}") from None
    if METADATA_KEY not in meta:
        raise DcmikError(f"{path} is a safetensors file but not a dcmik model (no {METADATA_KEY!r} metadata)")
    try:
        d = json.loads(meta[METADATA_KEY])
    except json.JSONDecodeError as exc:
        raise DcmikError(f"{path}: its dcmik metadata is not JSON ({exc.msg})") from None
    if not isinstance(d, dict):
        raise DcmikError(f"{path}: its dcmik metadata is not a JSON object")
    stray = sorted(k for k in names if not k.startswith((PREFIX, SOLVE_PREFIX)))
    if stray:
        raise DcmikError(f"{path} holds tensors that are not weights: {', '.join(stray[:3])}")
    d["state_dict"] = {k[len(PREFIX) :]: v for k, v in tensors.items()}
    return d


# --- ONNX ------------------------------------------------------------------------------------------
def _rotation(pose: Tensor) -> Tensor:
    """``(N, 3, 3)`` from the 9-vector's axes, re-orthonormalised z first (as ``units.axes_to_rotation``)."""
    z = pose[:, 3:6] / torch.linalg.vector_norm(pose[:, 3:6], dim=1, keepdim=True)
    x = pose[:, 6:9] - (pose[:, 6:9] * z).sum(1, keepdim=True) * z
    x = x / torch.linalg.vector_norm(x, dim=1, keepdim=True)
    y = torch.linalg.cross(z, x)
    return torch.stack([x, y, z], dim=-1)


def matrix_to_quat_branchless(R: Tensor) -> Tensor:
    """``(N, 4)`` x, y, z, w, ``w >= 0``, of ``R (N, 3, 3)``: Shepperd's method as
    :func:`~dcmik_cli.geometry.units.matrix_to_quat`, the case chosen by masks instead of an index, so
    the graph has no data-dependent control flow."""
    r00, r01, r02 = R[:, 0, 0], R[:, 0, 1], R[:, 0, 2]
    r10, r11, r12 = R[:, 1, 0], R[:, 1, 1], R[:, 1, 2]
    r20, r21, r22 = R[:, 2, 0], R[:, 2, 1], R[:, 2, 2]
    t = torch.stack([1 + r00 + r11 + r22, 1 + r00 - r11 - r22, 1 - r00 + r11 - r22, 1 - r00 - r11 + r22], 1)
    big = t.max(dim=1, keepdim=True).values
    first = torch.cumsum((t >= big).to(t.dtype), dim=1)  # the first maximum, as argmax picks it
    pick = ((t >= big) & (first == 1)).to(t.dtype)  # (N, 4) one-hot
    s = 2.0 * torch.sqrt(torch.clamp(big[:, 0], min=1e-30))
    q4 = s * s / 4
    cand = torch.stack(
        [
            torch.stack([r21 - r12, r02 - r20, r10 - r01, q4], 1),
            torch.stack([q4, r01 + r10, r02 + r20, r21 - r12], 1),
            torch.stack([r01 + r10, q4, r12 + r21, r02 - r20], 1),
            torch.stack([r02 + r20, r12 + r21, q4, r10 - r01], 1),
        ],
        1,
    )  # (N, case, 4)
    q = (cand * pick.unsqueeze(-1)).sum(1) / s.unsqueeze(-1)
    return q * torch.where(q[:, 3:4] < 0, -1.0, 1.0)


class MetresPose(nn.Module):
    """``q (N, dof) -> (position (N, 3) m, quaternion (N, 4) x, y, z, w)`` of a dcmik model."""

    def __init__(self, model: nn.Module, scale: float) -> None:
        super().__init__()
        self.model = model
        self.scale = float(scale)

    def forward(self, q: Tensor) -> tuple[Tensor, Tensor]:
        pose = self.model(q).to(torch.float32)
        return pose[:, :3] * self.scale, matrix_to_quat_branchless(_rotation(pose))


def _traceable(model: nn.Module) -> nn.Module:
    """The model on its op-by-op path: the fused engine and compiled kernels are not graph operators."""
    for m in model.modules():
        if hasattr(m, "fused"):
            m.fused = False
    return model


def write_onnx(model: nn.Module, arm: Any, out: str | os.PathLike[str], provenance: dict[str, Any]) -> None:
    """Write the forward model of ``model`` (a PoseModel or a ResidualModel) for ``arm`` as ONNX."""
    try:
        import onnx
    except ImportError:
        raise DcmikError("writing ONNX needs the onnx package: pip install 'dcmik[export]'") from None
    wrapper = MetresPose(_traceable(copy.deepcopy(model)).float().eval(), arm.scale).eval()  # the caller's stays
    example = torch.as_tensor(arm.sample_joints(2, np.random.default_rng(0)), dtype=torch.float32)
    with atomic_path(out) as tmp:
        batch = torch.export.Dim("batch", min=1)
        quiet = logging.getLogger("torch.onnx")  # its notes (torchvision's ops skipped) are not the user's
        level, quiet.level = quiet.level, logging.ERROR
        with torch.no_grad(), warnings.catch_warnings(), contextlib.ExitStack() as stack:
            stack.callback(quiet.setLevel, level)
            warnings.simplefilter("ignore")  # the exporter's progress notes are not the user's business
            program = torch.onnx.export(
                wrapper,
                (example,),
                input_names=["q"],
                output_names=["position", "quaternion"],
                dynamic_shapes=({0: batch},),
                opset_version=ONNX_OPSET,
                dynamo=True,
                verbose=False,
            )
            program.save(str(tmp))
        graph = onnx.load(str(tmp))
        meta = {"arm": arm.to_json(), "units": units(arm.to_json()), "provenance": provenance}
        entry = graph.metadata_props.add()
        entry.key, entry.value = METADATA_KEY, json.dumps(meta)
        graph.doc_string = "dcmik forward model: q (batch, dof) -> position (batch, 3) m, quaternion (batch, 4) xyzw"
        onnx.save(graph, str(tmp))
