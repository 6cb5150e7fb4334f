"""The exact and lm solves in one compiled call (``fastkin.cpp``'s ``exact_solve``, ``lm_solve``): what
:func:`loop.solve` does with ``--method exact`` or ``lm``, for every target and all its starts,
without a Python loop.

They run where the loop would only dispatch small torch operators around the arm's own kinematics:
on the arm's kinematics (no plant), on the CPU, without traces, with compiled kinematics
(:mod:`dcmik_cli.kernels.fastkin`). ``lm`` besides needs a gated model (``dcm``, ``lstm``) whose Jacobian the
loop takes in forward mode, with feedback and one model step per measurement (``inner_steps = 1``),
any ``jacobian_every`` and ``start_pool`` (the loop ranks the pool; the API's per-call path takes
no pool): the kernel runs that model's equations itself, row by row. Everything else, and
``DCMIK_FASTKIN=0``, takes the loop, which is the reference: tests/test_fastkin.py and
tests/test_fast_lm.py hold the two to the same answers.

:func:`plain_kernel` is the exact solve of :func:`exact_solve` on numpy arrays through the plain library
(:func:`dcmik_cli.kernels.fastkin.plain_library`), where :func:`plain_eligible` (wherever :func:`eligible` sends an
exact solve to the kernel): :mod:`dcmik_cli.solving.solvers.plain` runs it, after the loop's checks, so that such a
solve imports no torch; it declines (``None``) where the loop would pad its curves differently. With an exported
model it runs lm and, with feedback and one inner step, gradient (``dcmik_gradient_solve_nine``: the loop's
answers to rounding, docs/design.md §6.2); :func:`exact_solve` runs the same function (the extension's build,
:func:`nine_call`) with a gated torch model's arrays, so that the two models' gradient solves are one arithmetic.
"""

from __future__ import annotations

import ctypes
import dataclasses
import functools
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from dcmik_cli.geometry.kinematics import full_turn_joints, nearest_equivalent, nearest_equivalent_array
from dcmik_cli.kernels import fastkin
from dcmik_cli.lazytorch import torch
from dcmik_cli.solving.solvers import exact_start
from dcmik_cli.solving.solvers.config import PAD_LIMIT, RESTART_STREAM, STALL_GAIN, STALL_REL, SolveConfig, SolveResult
from dcmik_cli.solving.solvers.layout import Layout

if TYPE_CHECKING:
    from collections.abc import Callable

    from torch import Tensor

# lm: the kernel evaluates the model one row at a time, the loop all rows in one batched pass per
# iteration; the loop's fixed cost per iteration is paid back past about this many targets (bench
# settings, Panda, 1 thread: 64 targets 0.73 s kernel vs 0.99 s loop, 300 targets 3.7 s vs 2.4 s)
LM_MAX_TARGETS = 128
# ... unless its Jacobians are few: taken afresh at most every this many accepted steps (Broyden between),
# the loop's fixed cost per iteration outweighs the kernel's row-at-a-time Jacobians at any size (bench
# settings with a start pool of 4,096, Panda, 1,000 validation targets, 1 thread, CPU s: K = 6 kernel
# 1.15 vs loop 1.45; K = 3 1.64 vs 1.51; K = 2 2.35 vs 1.85)
LM_KERNEL_EVERY = 5


# The SolveConfig fields the kernels were written for: each is read by them, checked in `eligible`, or
# read by neither loop for exact and lm. A field added since that exact or lm reads (its setting names
# the method, or no method) is unknown here, and their solves take the loop, which reads every field:
# a new setting stays one field (docs/design.md §9.3), never ignored; teaching the kernels one adds it.
KERNEL_FIELDS = frozenset({
    "method", "iterations", "eta", "momentum", "feedback", "gamma_pos", "gamma_rot", "damping", "step_cap", "lock",
    "restarts", "pos_tol", "rot_tol", "seed", "trace", "trace_q", "rot_weight", "metric_every", "patience",
    "position_only", "jacobian_every", "lazy_restarts", "inner_steps", "stall_iterations", "start_pool",
    "plant_policy", "max_moves",  # read by the policy around the loop (model_first.py), never with a plant inside
    "exact_start",  # read by the front doors (loop.solve, plain.solve_plain, percall): two kernel solves, never one
})  # fmt: skip


