"""The gated cells (``dcm``, ``lstm``, docs/design.md §5): the layer, its equations, the shared strategy.

``dcm``: an LSTM block (forget gate, peepholes, cells sharing the input, forget and output gates)
plus nine scalar gate-to-gate weights ``v`` per block::

    ι_t = σ(W_ι x_t + p_ι·s_{t-1} + v_ιι ι_{t-1} + v_ιφ φ_{t-1} + v_ιω ω_{t-1} + b_ι)
    φ_t = σ(W_φ x_t + p_φ·s_{t-1} + v_φι ι_{t-1} + v_φφ φ_{t-1} + v_φω ω_{t-1} + b_φ)
    s_t = φ_t s_{t-1} + ι_t tanh(W_c x_t + b_c)
    ω_t = σ(W_ω x_t + p_ω·s_t     + v_ωι ι_t     + v_ωφ φ_t     + v_ωω ω_{t-1} + b_ω)
    h_t = ω_t tanh(s_t)

``lstm``: the same block without ``v`` (no parameter: the terms are left out, i.e. ``v = 0``).

Layout of a gated layer (``B`` blocks, ``C`` cells, ``H = B·C``): ``weight (in, 3B + H)`` with the
columns ``[ι (B) | φ (B) | ω (B) | cell inputs (H)]``, the cell inputs cell-major (column
``3B + c·B + b`` is cell ``c`` of block ``b``, and so is unit ``c·B + b`` of the layer's output ``h``),
``bias (3B + H)``, ``peep (3, C, B)`` for ``[ι, φ, ω]`` and, for ``dcm``, ``v (3, 3, B)`` with
``v[i, j, b]`` the weight from gate ``j`` to gate ``i`` (both in the order ``ι, φ, ω``) of block
``b``. Layer 1's input rows are ``[step input (step_width) | layer 2's previous output (H)]``.

:func:`gated_step` is the written-out step the autograd path records; :class:`GatedCell` runs the
fused engine (:mod:`dcmik_cli.learning.recurrent.fused`) for training and Jacobians.
"""

from __future__ import annotations

import itertools
import math
from typing import TYPE_CHECKING, ClassVar

import torch
from torch import Tensor, nn

from dcmik_cli.learning.recurrent.base import POSE_DIM, Cell
from dcmik_cli.learning.recurrent.fused import FusedGated, fast_ops, gated_bptt, gated_forward, gated_tangents

if TYPE_CHECKING:
    from dcmik_cli.learning.recurrent.base import CellConfig, CellModel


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


class GatedCell(Cell):
    """The strategy of both gated cells; ``gate_links`` tells the DCM (``v``) from the LSTM."""

    gate_links: ClassVar[bool]

    @classmethod
    def parameter_count(cls, config: CellConfig) -> int:  # type: ignore[override]
        B, C, w = config.blocks, config.cells, config.step_width
        H = B * C
        G = 3 * B + H  # three gates per block, one input per cell
        extra = 3 * H + (9 * B if cls.gate_links else 0)  # peepholes (+ gate-to-gate weights)
        return (w + H) * G + G + extra + H * G + G + extra + POSE_DIM * H + POSE_DIM

    def layers(self) -> tuple[nn.Module, nn.Module]:
        c = self.config
        return (
            _GatedLayer(c.step_width + c.hidden, c.blocks, c.cells, self.gate_links),
            _GatedLayer(c.hidden, c.blocks, c.cells, self.gate_links),
        )

    def params(self, model: CellModel) -> tuple[Tensor | None, ...]:
        L1, L2 = model.layer1, model.layer2
        return (L1.weight, L1.bias, L1.peep, L1.v, L2.weight, L2.bias, L2.peep, L2.v, model.out.weight, model.out.bias)

    def fused_core(self, model: CellModel, u: Tensor) -> Tensor | None:
        B, C = self.config.blocks, self.config.cells
        params = self.params(model)
        if torch.is_grad_enabled() and (u.requires_grad or any(p is not None and p.requires_grad for p in params)):
            return FusedGated.apply(u, B, C, *params)
        with torch.no_grad():
            return gated_forward(u, params, B, C, save=False)[0]

    def jacobian(self, model: CellModel, u: Tensor, mode: str) -> tuple[Tensor, Tensor]:
        B, C = self.config.blocks, self.config.cells
        N, T, w = u.shape
        params = self.params(model)
        fast = fast_ops(u) if mode == "forward" else None
        if fast is not None and u.is_contiguous():
            # forward and tangents in one compiled call: the same operators as below, no Python between;
            # in blocks of rows whose tangents stay in the cache (one row's results do not depend on
            # the others': the same bits as one call)
            inv = 1.0 / model.in_std
            blocks = [fast.gated_jacobian(b, *params, inv) for b in _row_blocks(u)]
            yn = blocks[0][0] if len(blocks) == 1 else torch.cat([b[0] for b in blocks])
            dY = blocks[0][1] if len(blocks) == 1 else torch.cat([b[1] for b in blocks], dim=2)
            return yn, dY.permute(2, 0, 1) * model.out_std.unsqueeze(1)
        yn, saved = gated_forward(u, params, B, C, save=True)
        if mode == "reverse":
            seeds = model.out_std.unsqueeze(1) * model.out.weight  # (9, H): d y_k / d h2_{T-1}, every row
            dh2 = seeds.t().unsqueeze(2).expand(-1, -1, N).contiguous()  # (H, 9, N)
            dus = gated_bptt(u, params, saved, dh2, B, C, keep_da=False)
            du = torch.stack(dus[::-1]).view(T, w, POSE_DIM, N)
            J = du.permute(3, 2, 0, 1).reshape(N, POSE_DIM, T * w) * (1.0 / model.in_std).repeat(T)
        else:
            dY = gated_tangents(u, params, saved, 1.0 / model.in_std, B, C)  # (9, D, N)
            J = dY.permute(2, 0, 1) * model.out_std.unsqueeze(1)
        return yn, J


# forward-mode Jacobians of this many rows at a time: the tangents of a block stay in the cache (Panda
# model, 24x3, 1 thread: 1,000 rows in one call 117 µs a row, in blocks of 128 about 85)
JACOBIAN_BLOCK = 128


def _row_blocks(u: Tensor) -> list[Tensor]:
    """``u (N, T, w)`` in contiguous blocks of ``JACOBIAN_BLOCK`` rows, the last one up to twice that."""
    N = u.shape[0]
    edges = [*range(0, max(N // JACOBIAN_BLOCK, 1) * JACOBIAN_BLOCK, JACOBIAN_BLOCK), N]
    return [u[a:b] for a, b in itertools.pairwise(edges)]
