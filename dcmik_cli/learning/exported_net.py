"""An exported model read without torch (``FILE.safetensors`` of ``dcmik export``): numpy and the standard
library only, so that ``dcmik solve --model FILE.safetensors --method lm`` runs in the plain compiled library
(:mod:`dcmik_cli.solving.solvers.plain`) and never imports torch.

- :func:`read_safetensors`: the header's JSON and every tensor as a numpy array at its data offsets. Every
  size is checked before anything is read: the header's length against the file, each entry's dtype,
  shape and offsets, the offsets covering the data without a hole or an overlap, the file's size against
  the memory. A file that lies is refused in one line (:class:`~dcmik_cli.errors.DcmikError`).
- :func:`exported_net`: the model of an exported file. A gated model (``dcm``,
  ``lstm``, without a prior) whose every field passes the checks the torch path makes
  (:func:`~dcmik_cli.learning.checkpoint.read_checkpoint_dict`, ``model_from_dict``, ``load_checkpoint``:
  its kind, format, arm, sizes, the weights' names, shapes and finite values, positive standard deviations)
  gives an :class:`ExportedNet`; anything else ``None``: the torch path loads it
  (:func:`dcmik_cli.learning.loading.load_model`), whose refusals then speak in their own words.
- :class:`ExportedNet`: the arm, the model's sizes and its 13 arrays as the kernel takes them (the torch
  model's ``model_tensors``: float32, as ``load_checkpoint`` casts the weights). What needs the torch model
  (another engine, a plant, a tool frame) asks :func:`dcmik_cli.learning.loading.torch_model`, which loads
  it from the same file.
"""

from __future__ import annotations

import json
import math
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dcmik_cli.errors import DcmikError
from dcmik_cli.geometry.arms import Arm, check_arm_json
from dcmik_cli.limits import MAX_BLOCKS, MAX_CELLS, MAX_STEP_WIDTH, check_memory

FORMAT_VERSION = 1  # a checkpoint's format and kind (checkpoint.py reads them from here)
KIND = "dcmik-model"
METADATA_KEY = "dcmik"
PREFIX = "state_dict."  # the weights
SOLVE_PREFIX = "solve."  # the C solve's tensors (application/exported_solve.py): read and checked, not used here
MAX_HEADER = 100_000_000  # bytes of JSON header: far above any model's (a URDF and a history)
# safetensors' dtypes that numpy reads (little-endian); its others (BF16, F8_*) are left to the torch reader
DTYPES = {
    "F64": "<f8", "F32": "<f4", "F16": "<f2", "I64": "<i8", "I32": "<i4", "I16": "<i2", "I8": "i1",
    "U64": "<u8", "U32": "<u4", "U16": "<u2", "U8": "u1", "BOOL": "?",
}  # fmt: skip
TORCH_ONLY_DTYPES = ("BF16", "F8_E4M3", "F8_E5M2")
BUFFERS = ("in_mean", "in_std", "out_mean", "out_std")
FORWARD_MODE_LIMIT = 18  # recurrent/base.py's forward_mode_limit with the compiled steps (tested alike)
GATED = {"dcm": True, "lstm": False}  # the kernel's cells: the DCM has gate-to-gate weights (v), the LSTM none


class TorchOnlyError(Exception):
    """The file is readable only by the torch reader (a dtype numpy lacks)."""