@functools.lru_cache(maxsize=64)
def unknown_fields(config_type: type, method: str) -> tuple[str, ...]:
    """The fields of ``config_type`` that ``method`` reads and the kernels do not know."""
    return tuple(
        f.name
        for f in dataclasses.fields(config_type)
        if f.name not in KERNEL_FIELDS and (not f.metadata.get("methods") or method in f.metadata["methods"])
    )


def device_type(device: Any) -> str:
    """``"cpu"`` or ``"cuda"`` of a ``torch.device`` or its name, without importing torch."""
    return str(getattr(device, "type", device)).split(":")[0]


def few_targets(config: SolveConfig, targets: int) -> bool:
    """Whether a learned solve of ``targets`` targets pays in the kernel (``LM_MAX_TARGETS``; lm at any count
    with Jacobians every ``LM_KERNEL_EVERY`` or more steps), for the torch model's and the exported model's alike."""
    return targets <= LM_MAX_TARGETS or (config.method == "lm" and config.jacobian_every >= LM_KERNEL_EVERY)


def eligible(arm: Any, config: SolveConfig, device: Any, pose_source: Any, model: Any = None, targets: int = 1) -> bool:
    """Whether :func:`exact_solve` can run this solve (of ``targets`` targets): exact; lm with a gated model;
    gradient with one, feedback and one inner step, at most ``LM_MAX_TARGETS`` targets (a Jacobian every
    iteration, as lm's with ``jacobian_every`` 1) and curves the kernel pads as the loop does
    (``dcmik_gradient_solve_nine``, the exported model's function: the two models' solves alike)."""
    if not _kernel_settings(config, device, pose_source, ("exact", "lm", "gradient")):
        return False
    learned = config.method != "exact"
    if learned and (not few_targets(config, targets) or model_tensors(model, arm.dof, config) is None):
        return False
    if (
        config.method == "gradient" and config.iterations + 1 > PAD_LIMIT
    ):  # the plain call's curves: the loop pads longer ones
        return False
    return fastkin.ops() is not None and fastkin.chain_tensor(arm) is not None


def _kernel_settings(
    config: SolveConfig, device: Any, pose_source: Any, methods: tuple[str, ...] = ("exact", "lm")
) -> bool:
    """What :func:`eligible` and :func:`plain_eligible` ask of the settings alike (``methods``: those the
    kernel runs; the plain library's add ``gradient``)."""
    if config.method not in methods or pose_source is not None or config.trace:
        return False
    return device_type(device) == "cpu" and not unknown_fields(type(config), config.method)


def plain_eligible(
    arm: Any, config: SolveConfig, device: Any, pose_source: Any, model: Any = None, targets: int = 1
) -> bool:
    """Whether :func:`plain_kernel` runs this solve: a solve that :func:`eligible` would send to the kernel,
    with the plain library in place of the extension (the same source and flags): exact, or lm with an
    exported model (:func:`plain_net`), or gradient with one (the plain library's alone: the loop runs a torch
    model's)."""
    if not _kernel_settings(config, device, pose_source, ("exact", "lm", "gradient")):
        return False
    if config.method in ("lm", "gradient") and plain_net(model, arm.dof, config, targets) is None:
        return False
    return fastkin.plain_library() is not None and fastkin.chain_array(arm) is not None


def plain_net(model: Any, dof: int, config: SolveConfig, targets: int = 1) -> Any:
    """The exported model (:class:`~dcmik_cli.learning.exported_net.ExportedNet`) whose lm solve of ``targets``
    targets :func:`plain_kernel` runs, or ``None``: where :func:`eligible` sends the torch model's to the
    kernel (:func:`model_tensors`' rules, the same count of targets), without a start pool (the loop ranks
    it with the torch model), and with a plain library that has the lm solve. The gradient solve likewise
    (a Jacobian per iteration, as lm's with ``jacobian_every`` 1: the same count of targets), with feedback and
    one inner step (``dcmik_gradient_solve_nine``)."""
    from dcmik_cli.learning.exported_net import ExportedNet

    if not isinstance(model, ExportedNet) or not (config.feedback and config.inner_steps == 1):
        return None
    if not few_targets(config, targets) or config.start_pool:
        return None
    if dof % model.step_width or model.jacobian_mode(dof) != "forward":
        return None
    gradient = config.method == "gradient"
    if gradient and config.iterations + 1 > PAD_LIMIT:  # as eligible: the torch model's solve takes the loop
        return None
    lib = fastkin.plain_library()
    name = "dcmik_gradient_solve_nine" if gradient else "dcmik_lm_solve_nine"
    return model if lib is not None and hasattr(lib, name) else None


