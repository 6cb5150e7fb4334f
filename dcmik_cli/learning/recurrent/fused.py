"""The fused engine of the gated cells (``dcm``, ``lstm``): the two-layer network without autograd.

Contract: :func:`gated_forward` runs the whole network of :mod:`dcmik_cli.learning.recurrent.gated` on
normalised step inputs ``u (N, T, w)`` from the parameter tuple ``(W1, b1, P1, V1, W2, b2, P2, V2,
Wo, bo)`` (``V`` ``None`` for the LSTM) and saves what the derivative passes read;
:func:`gated_bptt` is the reverse sweep (weight gradients for training, input gradients for the
Jacobian), :func:`gated_tangents` the forward-mode sweep, and :class:`FusedGated` the autograd
function training calls. The results equal the written-out equations (tested against them and
against the autograd path, :meth:`dcmik_cli.learning.model.PoseModel.core_autograd`).

Speed (the step loop is the hot path of training and of the solvers): all blocks and gates of a
layer are one ``addmm`` per step; layer 1's step-input part is computed for all steps in one matmul
before the loop; the first step, whose states are all zero, skips the recurrent terms. The engine
works feature-major (batch last, so a gate broadcast over its block's cells is a leading-axis
broadcast over contiguous memory), keeps each layer's state as one tensor written in place into
per-step buffers, applies the peephole and gate-to-gate weights as block-diagonal matmuls, saves the
local derivatives once per step, and replaces autograd with a hand-written backpropagation through
time: the step loop carries only the recurrent gradients and every weight gradient is one reduction
over all steps afterwards. On CPU the step itself (forward, backward, tangents) is a compiled kernel
where one can be built (:mod:`dcmik_cli.kernels.fastcell`: a few loops over these buffers instead of ~15
operators, the local derivatives recomputed in the backward instead of stored); the pure-torch steps
here are the fallback and the kernels' reference.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch
from torch import Tensor

from dcmik_cli.geometry.kinematics import POSE_DIM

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
    """Per-layer step buffers of :func:`gated_forward` (index 0: layer 1, 1: layer 2), ``(n, ...)``."""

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


def fast_ops(x: Tensor) -> Any | None:
    """The compiled step kernels (:mod:`dcmik_cli.kernels.fastcell`) where they apply to ``x``: a plain CPU
    tensor (not under ``vmap``) of float32 or float64; else ``None`` (the pure-torch steps)."""
    if x.device.type != "cpu" or x.dtype not in (torch.float32, torch.float64) or not plain(x):
        return None
    from dcmik_cli.kernels import fastcell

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


def gated_forward(u: Tensor, params: tuple[Tensor | None, ...], B: int, C: int, save: bool) -> tuple[Tensor, _Saved]:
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
    fast = fast_ops(u)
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


def plain(x: Tensor) -> bool:
    """Whether ``x`` is an ordinary CPU/CUDA tensor (not a ``vmap`` batched one, which refuses ``out=``)."""
    keys = torch._C._dispatch_keys(x)
    K = torch._C.DispatchKey
    return (keys.has(K.CPU) or keys.has(K.CUDA)) and not keys.has(K.FuncTorchBatched)


def gated_bptt(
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
    if plain(dh2):
        kw: dict[str, Any] = {"dtype": dh2.dtype, "device": dh2.device}
        n = T if keep_da else 1
        bufs = (torch.empty(n, G, K, N, **kw), torch.empty(n, G, K, N, **kw))
        if keep_da:
            out += [bufs[0], bufs[1]]
    fast = fast_ops(dh2) if not S.V[0] else None  # compiled steps read the states, not the step views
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


def gated_tangents(u: Tensor, params: tuple[Tensor | None, ...], S: _Saved, inv_std: Tensor, B: int, C: int) -> Tensor:
    """``d y_normalised / d q (9, D, N)`` for all ``D = T·w`` joint values, forward mode.

    Direction ``j`` (joint value ``j``, step ``j // w``) enters at its own step, so step ``t`` carries
    only the ``(t+1)·w`` directions that can have reached it: ``(D + w)/2`` on average, not ``D``.
    """
    W1, W2, Wo = params[0], params[4], params[8]
    assert W1 is not None and W2 is not None and Wo is not None
    N, T, w = u.shape
    G = W1.shape[1]
    W1h_t, W2_t = W1[w:].t(), W2.t()
    fast = fast_ops(u)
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


class FusedGated(torch.autograd.Function):
    """The gated network with a hand-written backpropagation through time.

    Autograd would record ~40 small operations per step and reduce the weight gradients inside the
    step loop; here the loop only carries the recurrent gradients and every weight gradient is one
    batched reduction over all steps afterwards. First-order only.
    """

    @staticmethod
    def forward(ctx: Any, u: Tensor, B: int, C: int, *params: Tensor | None) -> Tensor:
        y, saved = gated_forward(u, params, B, C, save=True)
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
        das = gated_bptt(u, params, S, (Wo.t() @ dy.t()).unsqueeze(1), B, C, keep_da=True)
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
