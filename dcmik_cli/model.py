"""The recurrent forward model (docs/design.md §5): joint values ``q`` in, pose estimate (9) out.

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
matmul before the loop; the first step, whose states are all zero, skips the recurrent terms. For
the gated cells the fused path (:class:`_FusedGated`, and :meth:`PoseModel.jacobian`) works
feature-major (batch last, so a gate broadcast over its block's cells is a leading-axis broadcast
over contiguous memory), keeps each layer's state as one tensor written in place into per-step
buffers, applies the peephole and gate-to-gate weights as block-diagonal matmuls, saves the local
derivatives once per step, and replaces autograd with a hand-written backpropagation through time:
the step loop carries only the recurrent gradients and every weight gradient is one reduction over
all steps afterwards. On CPU the step itself (forward, backward, tangents) is a compiled kernel
where one can be built (:mod:`dcmik_cli.fastcell`: a few loops over these buffers instead of ~15
operators, the local derivatives recomputed in the backward instead of stored); the pure-torch steps
below are the fallback and the kernels' reference. The autograd path stays available as
:meth:`PoseModel.core_autograd` (any order of derivatives, ``torch.func``); both give the same
outputs on the same weights (tested).

:meth:`PoseModel.jacobian` gives ``∂ pose / ∂q (N, 9, dof)`` from one forward pass: the nine output
rows as one batched reverse sweep over the saved states, or, for short arms, the ``dof`` input
directions as forward-mode tangents (:meth:`PoseModel.jacobian_mode` picks by a measured rule).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, NamedTuple

import torch
from torch import Tensor, nn

from dcmik_cli.errors import DcmikError, FieldError
from dcmik_cli.limits import MAX_BLOCKS, MAX_CELLS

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
            raise FieldError("cell", f"{self.cell!r} is unknown; use one of {', '.join(CELLS)}")
        for name, most in (("blocks", MAX_BLOCKS), ("cells", MAX_CELLS), ("step_width", 100)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise FieldError(name, f"must be a positive integer, got {value!r}")
            if value > most:
                raise FieldError(name, f"is {value:,}, more than the {most:,} dcmik accepts")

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


# --- the fused network: feature-major buffers, recurrent links as block-diagonal matmuls ------------
#
# Layout: every per-step tensor is feature-major, ``(features..., K, N)`` with the batch ``N`` last
# and ``K`` the output seeds (backward) or tangent directions (forward mode; 1 in the forward pass).
# Any slice along the features (a gate, the cells) is then one contiguous block, and a gate
# broadcast over the cells of its block is a broadcast over a leading axis: on CPU the elementwise
# kernels run 2-3x faster than on the row slices and (N, 1, B) broadcasts of a batch-major layout.
# Per layer and step the whole block state is one tensor ``z_t (C+3, B, 1, N) = [s_t (C) | ι_t φ_t ω_t]``
# written in place into per-step buffers (no cat/stack per step). The peephole and gate-to-gate
# weights are per-block scalars, i.e. block-diagonal matrices: one dense matmul with them
# (``_Links``, built once per call) replaces the broadcast products and short-axis reductions of the
# recurrent terms and is cheaper at the paper's size. Exact zeros add nothing: the result is the sum
# of the written-out equations (tested against them).


class _Links(NamedTuple):
    """The peephole / gate-link weights of a gated layer as dense block-diagonal matrices."""

    rec: Tensor  # (nr·B, kr·B): z_{t-1}[:kr] -> preactivations of the first nr gates (ι, φ[, ω])
    cur: Tensor  # (B, kc·B): z_t[:kc] (s_t, and ι_t, φ_t with gate links) -> ω_t's preactivation
    kr: int  # C + 3 (dcm: s, ι, φ, ω of the previous step) or C (lstm: s only)
    nr: int  # 3 (dcm: ω reads ω_{t-1}) or 2 (lstm)
    kc: int  # C + 2 (dcm) or C (lstm)
    k_cur: Tensor  # (kc, B, 1, 1): the weights of ``cur`` as a broadcastable tensor (backward)


def _links(P: Tensor, V: Tensor | None, B: int) -> _Links:
    """``P (3, C, B)``, ``V (3, 3, B)`` or ``None`` as :class:`_Links`."""
    C = P.shape[1]
    if V is None:
        K_rec, K_cur = P[:2], P[2]  # (2, C, B), (C, B)
    else:
        top = torch.cat([P[:2], V[:2]], 1)  # ι, φ read s_{t-1} and all three gates of t-1: (2, C+3, B)
        bottom = torch.cat([torch.zeros_like(top[:1, : C + 2]), V[2:, 2:]], 1)  # ω reads only ω_{t-1}
        K_rec = torch.cat([top, bottom])  # (3, C+3, B)
        K_cur = torch.cat([P[2], V[2, :2]])  # ω reads s_t, ι_t, φ_t: (C+2, B)
    nr, kr, kc = K_rec.shape[0], K_rec.shape[1], K_cur.shape[0]
    # diag_embed: [i, k, b, b'] = K[i, k, b]·δ(b, b'); rows (i, b), columns (k, b')
    rec = torch.diag_embed(K_rec).permute(0, 2, 1, 3).reshape(nr * B, kr * B)
    cur = torch.diag_embed(K_cur).permute(1, 0, 2).reshape(B, kc * B)
    return _Links(rec, cur, kr, nr, kc, K_cur.view(kc, B, 1, 1))


class _Saved(NamedTuple):
    """Per-layer step buffers of :func:`_gated_forward` (index 0: layer 1, 1: layer 2), ``(n, ...)``."""

    Z: tuple[Tensor, Tensor]  # (n, C+3, B, 1, N): s_t, ι_t, φ_t, ω_t
    CS: tuple[Tensor, Tensor]  # (n, 2, C, B, 1, N): tanh(cell input)_t and s_{t-1} (zero at t = 0)
    TAU: tuple[Tensor, Tensor]  # (n, C, B, 1, N): tanh(s_t)
    H: tuple[Tensor, Tensor]  # (n, H, N): h_t (unit c·B + b)
    # (n, 2C+3, B, 1, N) per layer: ω(1-τ²), σ' of ι φ ω, ι(1-c²); with save only, and after compiled
    # steps only once a pure-torch pass asks for them (:func:`_torch_views`)
    D: list[Tensor | None] | None
    L: tuple[_Links, _Links]
    V: tuple[list[_StepViews], list[_StepViews]]  # per layer and slot: the views the pure-torch steps use
    B: int
    C: int


class _StepViews(NamedTuple):
    """Views of one buffer slot, made once per call (``unbind``/``split``: a few operator calls in all,
    instead of ~40 Python-level slices per step and layer, a measurable part of the step time)."""

    z: Tensor  # (C+3, B, 1, N)
    z_rec: Tensor  # (kr·B, N): what the next step's gates read
    z_cur: Tensor  # (kc·B, N): what this step's ω reads
    s: Tensor  # (C, B, 1, N)
    gif: Tensor  # (2, B, 1, N): ι, φ
    i: Tensor  # (1, B, 1, N)
    f: Tensor  # (1, B, 1, N)
    o: Tensor  # (B, 1, N)
    o1: Tensor  # (1, B, 1, N)
    g: Tensor  # (3, B, 1, N)
    cs: Tensor  # (2, C, B, 1, N)
    c: Tensor  # (C, B, 1, N): tanh(cell input)
    sp: Tensor  # (C, B, 1, N): s_{t-1}
    tau: Tensor  # (C, B, 1, N)
    h: Tensor  # (C, B, 1, N)
    hf: Tensor  # (H, N)
    dq: Tensor | None  # (C, B, 1, N): ω (1 - τ²)
    dsg: Tensor | None  # (3, B, 1, N): σ'
    dsg_if: Tensor | None  # (2, B, 1, N)
    dsg_o: Tensor | None  # (B, 1, N)
    dic: Tensor | None  # (C, B, 1, N): ι (1 - c²)


def _step_views(
    Z: Tensor, CS: Tensor, TAU: Tensor, Hb: Tensor, D: Tensor | None, L: _Links, B: int, C: int
) -> list[_StepViews]:
    n, N = Z.shape[0], Z.shape[-1]
    zf = Z.view(n, -1, N)
    s, i, f, o1 = Z.split([C, 1, 1, 1], 1)
    gates = Z[:, C:]
    cols: list[Any] = [
        Z.unbind(0),
        zf[:, : L.kr * B].unbind(0),
        zf[:, : L.kc * B].unbind(0),
        s.unbind(0),
        gates[:, :2].unbind(0),
        i.unbind(0),
        f.unbind(0),
        Z[:, C + 2].unbind(0),
        o1.unbind(0),
        gates.unbind(0),
        CS.unbind(0),
        CS[:, 0].unbind(0),
        CS[:, 1].unbind(0),
        TAU.unbind(0),
        Hb.view(n, C, B, 1, N).unbind(0),
        Hb.unbind(0),
    ]
    if D is None:
        cols += [[None] * n] * 5
    else:
        dq, dsg, dic = D.split([C, 3, C], 1)
        cols += [dq.unbind(0), dsg.unbind(0), dsg[:, :2].unbind(0), D[:, C + 2].unbind(0), dic.unbind(0)]
    return [_StepViews(*x) for x in zip(*cols, strict=True)]


def _gated_step_into(a: Tensor, t: int, v: _StepViews, vp: _StepViews, L: _Links, B: int, C: int) -> None:
    """One step of a gated layer from ``a = W x_t + b (3B + H, N)`` (changed in place for t > 0),
    written into the slot ``v``; ``vp`` is the previous step's slot."""
    N = a.shape[1]
    a_if, a_o, a_c = a.split([2 * B, B, C * B])
    if t:
        v.sp.copy_(vp.s)
        a[: L.nr * B].addmm_(L.rec, vp.z_rec)  # peepholes and gate links of t-1
    else:
        v.sp.zero_()
    torch.sigmoid(a_if.view(2, B, 1, N), out=v.gif)  # ι, φ
    torch.tanh(a_c.view(C, B, 1, N), out=v.c)
    torch.mul(v.i, v.c, out=v.s)
    if t:
        v.s.addcmul_(v.f, v.sp)
    o_pre = torch.addmm(a_o, L.cur, v.z_cur)  # p_ω·s_t (+ v_ωι ι_t + v_ωφ φ_t)
    torch.sigmoid(o_pre.view(B, 1, N), out=v.o)
    torch.tanh(v.s, out=v.tau)
    torch.mul(v.o1, v.tau, out=v.h)
    if v.dq is not None:  # the local derivatives both derivative passes read, once per step here
        torch.addcmul(v.o1, v.h, v.tau, value=-1.0, out=v.dq)  # ∂h/∂s = ω (1 - τ²)
        torch.addcmul(v.g, v.g, v.g, value=-1.0, out=v.dsg)  # σ' = g (1 - g)
        torch.mul(v.c, v.c, out=v.dic)
        torch.addcmul(v.i, v.i, v.dic, value=-1.0, out=v.dic)  # ∂s/∂(cell input) = ι (1 - c²)


