"""The cell contract (docs/design.md §5): one small class per kind of recurrent cell behind :data:`CELLS`.

A :class:`Cell` is the strategy a :class:`dcmik_cli.learning.model.PoseModel` delegates to for everything that
differs between kinds of cell: its two layers (modules with ``weight``, ``bias`` and
``step(a, state) -> (h, state)``, whose parameters make the checkpoint's ``state_dict``), its
parameter count, its fast path for :meth:`~dcmik_cli.learning.model.PoseModel.core` and its Jacobian. The
model owns the rest: the normalisation, the shapes, the autograd path written once over the layers'
``step``. Adding a cell is one module in this package with one class decorated by
:func:`register_cell`; ``--cell`` and the checkpoint's validation read the registry.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, ClassVar, Protocol

from torch import Tensor, nn

from dcmik_cli.geometry.kinematics import POSE_DIM
from dcmik_cli.registry import Registry


class CellConfig(Protocol):
    """The fields of :class:`~dcmik_cli.learning.model.ModelConfig` that a cell reads: declared here, so that
    the cells never import the model that is built from them."""

    cell: str
    blocks: int
    cells: int
    width: int
    step_width: int
    depth: int
    hidden: int
    angles: Any


class CellModel(Protocol):
    """The parts of :class:`~dcmik_cli.learning.model.PoseModel` that a cell's paths use."""

    layer: nn.Module
    out: nn.Module
    in_mean: Tensor
    in_std: Tensor
    out_std: Tensor


CELLS: Registry[Cell] = Registry("cell", ranked=True)  # name -> Cell class, ordered by rank
register_cell = CELLS.register  # class decorator: the cell cls.name of --cell
__all__ = ["CELLS", "POSE_DIM", "Cell", "register_cell"]


class Cell(ABC):
    """One kind of cell for one :class:`~dcmik_cli.learning.model.ModelConfig` (see the module docstring)."""

    name: ClassVar[str]
    rank: ClassVar[int] = 100  # position in help and tables (the paper's cells first)

    def __init__(self, config: CellConfig) -> None:
        self.config = config

    @staticmethod
    @abstractmethod
    def parameter_count(config: CellConfig) -> int:
        """Trainable parameters of a model with this configuration (without building it)."""

    @classmethod
    def configure(cls, config: CellConfig, settings: Any, arm: Any) -> CellConfig:
        """The configuration of this cell's model for ``arm`` from the training ``settings`` (a
        :class:`~dcmik_cli.learning.training.TrainConfig`); a recurrent cell takes any joint count: unchanged."""
        return config

    @staticmethod
    def describe(config: CellConfig) -> str:
        """The architecture in a few words (``dcmik train``'s summary, ``dcmik info``)."""
        return f"{config.cell} {config.blocks}x{config.cells} (blocks x cells per layer)"

    def output_width(self) -> int:
        """The units the model's output layer reads (layer 2's)."""
        return self.config.hidden

    def autograd_core(self, model: CellModel, u: Tensor) -> Tensor | None:
        """The cell's own autograd path for :meth:`PoseModel.core_autograd`, or ``None``: the model's
        recurrent loop over the layers' ``step``."""
        return None

    @abstractmethod
    def layers(self) -> tuple[nn.Module, nn.Module]:
        """Fresh layer 1 (reads ``step_width + H`` inputs) and layer 2 (reads ``H``), initialised."""

    @abstractmethod
    def params(self, model: CellModel) -> tuple[Tensor | None, ...]:
        """The model's parameters in the order this cell's engine reads them (the output layer last)."""

    def fused_core(self, model: CellModel, u: Tensor) -> Tensor | None:
        """The normalised poses ``(N, 9)`` of ``u (N, T, w)`` by a faster path than autograd's, or
        ``None`` where the cell has none (the model then records :meth:`PoseModel.core_autograd`)."""
        return None

    def forward_mode_limit(self, x: Tensor) -> int:
        """Forward-mode Jacobians win while ``dof + step_width`` is at most this (for tensors like ``x``);
        see :meth:`dcmik_cli.learning.model.PoseModel.jacobian_mode` for the measurements."""
        from dcmik_cli.learning.recurrent.fused import fast_ops

        return 18 if fast_ops(x) is not None else 23

    @abstractmethod
    def jacobian(self, model: CellModel, u: Tensor, mode: str) -> tuple[Tensor, Tensor]:
        """``(y_normalised (N, 9), J (N, 9, T·w))`` at normalised inputs ``u (N, T, w)``, without
        autograd; ``J`` is ``∂ pose / ∂q`` in real units (the normalisation included). ``mode``:
        ``"forward"`` or ``"reverse"``."""
