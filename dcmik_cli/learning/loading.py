"""A ``--model`` file opened without torch where it can be (start-up): an exported gated model as an
:class:`~dcmik_cli.learning.exported_net.ExportedNet` (numpy; the plain engine solves lm with it), anything else
as :func:`~dcmik_cli.learning.checkpoint.load_checkpoint` loads it. :func:`torch_model` is where a solve that
needs the torch model (another engine, a plant, a tool frame, the API's ``IK.model``) gets it: loaded from the
same file once, the same model as the ``.pt``'s, bit for bit."""

from __future__ import annotations

import os
from typing import Any

from dcmik_cli.geometry.arms import Arm
from dcmik_cli.learning.exported_net import ExportedNet, exported_net, is_safetensors


def load_model(path: str | os.PathLike[str], device: Any = "cpu") -> tuple[Arm, Any, list[dict[str, Any]]]:
    """``(arm, model, history)`` of a ``--model`` file: an :class:`ExportedNet` where
    :func:`~dcmik_cli.learning.exported_net.exported_net` gives one (no torch), else ``load_checkpoint``'s torch
    model."""
    if is_safetensors(path):
        net = exported_net(path, device)
        if net is not None:
            return net.arm, net, list(net.history)
    from dcmik_cli.learning.checkpoint import load_checkpoint

    checkpoint = load_checkpoint(path, device=device)
    return checkpoint.arm, checkpoint.model, list(checkpoint.history)


def torch_model(model: Any) -> Any:
    """``model`` as the torch path takes it: an :class:`ExportedNet`'s torch model (``load_checkpoint`` of its
    file on its device, loaded once), anything else itself."""
    if not isinstance(model, ExportedNet):
        return model
    if not model.loaded:
        from dcmik_cli.learning.checkpoint import load_checkpoint

        model.loaded.append(load_checkpoint(model.path, device=model.device).model)
    return model.loaded[0]