def _fast_ops(x: Tensor) -> Any | None:
    """The compiled step kernels (:mod:`dcmik_cli.fastcell`) where they apply to ``x``: a plain CPU
    tensor (not under ``vmap``) of float32 or float64; else ``None`` (the pure-torch steps)."""
    if x.device.type != "cpu" or x.dtype not in (torch.float32, torch.float64) or not _plain(x):
        return None
    from dcmik_cli import fastcell

    return fastcell.ops()


def _torch_views(S: _Saved, with_derivatives: bool) -> None:
    """Give ``S`` what the pure-torch steps read: the local derivatives (``with_derivatives``, computed
    from the saved states in one batched pass when compiled steps made them) and the step views."""
    B, C = S.B, S.C
    if S.V[0]:
        return
    if with_derivatives:
        _derivatives(S)
    for layer in (0, 1):
        D = None if S.D is None else S.D[layer]
        S.V[layer].extend(_step_views(S.Z[layer], S.CS[layer], S.TAU[layer], S.H[layer], D, S.L[layer], B, C))


def _derivatives(S: _Saved) -> None:
    """Fill ``S.D`` (saved passes only) where compiled steps left it to be computed on demand."""
    assert S.D is not None, "the local derivatives exist only for a saved forward pass"
    for layer in (0, 1):
        if S.D[layer] is None:
            S.D[layer] = _local_derivatives(S.Z[layer], S.CS[layer], S.TAU[layer], S.C)


