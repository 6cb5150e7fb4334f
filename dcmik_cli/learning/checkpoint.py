"""Model checkpoints (docs/design.md §2.2): one file that ``solve`` and ``eval`` need nothing beside.

The file is a ``torch.save`` of plain data only — tensors, numbers, strings, lists and dicts::

    {"format": 1, "kind": "dcmik-model", "model_config": {...}, "state_dict": {...},
     "normalisation": {"in_mean": [...], "in_std": [...], "out_mean": [...], "out_std": [...]},
     "arm": ARM, "train_config": {...}, "history": [{epoch, train_loss, val_mse, lr, ...}, ...],
     "parameters": int, ...extra}

The normalisation also lives in the ``state_dict`` buffers (what is loaded); the top-level copy is
for people and other tools. It is read with ``torch.load(weights_only=True)``, so a checkpoint never
executes code when read; anything else (a pickle with code, a foreign file) is refused with a
:class:`DcmikError`. Training adds an ``extra["resume"]`` entry (optimizer state and epoch).

Nothing read from a file is trusted before it is checked: a file that is not a zip
archive is "not a checkpoint" before torch sees it; torch's warnings and its advice to reload with
``weights_only=False`` never reach the user; the sizes in ``model_config`` and ``arm`` are bounded
(:mod:`dcmik_cli.limits`) and the model's memory estimated before it is built; the arm's limits must be
finite and ordered; ``in_std``/``out_std`` must be positive and finite and every weight finite; the
``resume`` entry's fields are type-checked on read and :func:`check_optimizer_state` compares the
optimizer state with the optimizer it is loaded into (structure, tensor shapes and dtypes) before
``load_state_dict``, since a state tensor of the wrong shape crashes the fused optimizer step.
"""

from __future__ import annotations

import math
import os
import pickle
import re
import warnings
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from dcmik_cli.errors import DcmikError, FieldError
from dcmik_cli.errors import ref as field_ref
from dcmik_cli.geometry.arms import Arm, check_arm_json
from dcmik_cli.io import atomic_path
from dcmik_cli.learning.exported import is_safetensors, read_exported_dict
from dcmik_cli.learning.exported_net import FORMAT_VERSION, KIND
from dcmik_cli.learning.model import ModelConfig, PoseModel, parameter_count
from dcmik_cli.limits import (
    MAX_BLOCKS,
    MAX_CELLS,
    MAX_DEPTH,
    MAX_DOF,
    MAX_STEP_WIDTH,
    MAX_WIDTH,
    check_memory,
    check_size,
)

_RESERVED = (
    "format",
    "kind",
    "model_config",
    "state_dict",
    "normalisation",
    "arm",
    "train_config",
    "history",
)


@dataclass(frozen=True)
class Checkpoint:
    """A loaded checkpoint: the model (eval mode, float32, frozen weights, on the requested device) and
    its context."""

    model: PoseModel  # or a ResidualModel (its ``net`` a PoseModel) where the file embeds a prior
    arm: Arm
    config: ModelConfig
    train_config: dict[str, Any]
    history: list[dict[str, Any]]
    extra: dict[str, Any] = field(default_factory=dict, repr=False)  # e.g. "resume" (training state)


def _plain(value: Any) -> Any:
    """Tensors to CPU; numpy scalars and tuples to plain Python, so that weights_only loads it."""
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().clone()
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, "item") and callable(value.item):  # numpy scalars
        return value.item()
    return value


