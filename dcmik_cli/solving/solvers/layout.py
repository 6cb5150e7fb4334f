"""The per-call path's buffer (:class:`~dcmik_cli.solving.solvers.fast_exact.MetresSolve`): where a call's poses,
starts and outputs lie in one :mod:`ctypes` array, and the answer's views of it, cut with the fewest numpy calls."""

from __future__ import annotations

import ctypes
import operator
import time
from typing import Any

import numpy as np

from dcmik_cli.kernels import fastkin
from dcmik_cli.solving.solvers.config import SolveResult


class Layout:
    """A call's one buffer for ``N`` poses of width ``W`` and ``R`` starts, in float64 slots: the float64
    outputs ``N (dof + 27)`` (the kernel's ``fb``: q, pose, pos_err, rot_err, xyzquat, targets), the int64
    ones ``5 N`` (``nb``), the curves ``L (N + 1)`` (``tb``), the poses ``N W``, the starts ``R dof``; and
    the argument structs of such calls (``N``, ``W``, ``R`` set), and the cuts of the answer's views (the
    slices made once, :func:`operator.itemgetter`: one call cuts a group of them)."""

    __slots__ = ("L", "N", "a_b", "a_n", "a_p", "a_t", "args", "cut", "cut_f", "cut_n", "dof", "kind", "o_b", "o_n",
                 "o_p", "o_t", "s_b", "s_f", "s_n", "s_p", "spare")  # fmt: skip

    def __init__(self, solve: Any, N: int, W: int, R: int) -> None:
        d, L = solve.dof, solve.length
        self.N, self.dof, self.L = N, d, L
        self.o_n = N * (d + 27)
        self.o_t = self.o_n + 5 * N
        self.o_p = self.o_t + L * (N + 1)
        self.o_b = self.o_p + N * W
        self.kind = ctypes.c_double * (self.o_b + R * d)
        self.a_n, self.a_t, self.a_p, self.a_b = (8 * o for o in (self.o_n, self.o_t, self.o_p, self.o_b))
        self.args = fastkin.SolveArgs.from_buffer_copy(solve._args)
        self.args.N, self.args.W, self.args.R = N, W, R
        self.spare: list[Any] = []
        a, b, o_t = N * d, N * (d + 9), self.o_t
        self.s_p, self.s_b = slice(self.o_p, self.o_b), slice(self.o_b, None)  # the poses', the starts'
        self.s_n, self.s_f = slice(self.o_n, o_t), slice(3 * N, None)  # the int64 outputs, the flags in them
        # float64: pos_err, rot_err, the curve and, of one row, its 2-D views (v[None, a:b]) q, pose, the
        # trace, xyzquat, targets; int64: iterations, restart, plant queries; the flags: converged, stalled
        one = ((None, slice(0, a)), (None, slice(a, b)), (slice(o_t + L, self.o_p), None), (None, slice(b + 2, b + 9)),
               (None, slice(b + 9, b + 18)))  # fmt: skip
        self.cut = operator.itemgetter(
            slice(b, b + N), slice(b + N, b + 2 * N), slice(o_t, o_t + L), *one[: 5 * (N == 1)]
        )
        self.cut_n = operator.itemgetter(slice(0, N), slice(N, 2 * N), slice(2 * N, 3 * N))
        self.cut_f = operator.itemgetter(slice(0, N), slice(N, None))

    def q(self, v: np.ndarray) -> np.ndarray:
        """The answer's joints ``(N, dof)``, a view of the buffer ``v`` (the answer's own, by value)."""
        return v[None, : self.dof] if self.N == 1 else v[: self.N * self.dof].reshape(self.N, self.dof)

    def answer(self, v: np.ndarray, t0: float, t1: float | None = None) -> tuple[SolveResult, np.ndarray, np.ndarray]:
        """:func:`buffers_result`'s result (every field, the same views), ``xyzquat`` and ``targets`` of the
        buffer ``v``, with fewer numpy calls: one row's 2-D views cut as ``v[None, a:b]``, the views cut in
        groups (``cut``, ``cut_n``, ``cut_f``: 1 µs of 3.7 near a seed), both flags in one ``astype``, the result
        made without the dataclass's ``__init__`` (tests/test_api_fast.py holds it to :func:`buffers_result`); ``t1``:
        the end of the call, where the answer is made later (the API's, when a field is first read)."""
        n = v[self.s_n].view(np.int64)
        iterations, restart, queries = self.cut_n(n)
        converged, stalled = self.cut_f(n[self.s_f].astype(bool))
        if self.N == 1:
            pos_err, rot_err, curve, q, pose, trace, xq, p9 = self.cut(v)
        else:
            N, d, L, b = self.N, self.dof, self.L, self.N * (self.dof + 9)
            pos_err, rot_err, curve = self.cut(v)
            q, pose, trace = (
                v[: N * d].reshape(N, d),
                v[N * d : b].reshape(N, 9),
                v[self.o_t + L : self.o_p].reshape(L, N),
            )
            xq, p9 = v[b + 2 * N : b + 9 * N].reshape(N, 7), v[b + 9 * N : self.o_n].reshape(N, 9)
        result = object.__new__(SolveResult)
        result.__dict__ = {
            "q": q,
            "pose": pose,
            "pos_err": pos_err,
            "rot_err": rot_err,
            "iterations": iterations,
            "converged": converged,
            "mse_curve": curve,
            "trace_mse": trace,
            "trace_pos_err": None,
            "trace_rot_err": None,
            "trace_q": None,
            "seconds": (time.perf_counter() if t1 is None else t1) - t0,
            "restart": restart,
            "plant_queries": queries,
            "stalled": stalled,
            "out_of_moves": None,
        }
        return result, xq, p9