def _local_derivatives(Z: Tensor, CS: Tensor, TAU: Tensor, C: int) -> Tensor:
    """``D (n, 2C+3, B, 1, N)`` of :class:`_Saved` from the states: ω(1-τ²), σ' = g(1-g), ι(1-c²)."""
    g = Z[:, C:]
    D = torch.empty(Z.shape[0], 2 * C + 3, *Z.shape[2:], dtype=Z.dtype, device=Z.device)
    torch.mul(g[:, 2:3], 1 - TAU * TAU, out=D[:, :C])
    torch.mul(g, 1 - g, out=D[:, C : C + 3])
    torch.mul(g[:, :1], 1 - CS[:, 0] * CS[:, 0], out=D[:, C + 3 :])
    return D


def _gated_forward(u: Tensor, params: tuple[Tensor | None, ...], B: int, C: int, save: bool) -> tuple[Tensor, _Saved]:
    """The whole two-layer gated network on normalised inputs ``u (N, T, w)``, without autograd.

    Returns the normalised output ``(N, 9)`` and the step buffers: all ``T`` steps with ``save``
    (what the backward and tangent passes read), else two alternating slots.
    """
    W1, b1, P1, V1, W2, b2, P2, V2, Wo, bo = params
    assert W1 is not None and b1 is not None and P1 is not None and W2 is not None and b2 is not None
    assert P2 is not None and Wo is not None and bo is not None
    N, T, w = u.shape
    n = T if save else min(T, 2)
    kw: dict[str, Any] = {"dtype": u.dtype, "device": u.device}
    fast = _fast_ops(u)
    S = _Saved(
        Z=(torch.empty(n, C + 3, B, 1, N, **kw), torch.empty(n, C + 3, B, 1, N, **kw)),
        CS=(torch.empty(n, 2, C, B, 1, N, **kw), torch.empty(n, 2, C, B, 1, N, **kw)),
        TAU=(torch.empty(n, C, B, 1, N, **kw), torch.empty(n, C, B, 1, N, **kw)),
        H=(torch.empty(n, B * C, N, **kw), torch.empty(n, B * C, N, **kw)),
        D=[None, None] if save else None,
        L=(_links(P1, V1, B), _links(P2, V2, B)),
        V=([], []),
        B=B,
        C=C,
    )
    if fast is None:
        _torch_views(S, with_derivatives=save)
    V1s, V2s = S.V
    # layer 1's step-input part and bias for every step in one batched matmul: (T, 3B + H, N)
    base1 = torch.baddbmm(b1.view(1, -1, 1), W1[:w].t().expand(T, -1, -1), u.permute(1, 2, 0))
    W1h_t, W2_t, b2c = W1[w:].t(), W2.t(), b2.view(-1, 1)
    for t in range(T):
        i, p = t % n, (t - 1) % n
        a1 = base1[t] if t == 0 else torch.addmm(base1[t], W1h_t, S.H[1][p])
        if fast is None:
            _gated_step_into(a1, t, V1s[i], V1s[p], S.L[0], B, C)
            _gated_step_into(torch.addmm(b2c, W2_t, V1s[i].hf), t, V2s[i], V2s[p], S.L[1], B, C)
            continue
        Z1, Z2 = S.Z
        fast.step_forward(a1, Z1[p] if t else None, Z1[i], S.CS[0][i], S.TAU[0][i], S.H[0][i], P1, V1)
        a2 = torch.addmm(b2c, W2_t, S.H[0][i])
        fast.step_forward(a2, Z2[p] if t else None, Z2[i], S.CS[1][i], S.TAU[1][i], S.H[1][i], P2, V2)
    y = torch.addmm(bo.view(-1, 1), Wo, S.H[1][(T - 1) % n]).t()
    return y, S