def is_safetensors(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` starts as a safetensors file does: an 8-byte little-endian header length that
    fits the file, then a JSON object."""
    try:
        with open(path, "rb") as f:
            head = f.read(9)
            size = os.fstat(f.fileno()).st_size
    except OSError:
        return False
    if len(head) < 9:
        return False
    (n,) = struct.unpack("<Q", head[:8])
    return head[8:9] == b"{" and 0 < n <= min(MAX_HEADER, size - 8)


def _entry(name: str, value: Any, data_size: int) -> tuple[str, tuple[int, ...], int, int]:
    """``(numpy dtype, shape, begin, end)`` of the header's entry ``name``, checked (``ValueError`` says why)."""
    if not isinstance(value, dict) or set(value) != {"dtype", "shape", "data_offsets"}:
        raise ValueError(f"tensor {name[:60]!r} is not described by dtype, shape and data_offsets")
    dtype, shape, offsets = value["dtype"], value["shape"], value["data_offsets"]
    if dtype in TORCH_ONLY_DTYPES:
        raise TorchOnlyError(dtype)
    if dtype not in DTYPES:
        raise ValueError(f"tensor {name[:60]!r} has the unknown dtype {str(dtype)[:20]!r}")
    ints = lambda xs: isinstance(xs, list) and all(type(x) is int and x >= 0 for x in xs)  # noqa: E731
    if not ints(shape) or len(shape) > 8:
        raise ValueError(f"tensor {name[:60]!r} has the shape {str(shape)[:40]}")
    if not ints(offsets) or len(offsets) != 2 or not offsets[0] <= offsets[1] <= data_size:
        raise ValueError(f"tensor {name[:60]!r} lies outside the file ({str(offsets)[:40]})")
    if (offsets[1] - offsets[0]) != math.prod(shape) * np.dtype(DTYPES[dtype]).itemsize:
        raise ValueError(f"tensor {name[:60]!r}: {offsets[1] - offsets[0]:,} bytes for a {dtype} of shape {shape}")
    return DTYPES[dtype], tuple(shape), offsets[0], offsets[1]


def read_safetensors(path: str | os.PathLike[str]) -> tuple[dict[str, str], dict[str, np.ndarray]]:
    """``(metadata, tensors)`` of a safetensors file, numpy arrays (read-only views of its data), every size
    checked first; raises :class:`DcmikError` (one line) on a file that is not one or lies about itself,
    :class:`TorchOnlyError` on a dtype numpy lacks."""
    if not is_safetensors(path):
        raise DcmikError(f"{path} is not a safetensors file")
    check_memory(2 * Path(path).stat().st_size, f"model {path}")
    with open(path, "rb") as f:
        raw = f.read()
    (n,) = struct.unpack("<Q", raw[:8])
    bad = f"{path} is not a readable safetensors file"
    try:
        header = json.loads(raw[8 : 8 + n].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DcmikError(f"{bad}: its header is not JSON ({str(exc)[:80]})") from None
    if not isinstance(header, dict):
        raise DcmikError(f"{bad}: its header is not a JSON object")
    meta = header.pop("__metadata__", None) or {}
    if not isinstance(meta, dict) or not all(isinstance(v, str) for v in meta.values()):
        raise DcmikError(f"{bad}: its metadata is not a map of strings")
    data, spans, tensors = memoryview(raw)[8 + n :], [], {}
    try:
        for name, value in header.items():
            dtype, shape, begin, end = _entry(name, value, len(data))
            spans.append((begin, end, name))
            count = math.prod(shape)
            tensors[name] = np.frombuffer(data, dtype=dtype, count=count, offset=begin).reshape(shape)
    except ValueError as exc:
        raise DcmikError(f"{bad}: {exc}") from None
    at = 0
    for begin, end, name in sorted(spans):  # the data is the tensors' bytes, back to back, and nothing else
        if begin != at:
            raise DcmikError(f"{bad}: tensor {name[:60]!r} {'overlaps another' if begin < at else 'leaves a hole'}")
        at = end
    if at != len(data):
        raise DcmikError(f"{bad}: {len(data) - at:,} bytes after its last tensor")
    return meta, tensors


def gated_shapes(cell: str, B: int, C: int, w: int) -> dict[str, tuple[int, ...]]:
    """The state dict of a gated PoseModel (recurrent/gated.py's layers, model.py's buffers): name -> shape."""
    H = B * C
    G = 3 * B + H
    shapes: dict[str, tuple[int, ...]] = {}
    for layer, inputs in (("layer1", w + H), ("layer2", H)):
        shapes.update({f"{layer}.weight": (inputs, G), f"{layer}.bias": (G,), f"{layer}.peep": (3, C, B)})
        if GATED[cell]:
            shapes[f"{layer}.v"] = (3, 3, B)
    shapes.update({"out.weight": (9, H), "out.bias": (9,), "in_mean": (w,), "in_std": (w,)})
    shapes.update({"out_mean": (9,), "out_std": (9,)})
    return shapes


NET_ORDER = (  # the kernel's 13 arrays (fastkin.cpp's NetSpec; gated.py's params, then the normalisation)
    "layer1.weight", "layer1.bias", "layer1.peep", "layer1.v", "layer2.weight", "layer2.bias", "layer2.peep",
    "layer2.v", "out.weight", "out.bias", "in_mean", "in_std", "out_std",
)  # fmt: skip


@dataclass(eq=False)
class ExportedNet:
    """A gated model of an exported file, without torch: ``arm``, the ``cell`` and its sizes, ``net`` (the
    kernel's 13 float32 arrays, ``V`` empty for the LSTM), ``dims`` ``[B, C, w, 1]``, ``history``; the torch
    model it stands for is :func:`dcmik_cli.learning.loading.torch_model`'s (from ``path`` on ``device``)."""

    path: str
    arm: Arm
    cell: str
    blocks: int
    cells: int
    step_width: int
    net: tuple[np.ndarray, ...]
    weights: int  # the torch model's parameters (solve_bytes' estimate)
    history: list[dict[str, Any]]
    device: Any = "cpu"
    loaded: list[Any] = field(default_factory=list, repr=False)  # the torch model, once loaded (loading.py)

    @property
    def dims(self) -> np.ndarray:
        return np.array([self.blocks, self.cells, self.step_width, 1], dtype=np.int64)

    def jacobian_mode(self, dof: int) -> str:
        """:meth:`~dcmik_cli.learning.model.PoseModel.jacobian_mode` of the torch model on the CPU with its
        compiled steps: ``"forward"`` while ``dof + step_width`` is at most :data:`FORWARD_MODE_LIMIT`."""
        return "forward" if dof + self.step_width <= FORWARD_MODE_LIMIT else "reverse"


def _sizes(raw: Any) -> tuple[str, int, int, int] | None:
    """``(cell, B, C, w)`` of a gated model's ``model_config`` within dcmik's limits, else ``None``."""
    if not isinstance(raw, dict) or raw.get("cell") not in GATED:
        return None
    if raw.get("width", 0) != 0 or raw.get("depth", 0) != 0 or raw.get("angles", []) not in ([], ()):
        return None
    sizes = [raw.get(k) for k in ("blocks", "cells", "step_width")]
    bounds = (MAX_BLOCKS, MAX_CELLS, MAX_STEP_WIDTH)
    if not all(type(v) is int and 1 <= v <= most for v, most in zip(sizes, bounds, strict=True)):
        return None
    return raw["cell"], sizes[0], sizes[1], sizes[2]


def exported_net(path: str | os.PathLike[str], device: Any = "cpu") -> ExportedNet | None:
    """The :class:`ExportedNet` of an exported file, or ``None`` where the torch path must load it (another
    cell, a prior, anything its checks would refuse: it then says so). Raises :class:`DcmikError` on a file
    that is not a readable safetensors file."""
    try:
        meta, tensors = read_safetensors(path)
    except TorchOnlyError:
        return None
    try:
        d = json.loads(meta.get(METADATA_KEY, ""))
    except json.JSONDecodeError:
        return None
    if not isinstance(d, dict) or d.get("kind") != KIND or d.get("format") != FORMAT_VERSION:
        return None
    sizes = _sizes(d.get("model_config"))
    history, train_config = d.get("history", []), d.get("train_config", {})
    if sizes is None or not isinstance(d.get("arm"), dict) or "prior" in d or "resume" in d:
        return None
    if not isinstance(history, list) or not all(isinstance(h, dict) for h in history):
        return None
    if not isinstance(train_config, dict):
        return None
    cell, B, C, w = sizes
    state = {k[len(PREFIX) :]: v for k, v in tensors.items() if k.startswith(PREFIX)}
    shapes = gated_shapes(cell, B, C, w)
    if any(not (k.startswith(PREFIX) or k.startswith(SOLVE_PREFIX)) for k in tensors) or set(state) != set(shapes):
        return None
    if any(state[k].shape != s or state[k].dtype.kind != "f" for k, s in shapes.items()):
        return None
    if not all(bool(np.isfinite(v).all()) for v in state.values()):
        return None
    if not all(bool((state[k].astype(np.float64) > 0).all()) for k in ("in_std", "out_std")):
        return None
    check_arm_json(d["arm"], str(path))  # the torch path's words
    arm = Arm.from_json(d["arm"])
    if arm.step_width != w:
        return None
    # float32, as load_checkpoint casts the model (model.float()): numpy rounds as torch does; copies, so
    # that the kernel reads aligned arrays of its own (the file's offsets need not be)
    net = tuple(
        np.array(state[k], dtype=np.float32, order="C") if k in state else np.empty(0, np.float32) for k in NET_ORDER
    )
    weights = sum(int(v.size) for k, v in state.items() if k not in BUFFERS)
    return ExportedNet(str(path), arm, cell, B, C, w, net, weights, history, device)
