"""The recurrent forward model (DESIGN §5): joint values ``q`` in, pose estimate (9) out.

One recurrent step per joint; the step input is that joint's ``step_width`` values. Two hidden
layers of ``blocks`` blocks with ``cells`` cells each: layer 1 reads the step input and layer 2's
output of the previous step, layer 2 reads layer 1's output of the current step, neither reads its
own output, and a linear layer reads layer 2 after the last step.

Cells (``ModelConfig.cell``):

- ``dcm``: an LSTM block (forget gate, peepholes, cells sharing the input, forget and output gates)
  plus nine scalar gate-to-gate weights ``v`` per block::

    ι_t = σ(W_ι x_t + p_ι·s_{t-1} + v_ιι ι_{t-1} + v_ιφ φ_{t-1} + v_ιω ω_{t-1} + b_ι)
    φ_t = σ(W_φ x_t + p_φ·s_{t-1} + v_φι ι_{t-1} + v_φφ φ_{t-1} + v_φω ω_{t-1} + b_φ)
    s_t = φ_t s_{t-1} + ι_t tanh(W_c x_t + b_c)
    ω_t = σ(W_ω x_t + p_ω·s_t     + v_ωι ι_t     + v_ωφ φ_t     + v_ωω ω_{t-1} + b_ω)
    h_t = ω_t tanh(s_t)

- ``lstm``: the same block without ``v`` (no parameter: the terms are left out, i.e. ``v = 0``).
- ``rnn``: a plain ``tanh`` layer of width ``blocks * cells`` with the same connectivity.

Layout of a gated layer (``B`` blocks, ``C`` cells, ``H = B·C``): ``weight (in, 3B + H)`` with the
columns ``[ι (B) | φ (B) | ω (B) | cell inputs (H)]``, the cell inputs cell-major (column
``3B + c·B + b`` is cell ``c`` of block ``b``, and so is unit ``c·B + b`` of the layer's output ``h``),
``bias (3B + H)``, ``peep (3, C, B)`` for ``[ι, φ, ω]`` and, for ``dcm``, ``v (3, 3, B)`` with
``v[i, j, b]`` the weight from gate ``j`` to gate ``i`` (both in the order ``ι, φ, ω``) of block
``b``. Layer 1's input rows are ``[step input (step_width) | layer 2's previous output (H)]``.

Speed (the step loop is the hot path of training and of the solvers): all blocks and gates of a
layer are one ``addmm`` per step; layer 1's step-input part is computed for all steps in one
matmul before the loop; the first step, whose states are all zero, skips the recurrent terms; the
peephole and gate-to-gate terms are broadcast products over contiguous ``(N, C, B)`` views rather
than matmuls with mostly-zero matrices. For the gated cells, :class:`_FusedGated` replaces autograd
with a hand-written backpropagation through time: the step loop carries only the recurrent
gradients and every weight gradient is one reduction over all steps afterwards (about 1.3x faster
training on CPU; the autograd path stays available as :meth:`PoseModel.core_autograd`).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import Tensor, nn

from dcmik_cli.errors import DcmikError

CELLS = ("dcm", "lstm", "rnn")
POSE_DIM = 9


@dataclass(frozen=True)
class ModelConfig:
    """The architecture of a :class:`PoseModel`; the paper's is the default."""

    cell: str = "dcm"  # "dcm" | "lstm" | "rnn"
    blocks: int = 24
    cells: int = 3
    step_width: int = 3

    def __post_init__(self) -> None:
        if self.cell not in CELLS:
            raise DcmikError(f"unknown --cell {self.cell!r}; use one of {', '.join(CELLS)}")
        for name in ("blocks", "cells", "step_width"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise DcmikError(f"--{name.replace('_', '-')} must be a positive integer, got {value!r}")

    @property
    def hidden(self) -> int:
        """Units per hidden layer: ``blocks * cells``."""
        return self.blocks * self.cells

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_json(d: Any) -> ModelConfig:
        if not isinstance(d, dict):
            raise DcmikError("malformed model configuration")
        try:
            return ModelConfig(
                cell=str(d["cell"]),
                blocks=int(d["blocks"]),
                cells=int(d["cells"]),
                step_width=int(d["step_width"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise DcmikError(f"malformed model configuration: {exc!r}") from None


def parameter_count(config: ModelConfig) -> int:
    """The number of trainable parameters of a :class:`PoseModel` with this configuration."""
    B, C, w = config.blocks, config.cells, config.step_width
    H = B * C
    if config.cell == "rnn":
        layer1 = (w + H) * H + H
        layer2 = H * H + H
    else:
        G = 3 * B + H  # three gates per block, one input per cell
        extra = 3 * H + (9 * B if config.cell == "dcm" else 0)  # peepholes (+ gate-to-gate weights)
        layer1 = (w + H) * G + G + extra
        layer2 = H * G + G + extra
    return layer1 + layer2 + POSE_DIM * H + POSE_DIM


class _GatedLayer(nn.Module):
    """``blocks`` DCM (``gate_links=True``) or peephole-LSTM blocks of ``cells`` cells each."""

    def __init__(self, inputs: int, blocks: int, cells: int, gate_links: bool) -> None:
        super().__init__()
        self.blocks, self.cells = blocks, cells
        B, H = blocks, blocks * cells
        self.weight = nn.Parameter(torch.empty(inputs, 3 * B + H))
        self.bias = nn.Parameter(torch.empty(3 * B + H))
        self.peep = nn.Parameter(torch.empty(3, cells, B))
        self.v: nn.Parameter | None = nn.Parameter(torch.empty(3, 3, B)) if gate_links else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        B = self.blocks
        bound = 1.0 / math.sqrt(self.weight.shape[0])
        with torch.no_grad():
            self.weight.uniform_(-bound, bound)
            self.bias.zero_()
            self.bias[B : 2 * B] = 1.0  # forget gates start open: remember by default
            self.peep.uniform_(-0.1, 0.1)
            if self.v is not None:
                self.v.uniform_(-0.1, 0.1)

    def step(self, a: Tensor, state: tuple[Tensor, Tensor] | None) -> tuple[Tensor, tuple[Tensor, Tensor]]:
        """One step from the preactivations ``a = W x_t + b (N, 3B + H)`` and the previous
        ``state = (s (N, C, B), gates (N, 3, B))`` (``None``: all zero). Returns ``h_t (N, H)`` and
        the new state."""
        s_prev, g_prev = state if state is not None else (None, None)
        h, s, g, _, _ = gated_step(a, s_prev, g_prev, self.peep, self.v, self.blocks, self.cells)
        return h, (s, g)


def gated_step(
    a: Tensor, s_prev: Tensor | None, g_prev: Tensor | None, peep: Tensor, v: Tensor | None, B: int, C: int
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """The DCM / peephole-LSTM block equations for all blocks of a layer at once.

    ``a (N, 3B + H)``: ``W x_t + b``; ``s_prev (N, C, B)`` and ``g_prev (N, 3, B)`` (gates ι, φ, ω)
    of the previous step, ``None`` when zero (the first step). ``v`` is ``None`` for the LSTM.
    Returns ``h (N, H)``, ``s (N, C, B)``, ``gates (N, 3, B)``, ``tanh(cell input) (N, C, B)`` and
    ``tanh(s) (N, C, B)`` (the last two for the hand-written backward pass).
    """
    N = a.shape[0]
    if_pre = a[:, : 2 * B].view(N, 2, B)
    if s_prev is not None:
        if_pre = if_pre + (s_prev.unsqueeze(1) * peep[:2]).sum(2)  # p·s_{t-1} for ι, φ
        if v is not None and g_prev is not None:
            if_pre = if_pre + (g_prev.unsqueeze(1) * v[:2]).sum(2)  # v_{ι|φ, ·} gates_{t-1}
    g_if = torch.sigmoid(if_pre)  # (N, 2, B)
    cell_in = torch.tanh(a[:, 3 * B :]).view(N, C, B)
    s = g_if[:, :1] * cell_in
    if s_prev is not None:
        s = torch.addcmul(s, g_if[:, 1:], s_prev)
    o_pre = a[:, 2 * B : 3 * B] + (s * peep[2]).sum(1)  # p_ω·s_t
    if v is not None:
        o_pre = o_pre + (g_if * v[2, :2]).sum(1)  # v_ωι ι_t + v_ωφ φ_t
        if g_prev is not None:
            o_pre = torch.addcmul(o_pre, g_prev[:, 2], v[2, 2])  # v_ωω ω_{t-1}
    o_t = torch.sigmoid(o_pre).unsqueeze(1)
    tau = torch.tanh(s)
    h = (o_t * tau).view(N, B * C)
    gates = torch.cat([g_if, o_t], dim=1)
    return h, s, gates, cell_in, tau


def _one_minus_square(x: Tensor, scale: Tensor) -> Tensor:
    """``scale * (1 - x²)`` without scalar operands (slow on some CPU builds)."""
    sx = scale * x
    return torch.addcmul(scale, sx, x, value=-1.0)


def gated_step_backward(
    dh: Tensor,
    ds_next: Tensor | None,
    dg_next: Tensor | None,
    s_prev: Tensor | None,
    gates: Tensor,
    cell_in: Tensor,
    tau: Tensor,
    peep: Tensor,
    v: Tensor | None,
    B: int,
    C: int,
) -> tuple[Tensor, Tensor, Tensor, Tensor | None, Tensor | None]:
    """Backward pass of :func:`gated_step` (``s_prev = None``: the first step).

    ``dh (N, H)`` is the gradient reaching ``h_t`` from outside the block, ``ds_next (N, C, B)`` and
    ``dg_next (N, 3, B)`` the gradients reaching ``s_t`` and the gates from step ``t+1`` (``None``:
    zero). Returns ``da (N, 3B + H)`` (w.r.t. ``a``), the ι/φ and ω preactivation gradients
    ``(N, 2, B)`` and ``(N, B)`` (for the peephole and gate-link weights), and the gradients that
    flow to ``s_{t-1}`` and ``gates_{t-1}`` (``None`` on the first step / without gate links).
    """
    N = dh.shape[0]
    dh = dh.view(N, C, B)
    g_if, o_t = gates[:, :2], gates[:, 2]
    do = (dh * tau).sum(1)
    if dg_next is not None:
        do = do + dg_next[:, 2]
    do_g = do * o_t
    do_pre = torch.addcmul(do_g, do_g, o_t, value=-1.0)  # σ' = o (1 - o)
    ds = _one_minus_square(tau, dh * o_t.unsqueeze(1))
    ds = torch.addcmul(ds, do_pre.unsqueeze(1), peep[2])
    if ds_next is not None:
        ds = ds + ds_next
    # d/dι and d/dφ of this step, (N, 2, B): through s_t, the ω links and step t+1's links.
    if s_prev is not None:
        dif = torch.stack([(ds * cell_in).sum(1), (ds * s_prev).sum(1)], dim=1)
    else:
        dif = torch.stack([(ds * cell_in).sum(1), torch.zeros_like(do)], dim=1)
    if v is not None:
        dif = torch.addcmul(dif, do_pre.unsqueeze(1), v[2, :2])
    if dg_next is not None:
        dif = dif + dg_next[:, :2]
    dif_g = dif * g_if
    dif_pre = torch.addcmul(dif_g, dif_g, g_if, value=-1.0)
    dc_pre = _one_minus_square(cell_in, ds * g_if[:, :1])
    da = torch.cat([dif_pre.view(N, 2 * B), do_pre, dc_pre.view(N, B * C)], dim=1)
    ds_prev = dg_prev = None
    if s_prev is not None:
        ds_prev = torch.addcmul((dif_pre.unsqueeze(2) * peep[:2]).sum(1), ds, g_if[:, 1:])
        if v is not None:
            dg_prev = (dif_pre.unsqueeze(2) * v[:2]).sum(1)  # (N, 3, B): through ι_t, φ_t
            dg_o = torch.addcmul(dg_prev[:, 2:], do_pre.unsqueeze(1), v[2, 2])  # and ω_t's own link
            dg_prev = torch.cat([dg_prev[:, :2], dg_o], 1)
    return da, dif_pre, do_pre, ds_prev, dg_prev


def _gated_forward(
    u: Tensor, params: tuple[Tensor | None, ...], B: int, C: int, save: bool
) -> tuple[Tensor, dict[str, Any] | None]:
    """The whole two-layer gated network on normalised inputs ``u (N, T, w)``, without autograd.

    Returns the normalised output ``(N, 9)`` and, with ``save``, what the backward pass needs.
    """
    W1, b1, P1, V1, W2, b2, P2, V2, Wo, bo = params
    N, T, w = u.shape
    W1x, W1h = W1[:w], W1[w:]
    base1 = torch.addmm(b1, u.reshape(N * T, w), W1x).view(N, T, -1).unbind(1)
    st1: list[Any] = [None, None]  # s, gates of layer 1
    st2: list[Any] = [None, None]
    keep: dict[str, list[Tensor]] = {k: [] for k in ("h1", "h2", "s1", "s2", "g1", "g2", "c1", "c2", "t1", "t2")}
    h2: Tensor | None = None
    for t in range(T):
        a1 = base1[t] if h2 is None else torch.addmm(base1[t], h2, W1h)
        h1, s1, g1, c1, t1 = gated_step(a1, st1[0], st1[1], P1, V1, B, C)
        a2 = torch.addmm(b2, h1, W2)
        h2, s2, g2, c2, t2 = gated_step(a2, st2[0], st2[1], P2, V2, B, C)
        st1, st2 = [s1, g1], [s2, g2]
        if save:
            for k, x in (
                ("h1", h1),
                ("h2", h2),
                ("s1", s1),
                ("s2", s2),
                ("g1", g1),
                ("g2", g2),
                ("c1", c1),
                ("c2", c2),
                ("t1", t1),
                ("t2", t2),
            ):
                keep[k].append(x)
    assert h2 is not None
    y = torch.addmm(bo, h2, Wo.t())
    return y, (keep if save else None)


def _sum_tn(x: Tensor) -> Tensor:
    """Sum over the two leading (time, batch) dimensions."""
    return x.sum((0, 1))


class _FusedGated(torch.autograd.Function):
    """The gated network with a hand-written backpropagation through time.

    Autograd would record ~40 small operations per step and reduce the weight gradients inside the
    step loop; here the loop only carries the recurrent gradients (two matmuls per step) and every
    weight gradient is one batched reduction over all steps afterwards. First-order only.
    """

    @staticmethod
    def forward(ctx: Any, u: Tensor, B: int, C: int, *params: Tensor | None) -> Tensor:
        y, keep = _gated_forward(u, params, B, C, save=True)
        ctx.B, ctx.C, ctx.keep = B, C, keep  # intermediates (made here, without autograd history)
        ctx.save_for_backward(u, *params)  # inputs: version-checked against in-place changes
        return y

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, dy: Tensor) -> tuple[Tensor | None, ...]:
        u, W1, _b1, P1, V1, W2, _b2, P2, V2, Wo, _bo = ctx.saved_tensors
        B, C, k = ctx.B, ctx.C, ctx.keep
        N, T, w = u.shape
        W1h_t, W2_t = W1[w:].t(), W2.t()
        need = ctx.needs_input_grad  # (u, B, C, W1, b1, P1, V1, W2, b2, P2, V2, Wo, bo)
        need_params = any(need[3:])
        da1s: list[Tensor] = [None] * T  # type: ignore[list-item]
        da2s: list[Tensor] = [None] * T  # type: ignore[list-item]
        dif1s, do1s, dif2s, do2s = [None] * T, [None] * T, [None] * T, [None] * T
        dh2 = dy @ Wo
        ds1 = dg1 = ds2 = dg2 = None
        for t in range(T - 1, -1, -1):
            sp2 = k["s2"][t - 1] if t else None
            da2, dif2s[t], do2s[t], ds2, dg2 = gated_step_backward(
                dh2, ds2, dg2, sp2, k["g2"][t], k["c2"][t], k["t2"][t], P2, V2, B, C
            )
            dh1 = da2 @ W2_t
            sp1 = k["s1"][t - 1] if t else None
            da1, dif1s[t], do1s[t], ds1, dg1 = gated_step_backward(
                dh1, ds1, dg1, sp1, k["g1"][t], k["c1"][t], k["t1"][t], P1, V1, B, C
            )
            da1s[t], da2s[t] = da1, da2
            if t:
                dh2 = da1 @ W1h_t
        DA1 = torch.stack(da1s)  # (T, N, G)
        G = DA1.shape[-1]
        grads: list[Tensor | None] = [None] * 13
        if need[0]:
            grads[0] = (DA1.reshape(T * N, G) @ W1[:w].t()).view(T, N, w).transpose(0, 1)
        if need_params:
            DA2 = torch.stack(da2s)
            H1, H2 = torch.stack(k["h1"]), torch.stack(k["h2"])
            uT = u.transpose(0, 1).reshape(T * N, w)
            dW1x = uT.t() @ DA1.reshape(T * N, G)
            H2_prev = H2[:-1].reshape(-1, H2.shape[-1])  # layer 2's output read at steps 1..T-1
            dW1h = H2_prev.t() @ DA1[1:].reshape(-1, G) if T > 1 else torch.zeros_like(W1[w:])
            # (no in-place writes into fresh tensors: torch.func may run this under vmap)
            grads[3], grads[4] = torch.cat([dW1x, dW1h]), DA1.sum((0, 1))
            grads[7] = H1.reshape(T * N, -1).t() @ DA2.reshape(T * N, G)
            grads[8] = DA2.sum((0, 1))
            for layer, (dif, do, ss, gg, P, V) in enumerate(
                ((dif1s, do1s, k["s1"], k["g1"], P1, V1), (dif2s, do2s, k["s2"], k["g2"], P2, V2))
            ):
                DIF, DO, S, GG = torch.stack(dif), torch.stack(do), torch.stack(ss), torch.stack(gg)
                # peepholes of ι, φ read s_{t-1} (zero at t = 0); ω's reads s_t
                dP_if = _sum_tn(DIF[1:].unsqueeze(3) * S[:-1].unsqueeze(2)) if T > 1 else torch.zeros_like(P[:2])
                dP = torch.cat([dP_if, _sum_tn(DO.unsqueeze(2) * S).unsqueeze(0)])
                dV = None
                if V is not None:
                    if T > 1:
                        dV_if = _sum_tn(DIF[1:].unsqueeze(3) * GG[:-1].unsqueeze(2))  # (2, 3, B)
                        dV_oo = _sum_tn(DO[1:] * GG[:-1, :, 2])  # (B,)
                    else:
                        dV_if, dV_oo = torch.zeros_like(V[:2]), torch.zeros_like(V[2, 2])
                    dV_o_if = _sum_tn(DO.unsqueeze(2) * GG[:, :, :2])  # (2, B)
                    dV = torch.cat([dV_if, torch.cat([dV_o_if, dV_oo.unsqueeze(0)]).unsqueeze(0)])
                grads[5 + 4 * layer], grads[6 + 4 * layer] = dP, dV
            grads[11] = dy.t() @ H2[-1]
            grads[12] = dy.sum(0)
        return tuple(g if n else None for g, n in zip(grads, need, strict=True))


class _TanhLayer(nn.Module):
    """The plain recurrent layer of ``--cell rnn``: ``h_t = tanh(W x_t + b)``."""

    def __init__(self, inputs: int, units: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(inputs, units))
        self.bias = nn.Parameter(torch.empty(units))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        bound = 1.0 / math.sqrt(self.weight.shape[0])
        with torch.no_grad():
            self.weight.uniform_(-bound, bound)
            self.bias.zero_()

    def step(self, a: Tensor, state: None) -> tuple[Tensor, None]:
        return torch.tanh(a), None


class PoseModel(nn.Module):
    """``q (..., dof) -> pose (..., 9)``, one recurrent step per ``step_width`` joint values.

    The normalisation lives in buffers: ``in_mean``/``in_std`` per step feature (``step_width``) and
    ``out_mean``/``out_std`` per pose component (9). :meth:`forward` takes and returns real units;
    :meth:`core` maps normalised step inputs to normalised poses (what training fits).
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        w, B, C, H = config.step_width, config.blocks, config.cells, config.hidden
        if config.cell == "rnn":
            self.layer1: nn.Module = _TanhLayer(w + H, H)
            self.layer2: nn.Module = _TanhLayer(H, H)
        else:
            links = config.cell == "dcm"
            self.layer1 = _GatedLayer(w + H, B, C, links)
            self.layer2 = _GatedLayer(H, B, C, links)
        self.out = nn.Linear(H, POSE_DIM)
        with torch.no_grad():
            self.out.bias.zero_()
        self.register_buffer("in_mean", torch.zeros(w))
        self.register_buffer("in_std", torch.ones(w))
        self.register_buffer("out_mean", torch.zeros(POSE_DIM))
        self.register_buffer("out_std", torch.ones(POSE_DIM))
        # Gated cells use the hand-written BPTT (first-order gradients, much faster on CPU). Set to
        # False for double backward; torch.func transforms switch to the autograd path by themselves.
        self.fused = True

    # --- normalisation ----------------------------------------------------------------------------
    def set_normalisation(self, in_mean: Tensor, in_std: Tensor, out_mean: Tensor, out_std: Tensor) -> None:
        """Store the normalisation; standard deviations below 1e-8 are replaced by 1."""
        with torch.no_grad():
            for name, value in (
                ("in_mean", in_mean),
                ("in_std", in_std),
                ("out_mean", out_mean),
                ("out_std", out_std),
            ):
                buf = getattr(self, name)
                value = torch.as_tensor(value, dtype=buf.dtype, device=buf.device).reshape(buf.shape)
                if name.endswith("std"):
                    value = torch.where(value > 1e-8, value, torch.ones_like(value))
                buf.copy_(value)

    def normalise_input(self, q: Tensor) -> Tensor:
        """``q (..., dof)`` as normalised step inputs ``(..., steps, step_width)``."""
        w = self.config.step_width
        if q.ndim < 1 or q.shape[-1] == 0 or q.shape[-1] % w:
            raise DcmikError(f"joint vectors of width {q.shape[-1] if q.ndim else 0} do not split into steps of {w}")
        return (q.unflatten(-1, (q.shape[-1] // w, w)) - self.in_mean) / self.in_std

    def denormalise_output(self, y: Tensor) -> Tensor:
        return y * self.out_std + self.out_mean

    # --- the network ------------------------------------------------------------------------------
    def core(self, u: Tensor) -> Tensor:
        """Normalised step inputs ``u (N, T, step_width)`` to normalised poses ``(N, 9)``."""
        if u.ndim != 3 or u.shape[1] < 1 or u.shape[2] != self.config.step_width:
            raise DcmikError(f"expected step inputs (N, T >= 1, {self.config.step_width}), got {tuple(u.shape)}")
        if self.fused and self.config.cell != "rnn" and not torch._C._are_functorch_transforms_active():
            L1, L2 = self.layer1, self.layer2
            params = (
                L1.weight,
                L1.bias,
                L1.peep,
                L1.v,
                L2.weight,
                L2.bias,
                L2.peep,
                L2.v,
                self.out.weight,
                self.out.bias,
            )
            if torch.is_grad_enabled() and (u.requires_grad or any(p is not None and p.requires_grad for p in params)):
                return _FusedGated.apply(u, self.config.blocks, self.config.cells, *params)
            with torch.no_grad():
                return _gated_forward(u, params, self.config.blocks, self.config.cells, save=False)[0]
        return self.core_autograd(u)

    def core_autograd(self, u: Tensor) -> Tensor:
        """:meth:`core` recorded op by op by autograd: any order of derivatives, ``torch.func``."""
        N, T, w = u.shape
        L1, L2 = self.layer1, self.layer2
        W1x, W1h = L1.weight[:w], L1.weight[w:]
        # Layer 1's step-input part and bias for every step in one matmul.
        base1 = torch.addmm(L1.bias, u.reshape(N * T, w), W1x).view(N, T, -1).unbind(1)
        state1 = state2 = None
        h2: Tensor | None = None
        for t in range(T):
            a1 = base1[t] if h2 is None else torch.addmm(base1[t], h2, W1h)
            h1, state1 = L1.step(a1, state1)
            h2, state2 = L2.step(torch.addmm(L2.bias, h1, L2.weight), state2)
        assert h2 is not None
        return self.out(h2)

    def forward(self, q: Tensor) -> Tensor:
        """Pose estimates ``(..., 9)`` in real pose units for joint values ``q (..., dof)``.

        ``dof`` may be any multiple of ``step_width`` (one step per joint). ``q`` is cast to the
        model's dtype and the result back to ``q``'s floating dtype; differentiable w.r.t. ``q``.
        """
        dtype = self.out.weight.dtype
        out_dtype = q.dtype if q.is_floating_point() else dtype
        u = self.normalise_input(q.to(dtype))
        lead = u.shape[:-2]
        y = self.core(u.reshape(-1, *u.shape[-2:]))
        return self.denormalise_output(y).reshape(*lead, POSE_DIM).to(out_dtype)

    def parameter_count(self) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad)
