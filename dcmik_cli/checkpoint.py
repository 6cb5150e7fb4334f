"""Model checkpoints (DESIGN §2.2): one file that ``solve`` and ``eval`` need nothing beside.

The file is a ``torch.save`` of plain data only — tensors, numbers, strings, lists and dicts::

    {"format": 1, "kind": "dcmik-model", "model_config": {...}, "state_dict": {...},
     "normalisation": {"in_mean": [...], "in_std": [...], "out_mean": [...], "out_std": [...]},
     "arm": ARM, "train_config": {...}, "history": [{epoch, train_loss, val_mse, lr, ...}, ...],
     "parameters": int, ...extra}

The normalisation also lives in the ``state_dict`` buffers (what is loaded); the top-level copy is
for people and other tools. It is read with ``torch.load(weights_only=True)``, so a checkpoint never
executes code when read; anything else (a pickle with code, a foreign file) is refused with a
:class:`DcmikError`. Training adds an ``extra["resume"]`` entry (optimizer state and epoch).
"""

from __future__ import annotations

import os
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from dcmik_cli.arms import Arm
from dcmik_cli.errors import DcmikError
from dcmik_cli.io import atomic_path
from dcmik_cli.model import ModelConfig, PoseModel

FORMAT_VERSION = 1
KIND = "dcmik-model"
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

    model: PoseModel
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


def read_checkpoint_dict(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The raw checkpoint object, loaded with ``weights_only=True`` and checked for its kind."""
    p = Path(path)
    if not p.is_file():
        raise DcmikError(f"checkpoint not found: {path}")
    try:
        d = torch.load(p, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise DcmikError(f"refusing to load {path}: it is not a plain-data dcmik checkpoint ({first[:160]})") from None
    except Exception as exc:  # torch raises RuntimeError, EOFError, zipfile errors... on corrupt files
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise DcmikError(f"{path} is not a readable dcmik checkpoint: {first[:160]}") from None
    if not isinstance(d, dict) or d.get("kind") != KIND:
        raise DcmikError(f"{path} is not a dcmik model checkpoint")
    if d.get("format") != FORMAT_VERSION:
        raise DcmikError(f"{path} has unsupported checkpoint format {d.get('format')!r}")
    for key in ("model_config", "state_dict", "arm"):
        if not isinstance(d.get(key), dict):
            raise DcmikError(f"{path} is a malformed dcmik checkpoint (no {key!r})")
    return d


def model_from_dict(d: dict[str, Any], path: str | os.PathLike[str], device: Any = "cpu") -> PoseModel:
    config = ModelConfig.from_json(d["model_config"])
    model = PoseModel(config)
    state = d["state_dict"]
    if not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise DcmikError(f"{path} is a malformed dcmik checkpoint (non-tensor weights)")
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0]
        raise DcmikError(f"{path}: weights do not match the model configuration ({first[:160]})") from None
    if not all(bool(torch.isfinite(v).all()) for v in state.values()):
        raise DcmikError(f"{path} holds NaN or infinite weights")
    return model.float().to(device).eval()


def load_checkpoint(path: str | os.PathLike[str], device: Any = "cpu") -> Checkpoint:
    """Load a checkpoint onto ``device``; raises :class:`DcmikError` on a missing, corrupt, foreign or
    untrusted (code-carrying) file."""
    d = read_checkpoint_dict(path)
    model = model_from_dict(d, path, device)
    # Inference: the solvers differentiate w.r.t. q only, so the weights need no gradients (this also
    # lets the fused backward skip them). ``model.requires_grad_(True)`` to fine-tune.
    model.requires_grad_(False)
    arm = Arm.from_json(d["arm"])
    if arm.step_width != model.config.step_width:
        raise DcmikError(f"{path}: the arm's step width does not match the model's")
    history = d.get("history", [])
    train_config = d.get("train_config", {})
    if not isinstance(history, list) or not isinstance(train_config, dict):
        raise DcmikError(f"{path} is a malformed dcmik checkpoint (history / train_config)")
    extra = {k: v for k, v in d.items() if k not in _RESERVED}
    return Checkpoint(
        model=model, arm=arm, config=model.config, train_config=train_config, history=history, extra=extra
    )