def model_tensors(model: Any, dof: int, config: SolveConfig) -> list[Tensor] | None:
    """The kernel's description of an lm solve's model: ``[W1, b1, P1, V1, W2, b2, P2, V2, Wo, bo,
    in_mean, in_std, out_std]`` (``V`` empty for the LSTM), or ``None`` where the loop must run it."""
    if not (config.feedback and config.inner_steps == 1):
        return None
    if not _gated(model) or dof % model.config.step_width or model.jacobian_mode(dof) != "forward":
        return None
    return _net_tensors(model)


def model_arrays(model: Any, dof: int, config: SolveConfig) -> tuple[list[np.ndarray], np.ndarray]:
    """A gated torch model for the C functions: its 13 arrays (:func:`model_tensors`, C-contiguous numpy) and
    ``[B, C, w, float32]``, as an exported model's ``net`` and ``dims``."""
    net = model_tensors(model, dof, config)
    assert net is not None
    c = model.config
    dims = np.array([c.blocks, c.cells, c.step_width, net[0].dtype == torch.float32], dtype=np.int64)
    return [np.ascontiguousarray(t.numpy()) for t in net], dims


def _gated(model: Any) -> bool:
    from dcmik_cli.learning.model import PoseModel
    from dcmik_cli.learning.recurrent.gated import GatedCell

    return isinstance(model, PoseModel) and isinstance(model.cell, GatedCell)


def pool_forward(model: Any, dof: int) -> Callable[[Tensor], Tensor] | None:
    """``model``'s forward pass ``q (M, dof) -> (M, 9)`` float64 through fastcell's kernel (``gated_forward_rows``:
    PoseModel.forward within float32 rounding, in cached blocks of rows, the activations a rational fit),
    for lm's start pool; ``None`` where the model's own pass must run it (no kernel, not a gated CPU model)."""
    from dcmik_cli.kernels import fastcell

    if not _gated(model) or dof % model.config.step_width or fastcell.ops() is None:
        return None
    net = _net_tensors(model)
    if net is None or model.out_mean.device.type != "cpu":
        return None
    out_mean = model.out_mean.detach()
    return lambda q: fastcell.ops().gated_forward_rows(q, net, out_mean)


def _net_tensors(model: Any) -> list[Tensor] | None:
    params = [*model.cell.params(model), model.in_mean, model.in_std, model.out_std]
    dtype = params[0].dtype  # type: ignore[union-attr]
    if dtype not in (torch.float32, torch.float64):
        return None
    out = [torch.empty(0, dtype=dtype) if p is None else p.detach() for p in params]
    if any(p.device.type != "cpu" or p.dtype != dtype for p in out):
        return None
    return out


@functools.lru_cache(maxsize=64)
def _full_turns(arm: Any) -> bool:
    """Whether a joint's range spans a full turn (:func:`~dcmik_cli.geometry.kinematics.nearest_equivalent`)."""
    return any(full_turn_joints(arm))


@functools.lru_cache(maxsize=64)
def _limits_array(arm: Any) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = arm.limits()
    return np.ascontiguousarray(lo, dtype=np.float64), np.ascontiguousarray(hi, dtype=np.float64)


@functools.lru_cache(maxsize=64)
def _limits(arm: Any) -> tuple[Tensor, Tensor]:
    lo, hi = arm.limits()
    return torch.as_tensor(lo, dtype=torch.float64), torch.as_tensor(hi, dtype=torch.float64)