def _gated_step_grad(
    dh: Tensor, dz: Tensor | None, t: int, S: _Saved, layer: int, B: int, C: int, out: Tensor | None = None
) -> tuple[Tensor, Tensor | None]:
    """Backward of one gated step for ``K`` output seeds at once (``K = 1`` for training).

    ``dh (H, K, N)``: gradient reaching ``h_t`` from outside the layer; ``dz (kr, B, K, N)``: the
    gradient reaching ``z_t`` from step ``t+1`` (``None`` at the last step). Returns ``da (3B+H, K, N)``
    (w.r.t. ``W x_t + b``; written into ``out`` when given) and the gradient reaching ``z_{t-1}``
    (``None`` at t = 0). Without ``out`` it writes only into its own fresh results (``torch.func``
    may run it under ``vmap``, where ``out=`` into other tensors is not allowed).
    """
    K, N = dh.shape[1:]
    L = S.L[layer]
    v = S.V[layer][t]
    assert v.dq is not None and v.dsg_o is not None and v.dsg_if is not None and v.dic is not None
    dh = dh.view(C, B, K, N)
    do = (dh * v.tau).sum(0)
    if dz is not None and L.nr == 3:
        do = do + dz[C + 2]
    if out is None:
        do_pre = do * v.dsg_o  # (B, K, N)
    else:
        out_if, out_o, out_c = out.split([2 * B, B, C * B])
        do_pre = torch.mul(do, v.dsg_o, out=out_o.view(B, K, N))
    # gradient reaching [s_t | ι_t φ_t] through ω_t's links, plus what step t+1 sends there
    dzc = L.k_cur * do_pre if dz is None else torch.addcmul(dz[: L.kc], L.k_cur, do_pre)  # (kc, B, K, N)
    ds = torch.addcmul(dzc[:C], dh, v.dq)  # + dh ω (1 - τ²)
    dif = (ds * v.cs).sum(1)  # through s_t = ι c + φ s_{t-1}: (2, B, K, N)
    if L.nr == 3:
        dif = dif + dzc[C:]
    if out is None:
        dif_pre = dif * v.dsg_if
        dc_pre = ds * v.dic
        da = torch.cat([dif_pre.reshape(2 * B, K, N), do_pre, dc_pre.reshape(C * B, K, N)])
    else:
        da = out
        torch.mul(dif, v.dsg_if, out=out_if.view(2, B, K, N))
        torch.mul(ds, v.dic, out=out_c.view(C, B, K, N))
    if t == 0:
        return da, None
    dz_prev = (L.rec.t() @ da[: L.nr * B].reshape(L.nr * B, K * N)).view(L.kr, B, K, N)
    dz_prev[:C].addcmul_(ds, v.f)  # s_{t-1} -> s_t through φ_t
    return da, dz_prev


def _plain(x: Tensor) -> bool:
    """Whether ``x`` is an ordinary CPU/CUDA tensor (not a ``vmap`` batched one, which refuses ``out=``)."""
    keys = torch._C._dispatch_keys(x)
    K = torch._C.DispatchKey
    return (keys.has(K.CPU) or keys.has(K.CUDA)) and not keys.has(K.FuncTorchBatched)


