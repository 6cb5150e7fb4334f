"""The forward model (docs/design.md §5): the DCM equations, gradients, LSTM/RNN variants, sizes."""

from __future__ import annotations

import pytest
import torch

from dcmik_cli.errors import DcmikError
from dcmik_cli.learning.model import ModelConfig, PoseModel, parameter_count

# --- a hand-written reference of docs/design.md §5, one block and one sample at a time ----------------------


def _sig(x: torch.Tensor) -> torch.Tensor:
    return 1.0 / (1.0 + torch.exp(-x))


def ref_block_layer(layer, x, s_prev, g_prev, dcm: bool):
    """One step of a layer of DCM (or LSTM) blocks for one sample, written out block by block.

    ``x (in,)``; ``s_prev[b][c]`` and ``g_prev[b] = (ι, φ, ω)`` of the previous step. Weight layout
    (model.py): columns ι = b, φ = B + b, ω = 2B + b, cell c = 3B + c·B + b; ``peep[k, c, b]``,
    ``v[i, j, b]`` (gate j -> gate i).
    """
    W, bias, P = layer.weight, layer.bias, layer.peep
    C, B = P.shape[1], P.shape[2]
    h = torch.zeros(B * C, dtype=x.dtype)
    s_new, g_new = [], []
    for b in range(B):
        ip, fp, op = g_prev[b]
        v = layer.v[:, :, b] if dcm else torch.zeros(3, 3, dtype=x.dtype)
        sp = s_prev[b]
        peep_i = sum(P[0, c, b] * sp[c] for c in range(C))
        peep_f = sum(P[1, c, b] * sp[c] for c in range(C))
        i_t = _sig(W[:, b] @ x + peep_i + v[0, 0] * ip + v[0, 1] * fp + v[0, 2] * op + bias[b])
        f_t = _sig(W[:, B + b] @ x + peep_f + v[1, 0] * ip + v[1, 1] * fp + v[1, 2] * op + bias[B + b])
        s_t = []
        for c in range(C):
            col = 3 * B + c * B + b
            s_t.append(f_t * sp[c] + i_t * torch.tanh(W[:, col] @ x + bias[col]))
        peep_o = sum(P[2, c, b] * s_t[c] for c in range(C))
        o_t = _sig(W[:, 2 * B + b] @ x + peep_o + v[2, 0] * i_t + v[2, 1] * f_t + v[2, 2] * op + bias[2 * B + b])
        for c in range(C):
            h[c * B + b] = o_t * torch.tanh(s_t[c])
        s_new.append(s_t)
        g_new.append((i_t, f_t, o_t))
    return h, s_new, g_new


def ref_model(model: PoseModel, u: torch.Tensor) -> torch.Tensor:
    """The whole network on normalised inputs ``u (N, T, w)``, sample by sample, step by step."""
    cfg = model.config
    B, C, H = cfg.blocks, cfg.cells, cfg.hidden
    dcm = cfg.cell == "dcm"
    outs = []
    for n in range(u.shape[0]):
        zero_s = [[torch.zeros((), dtype=u.dtype)] * C for _ in range(B)]
        zero_g = [(torch.zeros((), dtype=u.dtype),) * 3 for _ in range(B)]
        s1, g1, s2, g2 = zero_s, zero_g, zero_s, zero_g
        h2 = torch.zeros(H, dtype=u.dtype)  # layer 2's output of the previous step; zero at the start
        for t in range(u.shape[1]):
            x1 = torch.cat([u[n, t], h2])  # layer 1 reads the step input and layer 2's previous output
            h1, s1, g1 = ref_block_layer(model.layer1, x1, s1, g1, dcm)
            h2, s2, g2 = ref_block_layer(model.layer2, h1, s2, g2, dcm)  # layer 2 reads layer 1, now
        outs.append(model.out.weight @ h2 + model.out.bias)
    return torch.stack(outs)


