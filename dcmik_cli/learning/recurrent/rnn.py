"""``--cell rnn``: a plain ``tanh`` layer of width ``blocks * cells`` with the gated cells' connectivity.

``h_t = tanh(W x_t + b)`` per layer (layer 1 reads the step input and layer 2's previous output,
layer 2 reads layer 1's current output); the Jacobian by its own reverse sweep or forward-mode
tangents (no fused training path: autograd records the steps).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from dcmik_cli.learning.recurrent.base import POSE_DIM, Cell, register_cell

if TYPE_CHECKING:
    from dcmik_cli.learning.recurrent.base import CellConfig, CellModel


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


@register_cell
class RNN(Cell):
    """The plain recurrent network (see the module docstring)."""

    name = "rnn"
    rank = 2

    @staticmethod
    def parameter_count(config: CellConfig) -> int:
        w, H = config.step_width, config.hidden
        return (w + H) * H + H + H * H + H + POSE_DIM * H + POSE_DIM

    def layers(self) -> tuple[nn.Module, nn.Module]:
        c = self.config
        return _TanhLayer(c.step_width + c.hidden, c.hidden), _TanhLayer(c.hidden, c.hidden)

    def params(self, model: CellModel) -> tuple[Tensor, ...]:
        L1, L2 = model.layer1, model.layer2
        return (L1.weight, L1.bias, L2.weight, L2.bias, model.out.weight, model.out.bias)

    def jacobian(self, model: CellModel, u: Tensor, mode: str) -> tuple[Tensor, Tensor]:
        N, T, w = u.shape
        params = self.params(model)
        inv_std = 1.0 / model.in_std
        yn, H1, H2 = _rnn_forward(u, params)
        if mode == "reverse":
            seeds = model.out_std.unsqueeze(1) * model.out.weight  # (9, H): d y_k / d h2_{T-1}, every row
            du = _rnn_input_grads(params, H1, H2, seeds.unsqueeze(1).expand(-1, N, -1), w)
            J = du.permute(2, 1, 0, 3).reshape(N, POSE_DIM, T * w) * inv_std.repeat(T)
        else:
            dY = _rnn_tangents(params, H1, H2, inv_std, w)  # (D, N, 9)
            J = dY.permute(1, 2, 0) * model.out_std.unsqueeze(1)
        return yn, J
