"""Which engine runs a solve: the one place where it is decided, asked by every front door.

The engines, fastest first; each gives the answers of the one below it bit for bit where it runs (but the
kernels' lm and gradient, which follow the loop to rounding: tests/test_fast_lm.py, tests/test_plain_gradient.py):

- ``plain``: the exact and lm solves in fastkin's plain C library, without torch
  (:mod:`~dcmik_cli.solving.solvers.plain`): method ``exact`` on a serial chain, CPU, no plant and no trace,
  every setting one the kernel reads; ``lm`` likewise with an exported model read without torch
  (:class:`~dcmik_cli.learning.exported_net.ExportedNet`) where ``compiled`` would take its torch model
  (:func:`~dcmik_cli.solving.solvers.fast_exact.plain_net`; no start pool); ``gradient`` with feedback and one
  inner step with such a model too (``dcmik_gradient_solve_nine``);
- ``compiled``: the exact and lm loops in one call of fastkin's torch extension
  (:func:`~dcmik_cli.solving.solvers.fast_exact.exact_solve`, and the API's per-call
  :class:`~dcmik_cli.solving.solvers.fast_exact.MetresSolve`): the same, lm with a gated model for few targets;
  and ``gradient`` with a gated torch model where ``plain`` would take the exported one (feedback, one inner
  step, at most ``LM_MAX_TARGETS`` targets): the extension's build of the same ``dcmik_gradient_solve_nine``
  (through :mod:`ctypes`, the model's 13 arrays as numpy), so that a ``.pt`` and its ``.safetensors`` give
  the same answers to the bit. It is named ``compiled`` because it is the torch engines' compiled one (the
  extension's library, a torch model); its answers are the loop's to rounding only (two float32 gradient
  computations, Jacobi against LAPACK: docs/design.md §6.2), as lm's kernel's are;
- ``loop``: the reference loop (:mod:`~dcmik_cli.solving.solvers.loop`): every method, plants, traces, CUDA,
  and lm's start pool where the targets' random streams are keyed by their own pose.

Targets keyed by their own pose (``keyed``: a plant's solve, the model-first search; ``target_keys``) take the
kernels as the others do, their keys passed along (``DcmikSolveArgs.keys``;
:func:`~dcmik_cli.solving.solvers.loop.keyed_kernel`), but for lm's start pool (the loop's alone then).

:func:`choose` names the engine; ``plain=False`` asks which of the torch engines runs (the loop's own
question, where the plain library was already passed over or is not wanted).
"""

from __future__ import annotations

from typing import Any

from dcmik_cli.solving.solvers import fast_exact

ENGINES = ("plain", "compiled", "loop")


def choose(
    arm: Any,
    config: Any,
    device: Any = "cpu",
    pose_source: Any = None,
    model: Any = None,
    targets: int = 1,
    *,
    keyed: bool = False,
    plain: bool = True,
) -> str:
    """The engine (one of :data:`ENGINES`) that solves ``targets`` targets of ``arm`` with ``config``;
    ``keyed``: the targets' streams are keyed by their poses (the kernels' keyed calls take no start pool)."""
    if keyed and config.method == "lm" and config.start_pool:
        return "loop"
    if plain and fast_exact.plain_eligible(arm, config, device, pose_source, model, targets):
        return "plain"
    if fast_exact.eligible(arm, config, device, pose_source, model, targets):
        return "compiled"
    return "loop"
