"""``--cell mlp``: a feed-forward network that reads the whole joint vector at once.

The baseline that asks whether the paper's one-joint-per-step recurrence pays. The input is the
arm's ``dof`` joint values as one vector, so a model is made for one joint count (no curriculum
from a smaller chain: ``--init-from`` takes an mlp of the same arm's joints only). Features:

- an angle (``ModelConfig.angles``: a revolute, continuous or universal joint) enters as
  ``(sin q, cos q)``: the pose is 2π-periodic in it, so the features carry the periodicity (a
  continuous joint's wrap-around, a solver's start a full turn away, are no extrapolation), and they
  are bounded in [-1, 1] whatever the joint's range, the inputs a tanh layer needs;
- any other value (a prismatic joint, a measured arm's joint of unknown type) enters normalised,
  ``(q - in_mean) / in_std``.

Then ``depth`` tanh layers of ``width`` units and a linear layer to the 9 pose values (normalised)::

    h_1 = tanh(φ(q) W_1 + b_1),   h_l = tanh(h_{l-1} W_l + b_l),   y = W_o h_depth + b_o

Layout: ``layer1.weight (F, W)``, ``layer1.bias (W)`` with the features ``[sin of the angles | cos
of the angles | the other values]``; ``layer2.weight (depth-1, W, W)``, ``layer2.bias (depth-1, W)``;
``out`` the model's ``Linear(W, 9)``. Parameters: ``(depth-1)·W² + (F + 9 + depth)·W + 9``.

**Matching a DCM's size.** ``--width auto`` (the default) takes :func:`matched_width`: the width
whose parameter count is nearest that of the DCM of ``--blocks`` × ``--cells`` (24 × 3 unless
given) at the arm's step width, for this arm's features and ``--depth`` (default 2). The recurrent
model's count does not depend on the joint count, this one's does (``F`` inputs), so the width
differs per arm: at depth 2, Panda (F = 14) 139, chain5 (F = 30) 132, chain40 (F = 240) 71.

**Derivatives.** Training and the gradient solver's input gradient go through autograd (plain
``addmm``/``tanh``). :meth:`MLP.jacobian` is a hand-written pass over the saved activations: nine
seeds backwards (``reverse``) or ``dof`` tangents forwards (``forward``), batched ``bmm``s; forward
mode wins for few joints only (:meth:`MLP.forward_mode_limit`: ``dof <= 5``). Measured (500 rows,
float32, 1 thread, width matched to the DCM 24x3, depth 2, min of 25 rounds in turns, on the shared
two-core host under load, so ratios, not absolute times, count):

=======  =====  =======  =======  =============  ============  =====
arm      width  forward  reverse  autograd 9 VJP  vmap(jacrev)  pose
=======  =====  =======  =======  =============  ============  =====
dof 7     139    74 ms    73 ms       121 ms         114 ms     1.5 ms
dof 15    132   294 ms    47 ms       148 ms         138 ms     1.8 ms
dof 120    71   885 ms   168 ms       226 ms         174 ms     2.3 ms
=======  =====  =======  =======  =============  ============  =====

and forward against reverse at width ~140, 40 rounds: dof 4 52/72 ms, dof 7 77/51, dof 9 96/61. The
hand-written pass is the fastest at every size (autograd's nine products 1.3-3.2x slower,
``vmap(jacrev)`` 1.6-2.9x, but only 1.03x on 120 joints), so ``PoseModel.jacobian`` uses it; the
gradient solver's input gradient is one autograd backward pass.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from dcmik_cli.errors import FieldError
from dcmik_cli.learning.recurrent.base import CELLS, POSE_DIM, Cell, register_cell

if TYPE_CHECKING:
    from dcmik_cli.learning.recurrent.base import CellConfig, CellModel

DEFAULT_DEPTH = 2
ANGLE_TYPES = ("revolute", "continuous")  # URDF joint types; a chain's joints are "universal (z|y|x)"


def angle_mask(joint_types: tuple[str, ...]) -> tuple[bool, ...]:
    """Which joint values are angles (enter as sin/cos): revolute, continuous and universal joints."""
    return tuple(t in ANGLE_TYPES or t.startswith("universal") for t in joint_types)


def mlp_parameter_count(features: int, width: int, depth: int) -> int:
    """Trainable parameters of an mlp with ``features`` inputs, ``depth`` layers of ``width`` units."""
    return (depth - 1) * width * width + (features + POSE_DIM + depth) * width + POSE_DIM


def matched_width(target: int, features: int, depth: int) -> int:
    """The width (at least 1) whose :func:`mlp_parameter_count` is nearest ``target`` (ties: the smaller)."""
    a, b = depth - 1, features + POSE_DIM + depth
    c = POSE_DIM - target
    w = -c / b if a == 0 else (-b + math.sqrt(b * b - 4 * a * c)) / (2 * a)
    candidates = {max(1, math.floor(w)), max(1, math.ceil(w))}
    return min(sorted(candidates), key=lambda k: abs(mlp_parameter_count(features, k, depth) - target))


class _Dense(nn.Module):
    """Dense weights of ``units`` units reading ``inputs`` values: ``weight (inputs, units)``, ``bias
    (units)``; with ``stack``, ``layers`` of them: ``(layers, inputs, units)``, ``(layers, units)``."""

    def __init__(self, inputs: int, units: int, layers: int = 1, stack: bool = False) -> None:
        super().__init__()
        shape = (layers, inputs, units) if stack else (inputs, units)
        self.weight = nn.Parameter(torch.empty(shape))
        self.bias = nn.Parameter(torch.empty((*shape[:-2], units)))
        bound = 1.0 / math.sqrt(inputs)  # the default uniform init of nn.Linear
        with torch.no_grad():
            self.weight.uniform_(-bound, bound)
            self.bias.uniform_(-bound, bound)


@register_cell
class MLP(Cell):
    """The feed-forward baseline (see the module docstring)."""

    name = "mlp"
    rank = 3

    def __init__(self, config: CellConfig) -> None:
        super().__init__(config)
        if not config.angles:
            raise FieldError("angles", "must list the joint values of an mlp (it takes a fixed joint count)")
        if config.width < 1 or config.depth < 1:
            raise FieldError("width", f"and depth of an mlp must be at least 1, got {config.width}, {config.depth}")
        if len(config.angles) % config.step_width:
            raise FieldError("angles", f"has {len(config.angles)} joint values, not steps of {config.step_width}")
        self.angle_idx = [i for i, a in enumerate(config.angles) if a]
        self.value_idx = [i for i, a in enumerate(config.angles) if not a]

    @staticmethod
    def features(config: CellConfig) -> int:
        return len(config.angles) + sum(config.angles)

    @staticmethod
    def parameter_count(config: CellConfig) -> int:
        return mlp_parameter_count(MLP.features(config), config.width, config.depth)

    @classmethod
    def configure(cls, config: CellConfig, settings: Any, arm: Any) -> CellConfig:
        """The mlp for ``arm``'s joints: ``settings.width`` (``None``/``"auto"``: :func:`matched_width`
        to the DCM of ``config``'s blocks × cells) and ``settings.depth`` (``None``: 2)."""
        depth = int(settings.depth or DEFAULT_DEPTH)
        angles = angle_mask(arm.joint_types)
        width = settings.width
        if width is None or width == "auto":
            dcm = replace(config, cell="dcm")
            width = matched_width(CELLS["dcm"].parameter_count(dcm), len(angles) + sum(angles), depth)
        return replace(config, width=int(width), depth=depth, angles=angles)

    @staticmethod
    def describe(config: CellConfig) -> str:
        n, k = len(config.angles), sum(config.angles)
        return (
            f"mlp {config.depth}x{config.width} (layers x units; {n} joint values, {k} as sin/cos, {n - k} normalised)"
        )

    def output_width(self) -> int:
        return self.config.width

    def layers(self) -> tuple[nn.Module, nn.Module]:
        c = self.config
        W = c.width
        return _Dense(self.features(c), W), _Dense(W, W, layers=c.depth - 1, stack=True)

    def params(self, model: CellModel) -> tuple[Tensor, ...]:
        L1, L2 = model.layer1, model.layer2
        return (L1.weight, L1.bias, L2.weight, L2.bias, model.out.weight, model.out.bias)

    def forward_mode_limit(self, x: Tensor) -> int:
        # forward mode carries dof tangents, reverse nine seeds, through the same matmuls; forward also
        # fills a (N, dof, W) first-layer tangent: measured, it wins to dof 4 and loses from dof 7 (module doc)
        return 5 + self.config.step_width

    # --- the network ---------------------------------------------------------------------------
    def _joint_values(self, model: CellModel, u: Tensor) -> tuple[Tensor, Tensor]:
        """``(x (N, dof) normalised, q (N, n_angles) the angles in radians)`` of ``u (N, T, w)``."""
        N, T, w = u.shape
        dof = len(self.config.angles)
        if T * w != dof:
            raise FieldError("joints", f"of this mlp are {dof} values; it was given {T * w}")
        x = u.reshape(N, dof)
        idx = torch.tensor(self.angle_idx, device=u.device, dtype=torch.long)
        std, mean = model.in_std.repeat(T)[idx], model.in_mean.repeat(T)[idx]
        return x, x[:, idx] * std + mean

    def _forward(self, model: CellModel, u: Tensor) -> tuple[Tensor, list[Tensor], Tensor]:
        """``(y_normalised (N, 9), [h_1, ..., h_depth] (N, W), angles (N, n_angles))``."""
        W1, b1, W2, b2, Wo, bo = self.params(model)
        x, q = self._joint_values(model, u)
        values = x[:, torch.tensor(self.value_idx, device=u.device, dtype=torch.long)]
        phi = torch.cat([torch.sin(q), torch.cos(q), values], dim=1)
        hs = [torch.tanh(torch.addmm(b1, phi, W1))]
        for layer in range(W2.shape[0]):
            hs.append(torch.tanh(torch.addmm(b2[layer], hs[-1], W2[layer])))
        return torch.addmm(bo, hs[-1], Wo.t()), hs, q

    def autograd_core(self, model: CellModel, u: Tensor) -> Tensor:
        return self._forward(model, u)[0]

    def jacobian(self, model: CellModel, u: Tensor, mode: str) -> tuple[Tensor, Tensor]:
        W1, _, W2, _, Wo, _ = self.params(model)
        N, T, _ = u.shape
        yn, hs, q = self._forward(model, u)
        n_ang, dof = len(self.angle_idx), len(self.config.angles)
        c, s = torch.cos(q), torch.sin(q)  # d sin/dq, -d cos/dq
        inv_std = (1.0 / model.in_std).repeat(T)[torch.tensor(self.value_idx, device=u.device, dtype=torch.long)]
        ang = torch.tensor(self.angle_idx, device=u.device, dtype=torch.long)
        val = torch.tensor(self.value_idx, device=u.device, dtype=torch.long)
        if mode == "reverse":
            G = (model.out_std.unsqueeze(1) * Wo).unsqueeze(0)  # (1 -> N, 9, W): d y / d h_depth
            for layer in range(len(hs) - 1, -1, -1):
                G = G * (1.0 - hs[layer] * hs[layer]).unsqueeze(1)  # through tanh
                # to h_{layer-1}, or to the features: one (N·9, W) matmul (faster than a batched one)
                weight = W2[layer - 1] if layer else W1
                G = (G.reshape(-1, G.shape[2]) @ weight.t()).view(N, POSE_DIM, -1)
            J = torch.zeros(N, POSE_DIM, dof, dtype=u.dtype, device=u.device)
            J[:, :, ang] = G[:, :, :n_ang] * c.unsqueeze(1) - G[:, :, n_ang : 2 * n_ang] * s.unsqueeze(1)
            J[:, :, val] = G[:, :, 2 * n_ang :] * inv_std
            return yn, J
        D = torch.zeros(N, dof, W1.shape[1], dtype=u.dtype, device=u.device)  # d (φ W_1) / d q_j
        D[:, ang] = c.unsqueeze(2) * W1[:n_ang] - s.unsqueeze(2) * W1[n_ang : 2 * n_ang]
        D[:, val] = (W1[2 * n_ang :] * inv_std.unsqueeze(1)).expand(N, -1, -1)
        for layer, h in enumerate(hs):
            D = D * (1.0 - h * h).unsqueeze(1)
            weight = W2[layer] if layer + 1 < len(hs) else Wo.t()
            D = (D.reshape(-1, D.shape[2]) @ weight).view(N, dof, -1)
        return yn, (D * model.out_std).transpose(1, 2)