def tiny(cell: str = "dcm", seed: int = 0, **kw) -> PoseModel:
    torch.manual_seed(seed)
    cfg = ModelConfig(
        cell=cell, blocks=kw.get("blocks", 2), cells=kw.get("cells", 3), step_width=kw.get("step_width", 3)
    )
    model = PoseModel(cfg).double()
    with torch.no_grad():  # non-trivial values everywhere, the gate links and peepholes included
        for p in model.parameters():
            p.uniform_(-0.8, 0.8)
    return model


@pytest.mark.parametrize("cell", ["dcm", "lstm"])
@pytest.mark.parametrize("path", ["fused", "autograd"])
def test_gated_model_matches_hand_written_equations(cell: str, path: str) -> None:
    model = tiny(cell)
    u = torch.randn(3, 4, 3, dtype=torch.float64)
    expected = ref_model(model, u)
    got = model.core(u) if path == "fused" else model.core_autograd(u)
    torch.testing.assert_close(got, expected, rtol=1e-12, atol=1e-12)


def test_one_step_matches_reference() -> None:
    model = tiny("dcm")
    u = torch.randn(2, 1, 3, dtype=torch.float64)
    torch.testing.assert_close(model.core(u), ref_model(model, u), rtol=1e-12, atol=1e-12)