@functools.lru_cache(maxsize=256)
def _settings(arm: Any, config: SolveConfig) -> tuple[Tensor, ...]:
    """The kernel's per-call constants as tensors (:func:`_settings_arrays`)."""
    return tuple(torch.from_numpy(a) for a in _settings_arrays(arm, config))


@functools.lru_cache(maxsize=256)
def _settings_arrays(arm: Any, config: SolveConfig) -> tuple[np.ndarray, ...]:
    """The kernel's per-call constants ``(free, weights, gains, fparams, iparams)``, C-contiguous arrays
    made once per arm and settings (both frozen and hashable), with the loop's own constants (the stall
    stop's ``STALL_GAIN`` and ``STALL_REL``, ``RESTART_STREAM``, ``PAD_LIMIT``). fparams (6,), iparams (11,)
    (their order: fastkin.cpp's plain_settings, dcmik.h); method ``gradient`` appends fparams [6:9] = eta,
    momentum, step_cap and iparams [11:14] = metric_every, feedback, inner_steps (dcmik_gradient_solve_nine)."""
    free = np.ones(arm.dof, dtype=np.bool_)
    free[list(config.lock)] = False
    w = np.full(9, 0.0 if config.position_only else float(config.rot_weight))
    w[:3] = 1.0
    gains = np.full(9, float(config.gamma_rot))
    gains[:3] = config.gamma_pos
    fparams = [config.damping, config.pos_tol, config.rot_tol, STALL_GAIN, STALL_REL, config.position_only]
    iparams = [
        config.lazy_restarts,
        0,  # the number of targets: an argument of the call
        config.restarts + 1,
        config.iterations,
        config.patience,
        config.stall_iterations,
        config.seed,
        RESTART_STREAM,
        0,  # the first target's index: an argument of the call
        PAD_LIMIT,
        config.jacobian_every,  # lm (the API's per-call path reads the first ten)
    ]
    if config.method == "gradient":  # appended: the other methods' arrays (and exported files) keep their sizes
        fparams += [config.eta, config.momentum, config.step_cap]
        iparams += [config.metric_every, config.feedback, config.inner_steps]
    return (
        free,
        w,
        gains,
        np.array([float(v) for v in fparams], dtype=np.float64),
        np.array([int(v) for v in iparams], dtype=np.int64),
    )


def exact_solve(
    arm: Any,
    config: SolveConfig,
    targets: Tensor,
    base: Tensor,
    first_target: int,
    t0: float,
    model: Any = None,
    pool: Tensor | None = None,
    pool_offset: int = 0,
) -> SolveResult:
    """The solve of ``targets (N, 9)`` from the base starts ``base (N or 1, dof)`` (projected onto the
    limits in the kernel), restarts drawn from the loop's streams; ``model``: lm's (``eligible``);
    ``pool``: lm's ranked start pool ``(N, keep, dof)`` (the loop's ``start_pool``), restart ``k``'s
    ``a``-th beginning from member ``k - pool_offset + restarts · a``."""
    if config.method == "gradient":  # the extension's build of the exported model's C function
        z, b = (np.ascontiguousarray(t.numpy(), dtype=np.float64) for t in (targets, base))
        net, dims = model_arrays(model, arm.dof, config)
        kernel = fastkin.bind_solve(fastkin.c_function("dcmik_gradient_solve_nine"))
        result = nine_call(kernel, arm, config, z, b, first_target, t0, net, dims)
        assert result is not None  # eligible: curves it pads
        return result
    free, weights, gains, fparams, iparams = _settings(arm, config)
    lower, upper = _limits(arm)
    args = (fastkin.chain_tensor(arm), targets, base, lower, upper, free, weights, gains, fparams, iparams)
    if config.method == "lm":
        net = model_tensors(model, arm.dof, config)
        assert net is not None
        out = fastkin.ops().lm_solve(*args, targets.shape[0], first_target, net, pool, pool_offset)
    else:
        out = fastkin.ops().exact_solve(*args, targets.shape[0], first_target)
    q, pose, pos_err, rot_err, iterations, restart, queries, converged, stalled, curve, trace = (t.numpy() for t in out)
    if _full_turns(arm):  # as the loop does: whole turns moved to the equivalent nearest the start
        start = torch.minimum(torch.maximum(base, lower), upper)
        q = nearest_equivalent(arm, torch.from_numpy(q), start).numpy()
    return SolveResult(
        q=q,
        pose=pose,
        pos_err=pos_err,
        rot_err=rot_err,
        iterations=iterations,
        converged=converged,
        mse_curve=curve,
        trace_mse=trace,
        seconds=time.perf_counter() - t0,
        restart=restart,
        plant_queries=queries,
        stalled=stalled,
    )