def _gated_bptt(
    u: Tensor, params: tuple[Tensor | None, ...], S: _Saved, dh2: Tensor, B: int, C: int, keep_da: bool
) -> list[Tensor]:
    """Back-propagation through time from ``dh2 (H, K, N)``, the gradient at layer 2's last output.

    ``keep_da``: returns the per-step preactivation gradients of both layers (for the weight
    gradients): ``[DA1, DA2]`` of shape ``(T, 3B+H, K, N)``, or under ``vmap`` the steps interleaved
    ``[da1_T-1, da2_T-1, da1_T-2, ...]``; otherwise only the input gradients ``(w, K·N)`` per step,
    in reverse step order (the Jacobian: nothing else kept).
    """
    W1, W2 = params[0], params[4]
    assert W1 is not None and W2 is not None
    K, N = dh2.shape[1:]
    T, w = u.shape[1], u.shape[2]
    G = W1.shape[1]
    W1h, W1x = W1[w:], W1[:w]
    out: list[Tensor] = []
    dz1 = dz2 = None
    # Outside vmap, every step's da goes straight into one buffer (no cat per step, no stack after).
    bufs = None
    if _plain(dh2):
        kw: dict[str, Any] = {"dtype": dh2.dtype, "device": dh2.device}
        n = T if keep_da else 1
        bufs = (torch.empty(n, G, K, N, **kw), torch.empty(n, G, K, N, **kw))
        if keep_da:
            out += [bufs[0], bufs[1]]
    fast = _fast_ops(dh2) if not S.V[0] else None  # compiled steps read the states, not the step views
    if fast is None:
        _torch_views(S, with_derivatives=True)
    else:
        assert bufs is not None
        kr = [S.L[layer].kr for layer in (0, 1)]
        # two slots per layer for the gradient reaching z_{t-1}: one is read while the other is written
        DZ = [torch.empty(2, kr[layer], B, K, N, dtype=dh2.dtype, device=dh2.device) for layer in (0, 1)]
        P = (params[2], params[6])
        V = (params[3], params[7])
    for t in range(T - 1, -1, -1):
        i = t if keep_da else 0
        if fast is not None:
            da2, da1 = bufs[1][i], bufs[0][i]
            dz2_prev = DZ[1][t % 2] if t else None
            fast.step_backward(dh2, dz2, S.Z[1][t], S.CS[1][t], S.TAU[1][t], P[1], V[1], da2, dz2_prev)
            dh1 = (W2 @ da2.view(G, K * N)).view(-1, K, N)
            dz1_prev = DZ[0][t % 2] if t else None
            fast.step_backward(dh1, dz1, S.Z[0][t], S.CS[0][t], S.TAU[0][t], P[0], V[0], da1, dz1_prev)
            dz1, dz2 = dz1_prev, dz2_prev
        else:
            da2, dz2 = _gated_step_grad(dh2, dz2, t, S, 1, B, C, None if bufs is None else bufs[1][i])
            dh1 = (W2 @ da2.view(G, K * N)).view(-1, K, N)
            da1, dz1 = _gated_step_grad(dh1, dz1, t, S, 0, B, C, None if bufs is None else bufs[0][i])
        if not keep_da:
            out.append(W1x @ da1.view(G, K * N))
        elif bufs is None:
            out += [da1, da2]
        if t:
            dh2 = (W1h @ da1.view(G, K * N)).view(-1, K, N)
    return out


def _link_grads(DA: Tensor, Z: Tensor, L: _Links, B: int, C: int) -> tuple[Tensor, Tensor | None]:
    """``(dP (3, C, B), dV (3, 3, B) or None)`` from ``DA (T, 3B+H, N)`` and ``Z (T, C+3, B, 1, N)``."""
    T, N = DA.shape[0], DA.shape[-1]
    DG = DA[:, : 3 * B].reshape(T, 3, B, N)
    Zs = Z.reshape(T, C + 3, B, N)

    def per_block(x: Tensor) -> Tensor:  # (T', k, B, N) -> (B, k, T'·N)
        return x.permute(2, 1, 0, 3).reshape(B, x.shape[1], -1)

    if T > 1:  # gates of step t read z_{t-1}: one small matmul per block
        d_rec = torch.bmm(per_block(DG[1:, : L.nr]), per_block(Zs[:-1, : L.kr]).transpose(1, 2)).permute(1, 2, 0)
    else:
        d_rec = torch.zeros(L.nr, L.kr, B, dtype=DA.dtype, device=DA.device)
    d_cur = torch.bmm(per_block(DG[:, 2:]), per_block(Zs[:, : L.kc]).transpose(1, 2))[:, 0].t()  # ω reads z_t
    dP = torch.cat([d_rec[:2, :C], d_cur[:C].unsqueeze(0)])
    if L.nr == 2:
        return dP, None
    dV = torch.cat([d_rec[:2, C:], torch.cat([d_cur[C:], d_rec[2, C + 2 :]]).unsqueeze(0)])
    return dP, dV


