"""Training schedules (``--schedule``, docs/design.md §5): one small class per schedule behind :data:`SCHEDULES`.

A :class:`Schedule` says how long a run is, the learning rate of every batch, the optimizer, whether
a minibatch's gradient is the sum or the mean of its rows' gradients, and the gradient-norm clip.
:func:`dcmik_cli.learning.training.train_model` owns the rest (data, batches, processes, checkpoints) and never
asks for a schedule's name. Adding a schedule is one class decorated by :func:`register_schedule`.

- ``paper``: SGD with momentum 0.95 and the learning rate dropping through 1e-2, 5e-3, 1e-3, 5e-4,
  1e-4, 5e-5, 1e-5, 20 epochs each (140). ``skip_stages=K`` drops the first K stages; ``epochs``
  spreads the remaining stages evenly over that many epochs; ``lr`` scales all stages so that the
  first (unskipped) one starts at ``lr``. The paper trained online (one sample per update), so its
  rates are per-sample rates: a minibatch's gradient is the *sum* of its per-sample gradients.
- ``default``: Adam (gradient norm clipped at 1), a linear warm-up over the first 3 % of the steps to
  the peak learning rate 3e-2 and a cosine decay to 1/1000 of it, over 60 epochs unless ``epochs``
  says otherwise; ``skip_stages=K`` lowers the peak the way the paper's stages do (×0.5, ×0.1, ...),
  for warm starts. Adam is scale-free: the gradient is the mean over the batch.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import ClassVar, Protocol

import torch

from dcmik_cli.registry import Registry


class TrainConfig(Protocol):
    """The fields of :class:`dcmik_cli.learning.training.TrainConfig` a schedule reads (declared here: the
    training loop imports the schedules, never the other way round)."""

    epochs: int | None

    @property
    def total_epochs(self) -> int: ...

    lr: float | None
    skip_stages: int


PAPER_LRS = (1e-2, 5e-3, 1e-3, 5e-4, 1e-4, 5e-5, 1e-5)
PAPER_STAGE_EPOCHS = 20
PAPER_MOMENTUM = 0.95
DEFAULT_PEAK_LR = 3e-2
DEFAULT_CLIP = 1.0  # gradient-norm clip of the default schedule (spikes on long arms)
DEFAULT_EPOCHS = 60
DEFAULT_WARMUP = 0.03  # fraction of all steps
DEFAULT_FINAL_LR_RATIO = 1e-3

SCHEDULES: Registry[Schedule] = Registry("schedule")  # name -> Schedule class, in registration order
register_schedule = SCHEDULES.register  # class decorator: the schedule cls.name of dcmik train --schedule


class Schedule(ABC):
    """One schedule's rules; stateless (everything comes from the :class:`TrainConfig`)."""

    name: ClassVar[str]
    summary: ClassVar[str] = ""  # the optimizer and the rate's course in a few words (--schedule's help)
    sums_gradient: ClassVar[bool] = False  # a batch's gradient: the sum over its rows (else the mean)
    clip: ClassVar[float | None] = None  # gradient-norm clip after backward, if any

    @staticmethod
    @abstractmethod
    def epochs(config: TrainConfig) -> int:
        """The run's length when ``config.epochs`` is ``None``."""

    @staticmethod
    @abstractmethod
    def learning_rate(config: TrainConfig, epoch: int, step: int, steps_per_epoch: int) -> float:
        """The learning rate of batch ``step`` (0-based) of ``epoch`` (0-based)."""

    @staticmethod
    @abstractmethod
    def optimizer(config: TrainConfig, params: list[torch.nn.Parameter], fused: bool) -> torch.optim.Optimizer:
        """A fresh optimizer over ``params`` (``fused``: the single-kernel implementation)."""


@register_schedule
class Default(Schedule):
    """Adam, warm-up and cosine decay (see the module docstring)."""

    name = "default"
    summary = "Adam, cosine"
    clip = DEFAULT_CLIP

    @staticmethod
    def epochs(config: TrainConfig) -> int:
        return DEFAULT_EPOCHS

    @staticmethod
    def learning_rate(config: TrainConfig, epoch: int, step: int, steps_per_epoch: int) -> float:
        E, K = config.total_epochs, config.skip_stages
        peak = (config.lr if config.lr is not None else DEFAULT_PEAK_LR) * (PAPER_LRS[K] / PAPER_LRS[0])
        total = max(1, E * steps_per_epoch)
        pos = epoch * steps_per_epoch + step
        warm = max(1, round(DEFAULT_WARMUP * total))
        if pos < warm:
            return peak * (pos + 1) / warm
        progress = (pos - warm) / max(1, total - warm)
        floor = peak * DEFAULT_FINAL_LR_RATIO
        return floor + (peak - floor) * 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))

    @staticmethod
    def optimizer(config: TrainConfig, params: list[torch.nn.Parameter], fused: bool) -> torch.optim.Optimizer:
        return torch.optim.Adam(params, lr=DEFAULT_PEAK_LR, fused=fused)


@register_schedule
class Paper(Schedule):
    """The paper's SGD stages (see the module docstring)."""

    name = "paper"
    summary = "SGD, stages"
    sums_gradient = True

    @staticmethod
    def epochs(config: TrainConfig) -> int:
        return PAPER_STAGE_EPOCHS * (len(PAPER_LRS) - config.skip_stages)

    @staticmethod
    def learning_rate(config: TrainConfig, epoch: int, step: int, steps_per_epoch: int) -> float:
        E, K = config.total_epochs, config.skip_stages
        stages = len(PAPER_LRS) - K
        stage = min(stages - 1, epoch * stages // E)
        scale = 1.0 if config.lr is None else config.lr / PAPER_LRS[K]
        return PAPER_LRS[K + stage] * scale

    @staticmethod
    def optimizer(config: TrainConfig, params: list[torch.nn.Parameter], fused: bool) -> torch.optim.Optimizer:
        return torch.optim.SGD(params, lr=PAPER_LRS[config.skip_stages], momentum=PAPER_MOMENTUM, fused=fused)