def plain_kernel(
    arm: Any,
    config: SolveConfig,
    targets: np.ndarray,
    base: np.ndarray,
    first_target: int,
    t0: float,
    model: Any = None,
    keys: np.ndarray | None = None,
) -> SolveResult | None:
    """:func:`exact_solve` of ``targets (N, 9)`` from ``base (N or 1, dof)`` (C-contiguous float64) through
    the plain library, on numpy arrays; ``None`` where the loop must run it (curves longer than it pads).
    ``model``: lm's, an exported one (:func:`plain_net`); ``keys``: the targets' own stream keys (``target_keys``).
    Checked first by :func:`dcmik_cli.solving.solvers.plain.solve_plain`, as the loop checks."""
    lib = fastkin.plain_library()
    if config.method == "exact":
        return nine_call(lib.dcmik_exact_solve_nine, arm, config, targets, base, first_target, t0, keys=keys)
    kernel = lib.dcmik_gradient_solve_nine if config.method == "gradient" else lib.dcmik_lm_solve_nine
    return nine_call(kernel, arm, config, targets, base, first_target, t0, list(model.net), model.dims, keys)


def nine_call(
    kernel: Any,
    arm: Any,
    config: SolveConfig,
    targets: np.ndarray,
    base: np.ndarray,
    first_target: int,
    t0: float,
    net: list[np.ndarray] | None = None,
    dims: np.ndarray | None = None,
    keys: np.ndarray | None = None,
) -> SolveResult | None:
    """One call of a 9-vector solve's C function ``kernel`` (``dcmik_exact_solve_nine``, or with the model's 13
    arrays ``net`` and ``dims`` ``dcmik_lm_solve_nine`` or ``dcmik_gradient_solve_nine``; the plain library's or
    the extension's build, bit for bit alike) on numpy arrays; ``None`` where the loop must run it. ``keys (N,)``
    uint64: the targets' own stream keys (``DcmikSolveArgs.keys``) in place of their indices from ``first_target``."""
    from dcmik_cli.lazytorch import num_threads

    z, (N, dof, T) = targets, (len(targets), arm.dof, config.iterations)
    L = T + 1
    if L > PAD_LIMIT:
        return None
    free, weights, gains, fparams, iparams = _settings_arrays(arm, config)
    lo, hi = _limits_array(arm)
    f, n, t = np.empty(N * (dof + 11)), np.empty(N * 5, dtype=np.int64), np.empty(L * (N + 1))
    chain = fastkin.chain_array(arm)
    settings = (lo, hi, free, weights, gains, fparams, iparams)
    lo_p, hi_p, free_p, w_p, g_p, f_p, n_p = (a.ctypes.data for a in settings)
    args = fastkin.SolveArgs(
        chain=chain.ctypes.data, dof=dof, targets=z.ctypes.data, N=N, W=9, b=base.ctypes.data, R=len(base),
        lo=lo_p, hi=hi_p, free=free_p, weights=w_p, gains=g_p, f=f_p, n=n_p, first=first_target,
        threads=num_threads(), fb=f.ctypes.data, nb=n.ctypes.data, tb=t.ctypes.data, tlen=L,
    )  # fmt: skip
    if net is not None and dims is not None:  # the model's 13 arrays (NULL for an empty V) and its dims
        addresses = (ctypes.c_void_p * 13)(*[a.ctypes.data if a.size else None for a in net])
        args.net, args.dims = ctypes.addressof(addresses), dims.ctypes.data
    if keys is not None:
        assert keys.dtype == np.uint64 and keys.shape == (N,) and keys.flags.c_contiguous
        args.keys = keys.ctypes.data
    rc = kernel(ctypes.byref(args))
    if rc != 0:
        return None
    result = buffers_result(f, n, t, N, dof, L, t0)
    if _full_turns(arm):  # as exact_solve does: whole turns moved to the equivalent nearest the start
        result.q = nearest_equivalent_array(arm, result.q, np.minimum(np.maximum(base, lo), hi))
    return result