def _gated_tangent_step(
    da: Tensor, dzp: Tensor | None, t: int, S: _Saved, layer: int, B: int, C: int
) -> tuple[Tensor, Tensor]:
    """Forward-mode derivative of one gated step for ``A`` tangent directions at once.

    ``da (3B+H, A, N)``: tangents of ``W x_t + b`` (changed in place); ``dzp (C+3, B, Ap, N)``:
    tangents of ``z_{t-1}`` for the first ``Ap <= A`` directions (the others enter at this step:
    zero state tangent), ``None`` at t = 0. Returns the tangents of ``z_t (C+3, B, A, N)`` and
    ``h_t (H, A, N)``.
    """
    G, A, N = da.shape
    L = S.L[layer]
    z, cs, tau = S.Z[layer][t], S.CS[layer][t], S.TAU[layer][t]
    if dzp is not None:
        Ap = dzp.shape[2]
        da.view(G, A * N)[: L.nr * B, : Ap * N].addmm_(L.rec, dzp.view(-1, Ap * N)[: L.kr * B])
    assert S.D is not None and S.D[layer] is not None
    d = S.D[layer][t]
    c = cs[0]
    dz = torch.empty(C + 3, B, A, N, dtype=da.dtype, device=da.device)
    torch.mul(da[: 2 * B].view(2, B, A, N), d[C : C + 2], out=dz[C : C + 2])  # dι, dφ
    ds = dz[:C]
    torch.mul(da[3 * B :].view(C, B, A, N), d[C + 3 :], out=ds)  # ι (1 - c²) d(cell input)
    ds.addcmul_(dz[C : C + 1], c)  # + dι c
    if dzp is not None:
        ds.addcmul_(dz[C + 1 : C + 2], cs[1])  # dφ s_{t-1}
        ds[:, :, : dzp.shape[2]].addcmul_(z[C + 1 : C + 2], dzp[:C])  # φ ds_{t-1}
    o_pre = torch.addmm(da[2 * B : 3 * B].view(B, A * N), L.cur, dz.view(-1, A * N)[: L.kc * B])
    torch.mul(o_pre.view(B, A, N), d[C + 2], out=dz[C + 2])
    dh = dz[C + 2 :] * tau
    dh.addcmul_(d[:C], ds)  # + ω (1 - τ²) ds
    return dz, dh.view(B * C, A, N)


def _gated_tangents(u: Tensor, params: tuple[Tensor | None, ...], S: _Saved, inv_std: Tensor, B: int, C: int) -> Tensor:
    """``d y_normalised / d q (9, D, N)`` for all ``D = T·w`` joint values, forward mode.

    Direction ``j`` (joint value ``j``, step ``j // w``) enters at its own step, so step ``t`` carries
    only the ``(t+1)·w`` directions that can have reached it: ``(D + w)/2`` on average, not ``D``.
    """
    W1, W2, Wo = params[0], params[4], params[8]
    assert W1 is not None and W2 is not None and Wo is not None
    N, T, w = u.shape
    G = W1.shape[1]
    W1h_t, W2_t = W1[w:].t(), W2.t()
    fast = _fast_ops(u)
    if fast is None:
        _derivatives(S)

    def step(da: Tensor, dzp: Tensor | None, t: int, layer: int) -> tuple[Tensor, Tensor]:
        if fast is None:
            return _gated_tangent_step(da, dzp, t, S, layer, B, C)
        A, N_ = da.shape[1:]
        dz = torch.empty(C + 3, B, A, N_, dtype=da.dtype, device=da.device)
        dh = torch.empty(B * C, A, N_, dtype=da.dtype, device=da.device)
        P, V = params[2 + 4 * layer], params[3 + 4 * layer]
        fast.step_tangent(da, dzp, S.Z[layer][t], S.CS[layer][t], S.TAU[layer][t], P, V, dz, dh)
        return dz, dh

    fresh = (W1[:w] * inv_std.unsqueeze(1)).t().unsqueeze(2).expand(G, w, N)  # d a1 / d q_j at j's step
    dh2: Tensor | None = None
    dz1 = dz2 = None
    for t in range(T):
        if dh2 is None:
            da1 = fresh.contiguous()
        else:
            Ap = dh2.shape[1]
            da1 = torch.cat([(W1h_t @ dh2.view(-1, Ap * N)).view(G, Ap, N), fresh], 1)
        A = da1.shape[1]
        dz1, dh1 = step(da1, dz1, t, 0)
        da2 = (W2_t @ dh1.view(-1, A * N)).view(G, A, N)
        dz2, dh2 = step(da2, dz2, t, 1)
    assert dh2 is not None
    return (Wo @ dh2.view(dh2.shape[0], -1)).view(POSE_DIM, -1, N)