def test_rnn_matches_reference() -> None:
    model = tiny("rnn")
    u = torch.randn(2, 3, 3, dtype=torch.float64)
    L1, L2 = model.layer1, model.layer2
    h2 = torch.zeros(2, model.config.hidden, dtype=torch.float64)
    for t in range(3):
        h1 = torch.tanh(torch.cat([u[:, t], h2], 1) @ L1.weight + L1.bias)
        h2 = torch.tanh(h1 @ L2.weight + L2.bias)
    torch.testing.assert_close(model.core(u), model.out(h2), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("cell", ["dcm", "lstm", "rnn"])
@pytest.mark.parametrize("path", ["fused", "autograd"])
def test_gradcheck_inputs_and_parameters(cell: str, path: str) -> None:
    model = tiny(cell, blocks=2, cells=2)
    names = [n for n, _ in model.named_parameters()]
    params = tuple(p.detach().clone().requires_grad_(True) for p in model.parameters())
    q = torch.randn(2, 9, dtype=torch.float64, requires_grad=True)

    def f(q: torch.Tensor, *ps: torch.Tensor) -> torch.Tensor:
        model.fused = path == "fused"
        return torch.func.functional_call(model, dict(zip(names, ps, strict=True)), (q,))

    assert torch.autograd.gradcheck(f, (q, *params), eps=1e-6, atol=1e-7)


def test_fused_and_autograd_gradients_agree() -> None:
    model = tiny("dcm", blocks=3, cells=3)
    u = torch.randn(5, 6, 3, dtype=torch.float64, requires_grad=True)
    y0 = model.core_autograd(u)
    g0 = torch.autograd.grad((y0 * torch.arange(9.0, dtype=torch.float64)).sum(), [u, *model.parameters()])
    y1 = model.core(u)
    g1 = torch.autograd.grad((y1 * torch.arange(9.0, dtype=torch.float64)).sum(), [u, *model.parameters()])
    for a, b in zip(g0, g1, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


def test_input_gradient_only_skips_nothing_needed() -> None:
    """The solver's case: weights frozen, gradient w.r.t. q only."""
    model = tiny("dcm")
    for p in model.parameters():
        p.requires_grad_(False)
    q = torch.randn(4, 12, dtype=torch.float64, requires_grad=True)
    (g,) = torch.autograd.grad(model(q).sum(), q)
    model.fused = False
    (g_ref,) = torch.autograd.grad(model(q).sum(), q)
    torch.testing.assert_close(g, g_ref, rtol=1e-10, atol=1e-12)


def test_functorch_jacobian_uses_autograd_path() -> None:
    model = tiny("dcm")
    q = torch.randn(9, dtype=torch.float64)
    jac = torch.func.jacrev(model)(q)
    ref = torch.autograd.functional.jacobian(model, q)
    assert jac.shape == (9, 9)
    torch.testing.assert_close(jac, ref, rtol=1e-10, atol=1e-12)


def test_vectorized_jacobian_and_double_backward() -> None:
    model = tiny("dcm")
    q = torch.randn(3, 9, dtype=torch.float64)

    def f(q: torch.Tensor) -> torch.Tensor:
        return model(q).sum(0)

    jac = torch.autograd.functional.jacobian(f, q, vectorize=True)  # vmap over the fused backward
    model.fused = False
    torch.testing.assert_close(jac, torch.autograd.functional.jacobian(f, q), rtol=1e-10, atol=1e-12)
    # second derivatives need the autograd path (fused = False); the fused one refuses them
    x = q[0].clone().requires_grad_(True)
    (g,) = torch.autograd.grad(model(x).square().sum(), x, create_graph=True)
    (h,) = torch.autograd.grad(g.sum(), x)
    assert torch.isfinite(h).all()
    model.fused = True
    (g,) = torch.autograd.grad(model(x).square().sum(), x, create_graph=True)
    with pytest.raises(RuntimeError):
        torch.autograd.grad(g.sum(), x)


def test_dcm_with_zero_gate_links_equals_lstm() -> None:
    dcm = tiny("dcm", seed=3)
    with torch.no_grad():
        dcm.layer1.v.zero_()
        dcm.layer2.v.zero_()
    lstm = PoseModel(ModelConfig(cell="lstm", blocks=2, cells=3)).double()
    state = {k: v for k, v in dcm.state_dict().items() if not k.endswith(".v")}
    lstm.load_state_dict(state, strict=True)
    q = torch.randn(4, 15, dtype=torch.float64)
    torch.testing.assert_close(dcm(q), lstm(q), rtol=0, atol=1e-14)
    assert not any(n.endswith(".v") for n, _ in lstm.named_parameters())  # v is not trained (absent)


def test_parameter_count_paper_architecture() -> None:
    B, C, w = 24, 3, 3
    H = B * C
    gates_and_cells = 3 * B + H  # ι, φ, ω per block + one input per cell
    per_layer_extra = 3 * H + 9 * B  # peepholes (3 gates × C cells per block) + 9 gate links per block
    layer1 = (w + H) * gates_and_cells + gates_and_cells + per_layer_extra
    layer2 = H * gates_and_cells + gates_and_cells + per_layer_extra
    expected = layer1 + layer2 + 9 * H + 9
    assert expected == 22_977
    model = PoseModel(ModelConfig())
    assert model.parameter_count() == expected == parameter_count(model.config)
    lstm = PoseModel(ModelConfig(cell="lstm"))
    assert lstm.parameter_count() == expected - 2 * 9 * B
    # the CrustCrawler network: 20 blocks, one value per step
    crust = ModelConfig(blocks=20, step_width=1)
    assert PoseModel(crust).parameter_count() == parameter_count(crust)
    rnn = ModelConfig(cell="rnn")
    assert PoseModel(rnn).parameter_count() == (w + H) * H + H + H * H + H + 9 * H + 9 == parameter_count(rnn)


def test_forward_shapes_normalisation_and_dtypes() -> None:
    model = PoseModel(ModelConfig(blocks=4, cells=2))
    model.set_normalisation(
        torch.tensor([0.1, 0.2, 0.3]), torch.tensor([2.0, 0.5, 0.0]), torch.arange(9.0), torch.full((9,), 3.0)
    )
    assert model.in_std.tolist() == [2.0, 0.5, 1.0]  # a zero std falls back to 1
    q = torch.randn(2, 5, 12)
    out = model(q)
    assert out.shape == (2, 5, 9) and out.dtype == torch.float32
    u = (q.reshape(10, 4, 3) - model.in_mean) / model.in_std
    torch.testing.assert_close(out.reshape(10, 9), model.core(u) * 3.0 + torch.arange(9.0))
    assert model(q.double()).dtype == torch.float64  # cast in, cast back
    assert model(torch.randn(30)).shape == (9,)  # any number of steps, no batch dimension
    with pytest.raises(DcmikError):
        model(torch.randn(4, 10))  # 10 is not a multiple of the step width


def test_initial_forget_gates_open() -> None:
    model = PoseModel(ModelConfig(blocks=5, cells=2))
    B = 5
    assert torch.all(model.layer1.bias[B : 2 * B] > 0) and torch.all(model.layer2.bias[B : 2 * B] > 0)
    assert torch.all(model.layer1.bias[:B] == 0) and torch.all(model.layer1.bias[3 * B :] == 0)


@pytest.mark.parametrize("bad", [{"cell": "gru"}, {"blocks": 0}, {"cells": -1}, {"step_width": 0}])
def test_bad_config(bad: dict) -> None:
    with pytest.raises(DcmikError):
        ModelConfig(**bad)


def test_config_json_round_trip() -> None:
    cfg = ModelConfig(cell="lstm", blocks=7, cells=2, step_width=1)
    assert ModelConfig.from_json(cfg.to_json()) == cfg


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu() -> None:
    model = PoseModel(ModelConfig(blocks=4, cells=3))
    q = torch.randn(8, 15, requires_grad=True)
    y = model(q)
    (g,) = torch.autograd.grad(y.sum(), q)
    mc = PoseModel(ModelConfig(blocks=4, cells=3)).cuda()
    mc.load_state_dict(model.state_dict())
    qc = q.detach().cuda().requires_grad_(True)
    yc = mc(qc)
    (gc,) = torch.autograd.grad(yc.sum(), qc)
    torch.testing.assert_close(yc.cpu(), y, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(gc.cpu(), g, rtol=1e-4, atol=1e-5)


# --- PoseModel.jacobian: one forward pass, then a batched reverse sweep or forward-mode tangents -----


def nine_pass_jacobian(model: PoseModel, q: torch.Tensor) -> torch.Tensor:
    """Reference: one autograd backward pass per pose component through ``model.forward``."""
    qm = q.detach().clone().requires_grad_(True)
    y = model(qm)
    rows = [torch.autograd.grad(y[:, k].sum(), qm, retain_graph=True)[0] for k in range(9)]
    return torch.stack(rows, 1)


def normalised(model: PoseModel, w: int) -> PoseModel:
    """Non-trivial normalisation buffers: J must include them."""
    g = torch.Generator().manual_seed(5)
    model.set_normalisation(
        torch.rand(w, generator=g) - 0.5,
        torch.rand(w, generator=g) + 0.5,
        torch.randn(9, generator=g),
        torch.rand(9, generator=g) + 0.5,
    )
    return model


@pytest.mark.parametrize("cell", ["dcm", "lstm", "rnn"])
@pytest.mark.parametrize("mode", ["reverse", "forward"])
@pytest.mark.parametrize("rows", [1, 4])
@pytest.mark.parametrize("step_width", [1, 3])
def test_jacobian_matches_nine_pass_autograd_float64(cell: str, mode: str, rows: int, step_width: int) -> None:
    model = normalised(tiny(cell, blocks=3, cells=2, step_width=step_width), step_width)
    for p in model.parameters():
        p.requires_grad_(False)
    q = torch.randn(rows, 4 * step_width, dtype=torch.float64)
    y, J = model.jacobian(q, mode=mode)
    assert y.shape == (rows, 9) and J.shape == (rows, 9, 4 * step_width) and J.dtype == torch.float64
    assert not y.requires_grad and not J.requires_grad
    torch.testing.assert_close(y, model(q), rtol=1e-12, atol=1e-12)
    model.fused = False  # the reference through plain autograd, op by op
    torch.testing.assert_close(J, nine_pass_jacobian(model, q), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("cell", ["dcm", "lstm", "rnn"])
def test_jacobian_matches_central_differences(cell: str) -> None:
    model = normalised(tiny(cell, blocks=2, cells=3), 3)
    q = torch.randn(3, 9, dtype=torch.float64)
    h = 1e-6
    fd = torch.stack(
        [(model(q + h * e) - model(q - h * e)) / (2 * h) for e in torch.eye(9, dtype=torch.float64)], dim=2
    )
    for mode in ("reverse", "forward"):
        _, J = model.jacobian(q, mode=mode)
        torch.testing.assert_close(J, fd, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("cell", ["dcm", "lstm", "rnn"])
def test_jacobian_reverse_and_forward_agree(cell: str) -> None:
    """Both paths on a longer arm (12 steps), a batch of 6: against each other, and against the solvers'
    nine-pass float64 Jacobian through the fused BPTT."""
    from dcmik_cli.solving.solvers import jacobian as solver_jacobian

    model = normalised(tiny(cell, seed=2, blocks=4, cells=3), 3)
    q = torch.randn(6, 36, dtype=torch.float64)
    y_r, J_r = model.jacobian(q, mode="reverse")
    y_f, J_f = model.jacobian(q, mode="forward")
    torch.testing.assert_close(y_r, y_f, rtol=0, atol=0)
    torch.testing.assert_close(J_r, J_f, rtol=1e-10, atol=1e-12)
    y_s, J_s = solver_jacobian(lambda x: model(x), q, torch.float64)  # the nine-pass VJP path
    torch.testing.assert_close(J_r, J_s, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(y_r, y_s, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("cell", ["dcm", "lstm"])
def test_jacobian_float32_paper_width(cell: str) -> None:
    """The paper's 24x3 network in float32 against the nine-pass autograd Jacobian (~1e-5)."""
    torch.manual_seed(0)
    model = normalised(PoseModel(ModelConfig(cell=cell)), 3)
    q = torch.randn(5, 30)
    ref = nine_pass_jacobian(model, q)
    for mode in ("reverse", "forward", "auto"):
        y, J = model.jacobian(q, mode=mode)
        assert J.dtype == torch.float32
        torch.testing.assert_close(J, ref, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(y, model(q), rtol=1e-5, atol=1e-6)


def test_jacobian_mode_rule_and_bad_input() -> None:
    panda = PoseModel(ModelConfig(step_width=1))
    chain = PoseModel(ModelConfig(step_width=3))
    assert panda.jacobian_mode(7) == "forward" and chain.jacobian_mode(120) == "reverse"
    assert chain.jacobian_mode(15) == "forward" and chain.jacobian_mode(30) == "reverse"  # either step kind
    with pytest.raises(DcmikError):
        chain.jacobian(torch.randn(2, 10))  # not a multiple of the step width
    with pytest.raises(DcmikError):
        chain.jacobian(torch.randn(9))  # no batch dimension
    with pytest.raises(DcmikError):
        chain.jacobian(torch.randn(2, 9), mode="sideways")


def test_fused_forward_matches_autograd_path_paper_width() -> None:
    """Fixed weights, the paper's network: the fused core equals the op-by-op one, value and gradients."""
    torch.manual_seed(3)
    model = PoseModel(ModelConfig()).double()
    u = torch.randn(7, 11, 3, dtype=torch.float64, requires_grad=True)
    y0 = model.core_autograd(u)
    y1 = model.core(u)
    torch.testing.assert_close(y1, y0, rtol=1e-12, atol=1e-13)
    w = torch.randn(9, dtype=torch.float64)
    g0 = torch.autograd.grad((y0 * w).sum(), [u, *model.parameters()])
    g1 = torch.autograd.grad((y1 * w).sum(), [u, *model.parameters()])
    for a, b in zip(g0, g1, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("cell", ["dcm", "lstm", "rnn"])
def test_cuda_jacobian_matches_cpu(cell: str) -> None:
    model = normalised(tiny(cell, blocks=4, cells=3), 3)
    q = torch.randn(16, 15, dtype=torch.float64)
    mc = normalised(tiny(cell, blocks=4, cells=3), 3).cuda()
    for mode in ("reverse", "forward"):
        y, J = model.jacobian(q, mode=mode)
        yc, Jc = mc.jacobian(q.cuda(), mode=mode)
        torch.testing.assert_close(yc.cpu(), y, rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(Jc.cpu(), J, rtol=1e-10, atol=1e-12)