def checkpoint_dict(
    model: PoseModel,
    arm: Arm,
    train_config: dict[str, Any],
    history: list[dict[str, Any]],
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The plain-data object that :func:`save_checkpoint` writes."""
    if arm.step_width != model.config.step_width:
        raise DcmikError(f"arm step width {arm.step_width} does not match model step width {model.config.step_width}")
    state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    d: dict[str, Any] = {
        "format": FORMAT_VERSION,
        "kind": KIND,
        "model_config": model.config.to_json(),
        "state_dict": state,
        "normalisation": {k: state[k].double().tolist() for k in ("in_mean", "in_std", "out_mean", "out_std")},
        "arm": arm.to_json(),
        "train_config": _plain(dict(train_config)),
        "history": _plain(list(history)),
        "parameters": model.parameter_count(),
    }
    for key, value in (extra or {}).items():
        if key in _RESERVED:
            raise ValueError(f"extra key {key!r} is reserved")
        # Tuples stay tuples here: optimizer state dicts hold them and weights_only loads them.
        d[key] = value
    return d


def save_checkpoint(
    path: str | os.PathLike[str],
    model: PoseModel,
    arm: Arm,
    train_config: dict[str, Any],
    history: list[dict[str, Any]],
    extra: dict[str, Any] | None = None,
) -> None:
    """Write a checkpoint atomically (temporary file beside ``path``, then rename)."""
    d = checkpoint_dict(model, arm, train_config, history, extra)
    with atomic_path(path) as tmp:
        torch.save(d, tmp)


def _refusal_reason(exc: BaseException) -> str:
    """What the weights-only unpickler objected to, without torch's advice to load unsafely."""
    lines = [" ".join(line.split()) for line in str(exc).splitlines()]
    for line in lines:
        if re.search(r"GLOBAL|[Uu]nsupported", line) and "weights_only" not in line:
            return line[:160]
    return "it holds objects other than tensors and plain data"


def _check_resume_fields(state: Any, path: str | os.PathLike[str]) -> None:
    """The plain fields of a ``resume`` entry: ``epoch`` and ``rows`` non-negative integers, the
    optimizer state a dict of ``state`` (dict) and ``param_groups`` (list of dicts)."""
    if not isinstance(state, dict):
        raise DcmikError(f"{path}: malformed training state ('resume' is not a dict)")
    for key in ("epoch", "rows"):
        if key in state:
            value = state[key]
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise DcmikError(f"{path}: malformed training state ({key} {value!r} is not a non-negative integer)")
    opt = state.get("optimizer")
    if opt is not None and (
        not isinstance(opt, dict)
        or not isinstance(opt.get("state"), dict)
        or not isinstance(opt.get("param_groups"), list)
        or not all(isinstance(g, dict) for g in opt["param_groups"])
    ):
        raise DcmikError(f"{path}: malformed optimizer state in the training state")


def _read_pt(p: Path) -> Any:
    # torch.save writes a zip archive; anything else (a Parquet file, an old-style pickle) is refused
    # here, before torch prints warnings about it or advises loading it unsafely.
    if not zipfile.is_zipfile(p):
        raise DcmikError(f"refusing to load {p}: it is not a checkpoint (not a torch.save zip archive)")
    check_memory(2 * p.stat().st_size, f"checkpoint {p}")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return torch.load(p, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise DcmikError(
            f"refusing to load {p}: it is not a plain-data dcmik checkpoint ({_refusal_reason(exc)})"
        ) from None
    except Exception as exc:  # torch raises RuntimeError, EOFError, zipfile errors... on corrupt files
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise DcmikError(f"{p} is not a readable dcmik checkpoint: {first[:160]}") from None


def read_checkpoint_dict(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The raw checkpoint object of a ``.pt`` (loaded with ``weights_only=True``) or of an exported
    ``.safetensors`` (:mod:`dcmik_cli.learning.exported`), checked for its kind, sizes and limits (nothing
    is built from it yet)."""
    p = Path(path)
    if not p.is_file():
        raise DcmikError(f"checkpoint not found: {path}")
    # an exported model (dcmik export) has no pickle at all; a .pt is loaded with weights_only
    d = read_exported_dict(p) if is_safetensors(p) else _read_pt(p)
    if not isinstance(d, dict) or d.get("kind") != KIND:
        raise DcmikError(f"{path} is not a dcmik model checkpoint")
    if d.get("format") != FORMAT_VERSION:
        raise DcmikError(f"{path} has unsupported checkpoint format {d.get('format')!r}")
    for key in ("model_config", "state_dict", "arm"):
        if not isinstance(d.get(key), dict):
            raise DcmikError(f"{path} is a malformed dcmik checkpoint (no {key!r})")
    check_arm_json(d["arm"], str(path))
    if "resume" in d:
        _check_resume_fields(d["resume"], path)
    return d


def _model_config(d: dict[str, Any], path: str | os.PathLike[str]) -> ModelConfig:
    """The checked ``model_config``: sizes bounded, and the model's memory estimated, before any
    tensor is allocated."""
    raw = d["model_config"]
    check_size(f"{path}: model_config 'blocks'", raw.get("blocks"), MAX_BLOCKS)
    check_size(f"{path}: model_config 'cells'", raw.get("cells"), MAX_CELLS)
    check_size(f"{path}: model_config 'step_width'", raw.get("step_width"), MAX_STEP_WIDTH)
    check_size(f"{path}: model_config 'width'", raw.get("width", 0), MAX_WIDTH, minimum=0)
    check_size(f"{path}: model_config 'depth'", raw.get("depth", 0), MAX_DEPTH, minimum=0)
    angles = raw.get("angles", ())
    if not isinstance(angles, (list, tuple)) or len(angles) > MAX_DOF or not all(isinstance(a, bool) for a in angles):
        raise DcmikError(f"{path}: model_config 'angles' is not a list of at most {MAX_DOF:,} booleans")
    try:
        config = ModelConfig.from_json(raw)
    except FieldError as exc:  # a stored field, not a flag of the command that reads the file
        raise DcmikError(
            f"{path}: model_config {exc.with_name(repr(exc.field))} (another dcmik's file, or edited)"
        ) from None
    # float32 weights, plus the state dict being loaded and a float() copy
    check_memory(4 * 3 * parameter_count(config), f"the model in {path} ({config.describe()})")
    return config


def _check_normalisation(state: dict[str, Any], path: str | os.PathLike[str]) -> None:
    for name in ("in_std", "out_std"):
        value = state.get(name)
        if isinstance(value, torch.Tensor) and value.numel() and not bool((value.double() > 0).all()):
            raise DcmikError(f"{path}: {name} has zero, negative or NaN entries; the model would divide by them")
    if not all(bool(torch.isfinite(v).all()) for v in state.values()):
        raise DcmikError(f"{path} holds NaN or infinite weights")


def model_from_dict(d: dict[str, Any], path: str | os.PathLike[str], device: Any = "cpu") -> PoseModel:
    """The model of a raw checkpoint dict (from :func:`read_checkpoint_dict`), checked and on ``device``."""
    config = _model_config(d, path)
    state = d["state_dict"]
    if not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise DcmikError(f"{path} is a malformed dcmik checkpoint (non-tensor weights)")
    _check_normalisation(state, path)
    model = PoseModel(config)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0]
        raise DcmikError(f"{path}: weights do not match the model configuration ({first[:160]})") from None
    return model.float().to(device).eval()


def _reference_state(optimizer: torch.optim.Optimizer) -> dict[str, Any]:
    """The state dict that ``optimizer`` has after one step: a copy on zero tensors of the same
    shapes, stepped once with zero gradients (the real parameters are not touched)."""
    groups = []
    for group in optimizer.param_groups:
        params = [torch.zeros_like(p, requires_grad=True) for p in group["params"]]
        for p in params:
            p.grad = torch.zeros_like(p)
        groups.append({**{k: v for k, v in group.items() if k != "params"}, "params": params})
    ref = type(optimizer)(groups, **optimizer.defaults)
    ref.step()
    return ref.state_dict()


def _same_kind(saved: Any, expected: Any) -> bool:
    if isinstance(expected, bool) or expected is None:
        return saved is expected or saved == expected
    if isinstance(expected, (int, float)):
        return isinstance(saved, (int, float)) and not isinstance(saved, bool) and math.isfinite(saved)
    if isinstance(expected, (tuple, list)):
        return (
            isinstance(saved, (tuple, list))
            and len(saved) == len(expected)
            and all(_same_kind(a, b) for a, b in zip(saved, expected, strict=True))
        )
    if isinstance(expected, torch.Tensor):
        return (
            isinstance(saved, torch.Tensor)
            and saved.shape == expected.shape
            and saved.dtype == expected.dtype
            and bool(torch.isfinite(saved).all())
        )
    return type(saved) is type(expected)


def _describe(value: Any) -> str:
    if isinstance(value, torch.Tensor):
        return f"a {str(value.dtype).removeprefix('torch.')} tensor of shape {tuple(value.shape)}"
    return type(value).__name__


def check_optimizer_state(saved: Any, optimizer: torch.optim.Optimizer, path: str | os.PathLike[str]) -> None:
    """Refuse an optimizer state (``resume["optimizer"]``) that does not fit ``optimizer``: other
    parameter groups or indices, other hyperparameter names or types, state entries with other keys
    or tensors of another shape or dtype, or non-finite values. Call before ``load_state_dict``."""
    bad = f"{field_ref('resume')}: {path} has an unusable optimizer state"
    if not isinstance(saved, dict) or not isinstance(saved.get("state"), dict):
        raise DcmikError(f"{bad} (not a dict with 'state' and 'param_groups')")
    groups = saved.get("param_groups")
    ref = _reference_state(optimizer)
    if not isinstance(groups, list) or len(groups) != len(ref["param_groups"]):
        raise DcmikError(f"{bad} (wrong number of parameter groups)")
    for group, ref_group in zip(groups, ref["param_groups"], strict=True):
        if not isinstance(group, dict) or set(group) != set(ref_group):
            raise DcmikError(f"{bad} (its parameter group has other settings than a {type(optimizer).__name__})")
        if group["params"] != ref_group["params"]:
            raise DcmikError(f"{bad} (its parameter group lists other parameters)")
        for key, value in group.items():
            if key != "params" and not _same_kind(value, ref_group[key]):
                raise DcmikError(f"{bad} (setting {key!r} is {value!r})")
    state, ref_state = saved["state"], ref["state"]
    if set(state) - set(ref_state):
        raise DcmikError(f"{bad} (state for unknown parameters)")
    for index, entry in state.items():
        expected = ref_state[index]
        if not isinstance(entry, dict) or set(entry) != set(expected):
            raise DcmikError(
                f"{bad} (parameter {index}: state keys {sorted(entry) if isinstance(entry, dict) else entry!r})"
            )
        for key, value in entry.items():
            if not _same_kind(value, expected[key]):
                raise DcmikError(
                    f"{bad} (parameter {index}: {key!r} is {_describe(value)}, expected {_describe(expected[key])})"
                )


def load_checkpoint(path: str | os.PathLike[str], device: Any = "cpu") -> Checkpoint:
    """Load a checkpoint onto ``device``; raises :class:`DcmikError` on a missing, corrupt, foreign or
    untrusted (code-carrying) file."""
    d = read_checkpoint_dict(path)
    model = model_from_dict(d, path, device)
    # Inference: the solvers differentiate w.r.t. q only, so the weights need no gradients (this also
    # lets the fused backward skip them). ``model.requires_grad_(True)`` to fine-tune.
    model.requires_grad_(False)
    arm = Arm.from_json(d["arm"])  # sizes and limits checked by read_checkpoint_dict
    if arm.step_width != model.config.step_width:
        raise DcmikError(f"{path}: the arm's step width does not match the model's")
    history = d.get("history", [])
    train_config = d.get("train_config", {})
    if (
        not isinstance(history, list)
        or not all(isinstance(h, dict) for h in history)
        or not isinstance(train_config, dict)
    ):
        raise DcmikError(f"{path} is a malformed dcmik checkpoint (history / train_config)")
    extra = {k: v for k, v in d.items() if k not in _RESERVED}
    if "prior" in extra:  # a learned residual over a kinematic prior: the model is their sum
        from dcmik_cli.learning.residual import ResidualModel, prior_from_json

        model = ResidualModel(model, prior_from_json(extra["prior"], arm, str(path))).eval()  # type: ignore[assignment]
    return Checkpoint(
        model=model, arm=arm, config=model.config, train_config=train_config, history=history, extra=extra
    )