def buffers_result(f: np.ndarray, n: np.ndarray, t: np.ndarray, N: int, dof: int, L: int, t0: float) -> SolveResult:
    """The plain C solves' outputs as a :class:`SolveResult` (views, no copies): ``f`` float64 = ``q (N, dof)``,
    ``pose (N, 9)``, ``pos_err (N)``, ``rot_err (N)``, then whatever the caller asked for besides; ``n`` int64 =
    iterations, restart, plant queries, converged, stalled (``N`` each); ``t`` = the curve (``L``), then each
    target's (``L, N``)."""
    a, b = N * dof, N * (dof + 9)
    return SolveResult(
        q=f[:a].reshape(N, dof),
        pose=f[a:b].reshape(N, 9),
        pos_err=f[b : b + N],
        rot_err=f[b + N : b + 2 * N],
        iterations=n[:N],
        converged=n[3 * N : 4 * N].astype(bool),
        mse_curve=t[:L],
        trace_mse=t[L:].reshape(L, N),
        seconds=time.perf_counter() - t0,
        restart=n[N : 2 * N],
        plant_queries=n[2 * N : 3 * N],
        stalled=n[4 * N : 5 * N].astype(bool),
    )


class MetresSolve:
    """One solve's fixed work, done once (:func:`dcmik_cli.application.percall.fast_solver` makes it for the API):
    the kernel's arrays for ``arm`` and a finished ``config``, so that a call allocates its outputs and
    makes one compiled call (``fastkin.cpp``'s ``dcmik_exact_solve_metres`` through :mod:`ctypes`: no
    dispatcher, no tensors): poses in metres and quaternions in, checked and solved, joints and achieved
    poses in metres and quaternions out.

    ``checks`` are the reference path's refusals and warnings that the kernel tests (:mod:`dcmik_cli.geometry.units`'
    finite and bounded numbers and non-zero quaternions, :func:`~dcmik_cli.data.targets.check_reach`'s reach,
    :func:`~dcmik_cli.solving.solutions.check_start`'s limits): where any would speak, the call returns ``None``
    and the caller takes the reference path, which says it. :func:`make` is ``None`` where the kernel
    cannot run the settings (curves longer than the loop pads, no compiled library, lm's start pool).

    A call is one buffer (a :mod:`ctypes` array, whose address costs nothing to read where numpy's
    ``.ctypes.data`` costs a microsecond per array): the poses and starts copied in, the outputs written
    there and returned as views of it; the argument struct is taken from a list of filled ones (one per
    call in flight: calls may overlap in threads, the kernel runs without the GIL).
    """

    def __init__(
        self, arm: Any, config: SolveConfig, base: np.ndarray, checks: tuple[float, ...], kernel: Any, model: Any = None
    ) -> None:
        free, weights, gains, fparams, iparams = _settings_arrays(arm, config)
        lower, upper = _limits_array(arm)
        self.arm, self.config, self.dof = arm, config, arm.dof
        self.base = np.ascontiguousarray(np.asarray(base, dtype=np.float64).reshape(1, arm.dof))
        self.length = config.iterations + 1  # the curves' length (make: at most PAD_LIMIT)
        self._keep = [  # the fixed arrays (numpy: no torch needed), alive as long as their addresses are used
            np.ascontiguousarray(a)
            for a in (
                fastkin.chain_array(arm),
                lower,
                upper,
                free,
                weights,
                gains,
                fparams,
                iparams,
                np.asarray(full_turn_joints(arm), dtype=np.bool_),
                np.asarray(checks, dtype=np.float64),
                self.base,
            )
        ]
        chain, lo, hi, fr, w, g, fp, ip, turns, ch, self._base_at = (a.ctypes.data for a in self._keep)
        self._kernel = fastkin.bind_solve(kernel)
        # the fixed fields, once; a call takes a copy from _spare and sets its own
        self._args = fastkin.SolveArgs(
            chain=chain, dof=arm.dof, lo=lo, hi=hi, free=fr, weights=w, gains=g, f=fp, n=ip, turns=turns, c=ch,
            tlen=self.length,
        )  # fmt: skip
        if config.method == "lm":  # dcmik_lm_solve_metres: the model's 13 arrays and [B, C, w, float32]
            arrays, self._dims = self._model_arrays(model, config)
            self._keep += arrays
            self._net = (ctypes.c_void_p * 13)(*[a.ctypes.data if a.size else None for a in arrays])
            self._args.net, self._args.dims = ctypes.addressof(self._net), self._dims.ctypes.data
        self._spare: list[Any] = []
        self._layouts: dict[tuple[int, int, int], tuple[Any, int, int, int, int]] = {}

    def _model_arrays(self, model: Any, config: SolveConfig) -> tuple[list[np.ndarray], np.ndarray]:
        """lm's model for the kernel (:func:`model_arrays`)."""
        return model_arrays(model, self.dof, config)

    @classmethod
    def c_function(cls, name: str) -> Any:
        """The C function ``name`` this solve calls: the extension's build (``None`` where it lacks it)."""
        return fastkin.c_function(name)

    @classmethod
    def make(
        cls, arm: Any, config: SolveConfig, base: np.ndarray, checks: tuple[float, ...], model: Any = None
    ) -> MetresSolve | None:
        """``model``: lm's (:func:`eligible`); ``None`` where :meth:`c_function` lacks the call or the kernel
        cannot run the settings: no metres solve of the gradient (the reference path's nine)."""
        if config.method not in ("exact", "lm"):
            return None
        kernel = cls.c_function("dcmik_lm_solve_metres" if config.method == "lm" else "dcmik_exact_solve_metres")
        if kernel is None or config.iterations + 1 > PAD_LIMIT:
            return None
        if config.method == "lm" and config.start_pool:  # the loop ranks the pool
            return None
        if exact_start.wanted(config):  # two solves: percall.SeededSolve joins them
            return None
        return cls(arm, config, base, checks, kernel, model)

    def _layout(self, N: int, W: int, R: int) -> Layout:
        layout = Layout(self, N, W, R)
        if len(self._layouts) < 256:
            self._layouts[N, W, R] = layout
        return layout

    def __call__(self, poses: np.ndarray, start: np.ndarray | None) -> tuple[SolveResult, Any, Any] | None:
        """``(result, xyzquat (N, 7), targets (N, 9))`` of ``poses (N, 3 | 7)`` float64 (or one pose, 1-D)
        from ``start`` (``(R, dof)`` float64, R = 1 or N, or one start, 1-D; ``None``: the default start),
        or ``None`` where a check speaks."""
        ran = self.run(poses, start)
        return None if ran is None else ran[0].answer(ran[1], ran[2])

    def run(self, poses: np.ndarray, start: np.ndarray | None) -> tuple[Layout, np.ndarray, float] | None:
        """The call without its answer: ``(layout, buffer, t0)`` (``layout.answer(buffer, t0, t1)`` makes it)."""
        t0 = time.perf_counter()
        N, W = (1, len(poses)) if poses.ndim == 1 else poses.shape
        R = 1 if start is None or start.ndim == 1 else len(start)
        try:
            lay = self._layouts[N, W, R]
        except KeyError:
            lay = self._layout(N, W, R)
        buf = lay.kind()
        at = ctypes.addressof(buf)
        v = np.frombuffer(buf)
        v[lay.s_p] = poses if poses.ndim == 1 else poses.reshape(-1)
        if start is not None:
            v[lay.s_b] = start if start.ndim == 1 else start.reshape(-1)
        try:
            args = lay.spare.pop()
        except IndexError:  # none spare (the first call, or calls in flight in other threads)
            args = fastkin.SolveArgs.from_buffer_copy(lay.args)
        args.targets, args.fb, args.nb, args.tb = at + lay.a_p, at, at + lay.a_n, at + lay.a_t
        args.b = self._base_at if start is None else at + lay.a_b
        rc = self._kernel(ctypes.byref(args))
        lay.spare.append(args)
        return None if rc != 0 else (lay, v, t0)
