"""The ``solve.*`` tensors of an exported model (``dcmik export --out FILE.safetensors``): everything a C
program needs for the lm solve of one pose in metres (``dcmik_model_solve`` of ``kernels/dcmik.h``, the
plain library's ``dcmik_lm_solve_metres``), so that it solves as ``dcmik solve --method lm`` and
``IK.solve(method="lm")`` solve with their defaults, to the bit (tests/test_c_example.py).

The group holds the arm's serial chain, limits and whole-turn joints, the reference path's checks, the
model's 13 arrays in the kernel's order, its default start and the settings' arrays of that solve
(docs/design.md §2.2a lists them). It exists only where the compiled lm solve can run the model: a gated
(``dcm``, ``lstm``) :class:`~dcmik_cli.learning.model.PoseModel` of float32 or float64 on an arm with a
serial chain, with a forward-mode Jacobian; otherwise :func:`solve_group` says why, and the export writes
that reason in the header instead (``dcmik.c_solve``).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from dcmik_cli.application.percall import kernel_checks
from dcmik_cli.application.service import finish_config
from dcmik_cli.learning.exported import SOLVE_PREFIX
from dcmik_cli.solving.solvers import SolveConfig

FORMAT = 1  # of the group: a reader refuses another


def lm_config(arm: Any) -> SolveConfig:
    """The settings of ``dcmik solve --method lm`` with nothing else given (every flagged field's user
    default, as the command line's options take them; IK.solve's too), finished for ``arm`` as a solve of
    full poses finishes them (no lock, the 1 mm success tolerance)."""
    given = {
        f.name: f.metadata["user_default"]
        for f in dataclasses.fields(SolveConfig)
        if "user_default" in f.metadata and f.metadata.get("flag") is not None
    }
    config = SolveConfig(**{**given, "method": "lm"})
    return finish_config(config, arm, np.array([False]))


def unsolvable(arm: Any, model: Any, config: SolveConfig) -> str | None:
    """Why the compiled lm solve cannot run ``model`` on ``arm`` (``None``: it can)."""
    from dcmik_cli.kernels import fastkin
    from dcmik_cli.learning.model import PoseModel
    from dcmik_cli.learning.recurrent.gated import GatedCell
    from dcmik_cli.solving.solvers import fast_exact
    from dcmik_cli.solving.solvers.config import PAD_LIMIT

    if not isinstance(model, PoseModel):
        return f"the model is a {type(model).__name__}, not a plain PoseModel (a residual's prior is Python's)"
    if not isinstance(model.cell, GatedCell):
        return f"the model's cell is {model.config.cell!r}: the C solve runs the gated cells (dcm, lstm)"
    if fastkin.chain_array(arm) is None:
        return f"the arm {arm.name!r} has no serial chain (its kinematics are not a chain of joints)"
    if config.iterations + 1 > PAD_LIMIT:
        return f"{config.iterations} iterations are more than the kernel pads"
    if fast_exact.model_tensors(model, arm.dof, config) is None:
        return "the model's Jacobian is not forward mode of float32 or float64 weights on the CPU"
    return None


def solve_group(arm: Any, model: Any) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """``(tensors, meta)``: the ``solve.*`` arrays (C-contiguous, named with :data:`SOLVE_PREFIX`) and the
    header's ``dcmik.c_solve`` object (``{"c_solve": true, "format", "method", "settings"}``), or no tensors
    and ``{"c_solve": false, "reason": ...}``."""
    from dcmik_cli.geometry.kinematics import full_turn_joints
    from dcmik_cli.kernels import fastkin
    from dcmik_cli.solving.solvers import fast_exact
    from dcmik_cli.solving.starts import default_start

    config = lm_config(arm)
    why = unsolvable(arm, model, config)
    if why is not None:
        return {}, {"c_solve": False, "reason": why}
    net, dims = fast_exact.model_arrays(model, arm.dof, config)
    free, weights, gains, fparams, iparams = fast_exact._settings_arrays(arm, config)
    lo, hi = fast_exact._limits_array(arm)
    arrays: dict[str, Any] = {
        "chain": fastkin.chain_array(arm),
        "lower": lo,
        "upper": hi,
        "full_turn": np.asarray(full_turn_joints(arm), dtype=np.uint8),
        "checks": np.asarray(kernel_checks(arm), dtype=np.float64),
        "dims": dims,
        "start": np.asarray(default_start(arm), dtype=np.float64),
        "free": free.astype(np.uint8),
        "weights": weights,
        "gains": gains,
        "fparams": fparams,
        "iparams": iparams,
    }
    for i, a in enumerate(net):
        if a.size:  # the LSTM's gate links (V1, V2) are empty: left out
            arrays[f"net.{i}"] = a
    tensors = {SOLVE_PREFIX + k: np.ascontiguousarray(v) for k, v in arrays.items()}
    return tensors, {"c_solve": True, "format": FORMAT, "method": "lm", "settings": config.to_json()}