class _FusedGated(torch.autograd.Function):
    """The gated network with a hand-written backpropagation through time.

    Autograd would record ~40 small operations per step and reduce the weight gradients inside the
    step loop; here the loop only carries the recurrent gradients and every weight gradient is one
    batched reduction over all steps afterwards. First-order only.
    """

    @staticmethod
    def forward(ctx: Any, u: Tensor, B: int, C: int, *params: Tensor | None) -> Tensor:
        y, saved = _gated_forward(u, params, B, C, save=True)
        ctx.B, ctx.C, ctx.keep = B, C, saved  # intermediates (made here, without autograd history)
        ctx.save_for_backward(u, *params)  # inputs: version-checked against in-place changes
        return y

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, dy: Tensor) -> tuple[Tensor | None, ...]:
        u, W1, b1, P1, V1, W2, b2, P2, V2, Wo, bo = ctx.saved_tensors
        params = (W1, b1, P1, V1, W2, b2, P2, V2, Wo, bo)
        B, C, S = ctx.B, ctx.C, ctx.keep
        N, T, w = u.shape
        need = ctx.needs_input_grad  # (u, B, C, W1, b1, P1, V1, W2, b2, P2, V2, Wo, bo)
        das = _gated_bptt(u, params, S, (Wo.t() @ dy.t()).unsqueeze(1), B, C, keep_da=True)
        G = W1.shape[1]
        if len(das) > 2:  # under vmap: the steps one by one, last first
            das = [torch.stack(das[-2::-2]), torch.stack(das[::-2])]
        DA1, DA2 = das[0].view(T, G, N), das[1].view(T, G, N)
        grads: list[Tensor | None] = [None] * 13
        if need[0]:
            grads[0] = (W1[:w] @ DA1).permute(2, 0, 1)  # (N, T, w)
        if any(need[3:]):
            H1, H2 = S.H
            dW1x = torch.bmm(u.permute(1, 2, 0), DA1.transpose(1, 2)).sum(0)
            # layer 2's output is read by layer 1 at steps 1..T-1
            dW1h = torch.bmm(H2[:-1], DA1[1:].transpose(1, 2)).sum(0) if T > 1 else torch.zeros_like(W1[w:])
            # (no in-place writes into fresh tensors: torch.func may run this under vmap)
            grads[3], grads[4] = torch.cat([dW1x, dW1h]), DA1.sum((0, 2))
            grads[7] = torch.bmm(H1, DA2.transpose(1, 2)).sum(0)
            grads[8] = DA2.sum((0, 2))
            for layer, DA in enumerate((DA1, DA2)):
                grads[5 + 4 * layer], grads[6 + 4 * layer] = _link_grads(DA, S.Z[layer], S.L[layer], B, C)
            grads[11] = dy.t() @ H2[-1].t()
            grads[12] = dy.sum(0)
        return tuple(g if n else None for g, n in zip(grads, need, strict=True))


# --- the plain tanh network (--cell rnn): forward, reverse and forward-mode Jacobian ---------------


def _rnn_forward(u: Tensor, params: tuple[Tensor, ...]) -> tuple[Tensor, Tensor, Tensor]:
    """``(y_normalised (N, 9), H1 (T, N, H), H2 (T, N, H))`` of the rnn on ``u (N, T, w)``."""
    W1, b1, W2, b2, Wo, bo = params
    N, T, w = u.shape
    base1 = torch.addmm(b1, u.transpose(0, 1).reshape(T * N, w), W1[:w]).view(T, N, -1)
    H1 = torch.empty(T, N, W1.shape[1], dtype=u.dtype, device=u.device)
    H2 = torch.empty_like(H1)
    for t in range(T):
        a1 = base1[t] if t == 0 else torch.addmm(base1[t], H2[t - 1], W1[w:])
        torch.tanh(a1, out=H1[t])
        torch.tanh(torch.addmm(b2, H1[t], W2), out=H2[t])
    return torch.addmm(bo, H2[-1], Wo.t()), H1, H2


def _rnn_input_grads(params: tuple[Tensor, ...], H1: Tensor, H2: Tensor, dh2: Tensor, w: int) -> Tensor:
    """Reverse mode: ``du (T, K, N, w)`` for the seeds ``dh2 (K, N, H)`` at layer 2's last output."""
    W1, _, W2, _, _, _ = params
    T = H1.shape[0]
    K, N, Hd = dh2.shape
    dus = []
    for t in range(T - 1, -1, -1):
        da2 = dh2 - dh2 * H2[t] * H2[t]  # tanh' = 1 - h²
        dh1 = (da2.reshape(K * N, Hd) @ W2.t()).view(K, N, Hd)
        da1 = (dh1 - dh1 * H1[t] * H1[t]).reshape(K * N, Hd)
        dus.append((da1 @ W1[:w].t()).view(K, N, w))
        if t:
            dh2 = (da1 @ W1[w:].t()).view(K, N, Hd)
    return torch.stack(dus[::-1])


