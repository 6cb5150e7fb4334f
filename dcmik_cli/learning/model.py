"""The recurrent forward model (docs/design.md §5): joint values ``q`` in, pose estimate (9) out.

One recurrent step per joint; the step input is that joint's ``step_width`` values. Two hidden
layers of ``blocks`` blocks with ``cells`` cells each: layer 1 reads the step input and layer 2's
output of the previous step, layer 2 reads layer 1's output of the current step, neither reads its
own output, and a linear layer reads layer 2 after the last step.

The kind of cell (``ModelConfig.cell``: ``dcm``, ``lstm``, ``rnn``, or any registered one) is a
strategy from :mod:`dcmik_cli.learning.recurrent`: it makes the two layers (their equations and parameter
layout are documented there), counts the parameters, and supplies the fast paths. The gated cells
train through a fused engine with a hand-written backpropagation through time and compiled step
kernels (:mod:`dcmik_cli.learning.recurrent.fused`, :mod:`dcmik_cli.kernels.fastcell`). The autograd path stays
available as :meth:`PoseModel.core_autograd` (any order of derivatives, ``torch.func``); both give the
same outputs on the same weights (tested). A feed-forward cell (``mlp``, the feed-forward baseline)
reads the whole joint vector at once: it supplies its own autograd path, output width and Jacobian,
and its configuration fixes the joint count (``ModelConfig.angles``).

:meth:`PoseModel.jacobian` gives ``∂ pose / ∂q (N, 9, dof)`` from one forward pass: the nine output
rows as one batched reverse sweep over the saved states, or, for short arms, the ``dof`` input
directions as forward-mode tangents (:meth:`PoseModel.jacobian_mode` picks by a measured rule).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import Tensor, nn

from dcmik_cli.errors import DcmikError, FieldError
from dcmik_cli.learning.recurrent import CELLS, POSE_DIM, Cell
from dcmik_cli.limits import MAX_BLOCKS, MAX_CELLS, MAX_DEPTH, MAX_STEP_WIDTH, MAX_WIDTH

__all__ = ["CELLS", "POSE_DIM", "ModelConfig", "PoseModel", "parameter_count"]


@dataclass(frozen=True)
class ModelConfig:
    """The architecture of a :class:`PoseModel`; the paper's is the default."""

    cell: str = "dcm"  # "dcm" | "lstm" | "rnn" | "mlp"
    blocks: int = 24
    cells: int = 3
    step_width: int = 3
    # feed-forward cells only (recurrent.mlp; 0 and () elsewhere, and left out of to_json there)
    width: int = 0  # units per hidden layer
    depth: int = 0  # hidden layers
    angles: tuple[bool, ...] = ()  # one per joint value (its length is the model's joint count): sin/cos?

    def __post_init__(self) -> None:
        if self.cell not in CELLS:
            raise FieldError("cell", f"{self.cell!r} is unknown; use one of {', '.join(CELLS)}")
        for name, most in (("blocks", MAX_BLOCKS), ("cells", MAX_CELLS), ("step_width", MAX_STEP_WIDTH)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise FieldError(name, f"must be a positive integer, got {value!r}")
            if value > most:
                raise FieldError(name, f"is {value:,}, more than the {most:,} dcmik accepts")
        for name, most in (("width", MAX_WIDTH), ("depth", MAX_DEPTH)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= most:
                raise FieldError(name, f"must be an integer in [0, {most:,}], got {value!r}")
        if not isinstance(self.angles, tuple) or not all(isinstance(a, bool) for a in self.angles):
            raise FieldError("angles", "must be a tuple of booleans")

    @property
    def hidden(self) -> int:
        """Units per hidden layer: ``blocks * cells``."""
        return self.blocks * self.cells

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        return {k: v for k, v in d.items() if v or k not in ("width", "depth", "angles")}

    def describe(self) -> str:
        """The architecture in a few words, by its cell (``dcmik train``'s summary, ``dcmik info``)."""
        return CELLS[self.cell].describe(self)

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
                width=int(d.get("width", 0)),
                depth=int(d.get("depth", 0)),
                angles=tuple(bool(a) for a in d.get("angles", ())),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise DcmikError(f"malformed model configuration: {exc!r}") from None


def parameter_count(config: ModelConfig) -> int:
    """The number of trainable parameters of a :class:`PoseModel` with this configuration."""
    return CELLS[config.cell].parameter_count(config)


class PoseModel(nn.Module):
    """``q (..., dof) -> pose (..., 9)``, one recurrent step per ``step_width`` joint values.

    The normalisation lives in buffers: ``in_mean``/``in_std`` per step feature (``step_width``) and
    ``out_mean``/``out_std`` per pose component (9). :meth:`forward` takes and returns real units;
    :meth:`core` maps normalised step inputs to normalised poses (what training fits).
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        w = config.step_width
        self.cell: Cell = CELLS[config.cell](config)  # the cell's strategy (dcmik_cli.learning.recurrent)
        self.layer1, self.layer2 = self.cell.layers()
        self.out = nn.Linear(self.cell.output_width(), POSE_DIM)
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
        if self.fused and not torch._C._are_functorch_transforms_active():
            y = self.cell.fused_core(self, u)
            if y is not None:
                return y
        return self.core_autograd(u)

    def core_autograd(self, u: Tensor) -> Tensor:
        """:meth:`core` recorded op by op by autograd: any order of derivatives, ``torch.func``."""
        own = self.cell.autograd_core(self, u)
        if own is not None:  # a feed-forward cell
            return own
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
    def jacobian_mode(self, dof: int) -> str:
        """The cheaper way to a Jacobian of ``dof`` joint values: ``"forward"`` or ``"reverse"``.

        Reverse mode costs nine seeds through every step; forward mode carries, at step ``t``, the
        ``(t+1)·w`` directions that have entered by then: ``(dof + w)/2`` on average. Measured on CPU
        (paper width 24x3, 500 rows, 1 thread, float32):

        - compiled steps (:mod:`dcmik_cli.kernels.fastcell`): a direction-step costs about a seed-step, so
          forward mode wins while ``dof + w <= 18`` (forward/reverse ms: w 1: dof 7 26/49, dof 16
          108/110, dof 18 131/119; w 3: dof 15 32/34, dof 18 43/39);
        - pure-torch steps: a direction-step costs about 0.75 of a seed-step, forward while
          ``dof + w < 24`` (dof 7 w 1: 56/130; dof 20 w 1: 340/415; dof 24 w 1: 472/452; dof 21 w 3:
          116/128).
        """
        limit = self.cell.forward_mode_limit(self.out.weight.detach())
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
            yn, J = self.cell.jacobian(self, self.normalise_input(q.to(dtype)), mode)
            return self.denormalise_output(yn), J.contiguous()

    def parameter_count(self) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad)