def _rnn_tangents(params: tuple[Tensor, ...], H1: Tensor, H2: Tensor, inv_std: Tensor, w: int) -> Tensor:
    """Forward mode: ``d y_normalised / d q (D, N, 9)``, directions entering at their own step."""
    W1, _, W2, _, Wo, _ = params
    T, N, Hd = H1.shape
    fresh = (W1[:w] * inv_std.unsqueeze(1)).unsqueeze(1).expand(w, N, Hd)
    dh2: Tensor | None = None
    for t in range(T):
        da1 = fresh if dh2 is None else torch.cat([(dh2.reshape(-1, Hd) @ W1[w:]).view(-1, N, Hd), fresh])
        dh1 = da1 - da1 * H1[t] * H1[t]
        da2 = (dh1.reshape(-1, Hd) @ W2).view(-1, N, Hd)
        dh2 = da2 - da2 * H2[t] * H2[t]
    assert dh2 is not None
    return (dh2.reshape(-1, Hd) @ Wo.t()).view(-1, N, POSE_DIM)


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

    # --- the Jacobian ---------------------------------------------------------------------------------
    def _fused_params(self) -> tuple[Tensor | None, ...]:
        L1, L2 = self.layer1, self.layer2
        if self.config.cell == "rnn":
            return (L1.weight, L1.bias, L2.weight, L2.bias, self.out.weight, self.out.bias)
        return (L1.weight, L1.bias, L1.peep, L1.v, L2.weight, L2.bias, L2.peep, L2.v, self.out.weight, self.out.bias)

    def jacobian_mode(self, dof: int) -> str:
        """The cheaper way to a Jacobian of ``dof`` joint values: ``"forward"`` or ``"reverse"``.

        Reverse mode costs nine seeds through every step; forward mode carries, at step ``t``, the
        ``(t+1)·w`` directions that have entered by then: ``(dof + w)/2`` on average. Measured on CPU
        (paper width 24x3, 500 rows, 1 thread, float32):

        - compiled steps (:mod:`dcmik_cli.fastcell`): a direction-step costs about a seed-step, so
          forward mode wins while ``dof + w <= 18`` (forward/reverse ms: w 1: dof 7 26/49, dof 16
          108/110, dof 18 131/119; w 3: dof 15 32/34, dof 18 43/39);
        - pure-torch steps: a direction-step costs about 0.75 of a seed-step, forward while
          ``dof + w < 24`` (dof 7 w 1: 56/130; dof 20 w 1: 340/415; dof 24 w 1: 472/452; dof 21 w 3:
          116/128).
        """
        limit = 18 if _fast_ops(self.out.weight.detach()) is not None else 23
        return "forward" if dof + self.config.step_width <= limit else "reverse"

    def jacobian(self, q: Tensor, mode: str = "auto") -> tuple[Tensor, Tensor]:
        """``(y (N, 9), J (N, 9, dof))``: the pose in real units and ``∂ forward(q) / ∂q`` at ``q (N, dof)``.

        One forward pass without autograd, then either all nine output rows in one batched reverse
        sweep over the saved states (``mode="reverse"``, no weight gradients) or all ``dof`` input
        directions as forward-mode tangents (``"forward"``); ``"auto"`` picks
        :meth:`jacobian_mode`. The normalisation is included. ``q`` is cast to the model's dtype and
        both results are in it; no autograd graph is kept. All cells, any device.
        """
        if q.ndim != 2:
            raise DcmikError(f"jacobian expects joint vectors (N, dof), got shape {tuple(q.shape)}")
        if mode == "auto":
            mode = self.jacobian_mode(q.shape[1])
        if mode not in ("forward", "reverse"):
            raise DcmikError(f"unknown jacobian mode {mode!r}; use auto, forward or reverse")
        dtype = self.out.weight.dtype
        with torch.no_grad():
            u = self.normalise_input(q.to(dtype))
            N, T, w = u.shape
            inv_std = 1.0 / self.in_std
            params = self._fused_params()
            Wo = self.out.weight
            if self.config.cell == "rnn":
                yn, H1, H2 = _rnn_forward(u, params)  # type: ignore[arg-type]
            else:
                yn, saved = _gated_forward(u, params, self.config.blocks, self.config.cells, save=True)
            seeds = self.out_std.unsqueeze(1) * Wo  # (9, H): d y_k / d h2_{T-1}, the same for every row
            if self.config.cell == "rnn":
                if mode == "reverse":
                    du = _rnn_input_grads(params, H1, H2, seeds.unsqueeze(1).expand(-1, N, -1), w)  # type: ignore[arg-type]
                    J = du.permute(2, 1, 0, 3).reshape(N, POSE_DIM, T * w) * inv_std.repeat(T)
                else:
                    dY = _rnn_tangents(params, H1, H2, inv_std, w)  # type: ignore[arg-type]  # (D, N, 9)
                    J = dY.permute(1, 2, 0) * self.out_std.unsqueeze(1)
            elif mode == "reverse":
                dh2 = seeds.t().unsqueeze(2).expand(-1, -1, N).contiguous()  # (H, 9, N)
                dus = _gated_bptt(u, params, saved, dh2, self.config.blocks, self.config.cells, keep_da=False)
                du = torch.stack(dus[::-1]).view(T, w, POSE_DIM, N)
                J = du.permute(3, 2, 0, 1).reshape(N, POSE_DIM, T * w) * inv_std.repeat(T)
            else:
                dY = _gated_tangents(u, params, saved, inv_std, self.config.blocks, self.config.cells)  # (9, D, N)
                J = dY.permute(2, 0, 1) * self.out_std.unsqueeze(1)
            return self.denormalise_output(yn), J.contiguous()

    def parameter_count(self) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad)
