"""Early stopping of a residual's training (``dcmik train --prior``) on the held-out pose error.

A residual over a kinematic prior corrects fractions of a millimetre: the normalised MSE over the nine
pose components (the whole poses' criterion) weighs its position and rotation by their spread over the
data, not by what a roboticist asks of the model. Its run is judged instead, after every epoch, by the
validation rows' **position error median in mm plus rotation error median in mrad** (the composed pose:
prior and correction, as :func:`~dcmik_cli.learning.training.validation_errors` gives it; 1 mm weighs as
1 mrad), recorded as ``val_score`` in every epoch of the history. The run stops after
:data:`RESIDUAL_PATIENCE` epochs without a lower score (or at its last epoch) and the checkpoint keeps
the weights of its best epoch; ``train_config["early_stopping"]`` says the criterion, the patience, the
best epoch and its score and the epochs run (``dcmik train``'s summary and ``dcmik info`` show it). Other
models train as before: every epoch, the last one's weights kept.

Under torchrun the errors are rank 0's (it gathers every validation row), and the score reaches every
rank, so all stop in the same epoch. A resumed run takes its best score from the history and the
checkpoint's weights as the best so far.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import Any

from dcmik_cli.learning import distributed

RESIDUAL_PATIENCE = 10  # epochs without a lower held-out score before a residual's run stops
CRITERION = "held-out position error median (mm) + rotation error median (mrad)"


@dataclass
class EarlyStop:
    """The best epoch so far of a residual's run, by :data:`CRITERION`."""

    metres: float  # metres per arm length of the model's arm
    patience: int = RESIDUAL_PATIENCE
    best_score: float = math.inf
    best_epoch: int = 0
    epochs: int = 0
    best_state: dict[str, Any] | None = field(default=None, repr=False)

    def score(self, errors: dict[str, float]) -> float:
        """mm + mrad of one epoch's validation :func:`~dcmik_cli.learning.training.error_summary`."""
        if "val_pos_median" not in errors:
            return math.nan
        return errors["val_pos_median"] * self.metres * 1e3 + errors["val_rot_median"] * 1e3

    def update(self, model: Any, epoch: int, errors: dict[str, float]) -> float:
        """Record ``epoch``'s score (rank 0's, on every rank); keep the weights when it is the best."""
        main = distributed.is_main()
        value = distributed.all_reduce_mean(self.score(errors) if main else 0.0, 1.0 if main else 0.0)
        self.epochs = epoch
        if value < self.best_score:
            self.best_score, self.best_epoch = value, epoch
            self.best_state = copy.deepcopy(model.state_dict())
        return value

    def done(self) -> bool:
        """Whether ``patience`` epochs have passed without a lower score."""
        return self.epochs - self.best_epoch >= self.patience

    def restore(self, model: Any) -> bool:
        """Load the best epoch's weights into ``model``; whether they differ from the last epoch's."""
        if self.best_state is None or self.best_epoch == self.epochs:
            return False
        model.load_state_dict(self.best_state)
        return True

    def summary(self) -> dict[str, Any]:
        """``train_config["early_stopping"]``."""
        return {
            "criterion": CRITERION,
            "patience": self.patience,
            "best_epoch": self.best_epoch,
            "best_score": self.best_score,
            "epochs_run": self.epochs,
            "weights": f"epoch {self.best_epoch}",
        }


def early_stop_of(run: Any) -> EarlyStop | None:
    """The early stopping of a run: a residual's (``run.prior`` set), else ``None``; a resumed run's best
    score from its history, its checkpoint's weights as the best so far."""
    if run.prior is None:
        return None
    metres = float(run.arm.scale) if getattr(run.arm, "unit", "m") == "m" else 1.0
    stop = EarlyStop(metres=metres, patience=RESIDUAL_PATIENCE)
    scored = [h for h in run.history if isinstance(h.get("val_score"), (int, float)) and math.isfinite(h["val_score"])]
    if scored:
        best = min(scored, key=lambda h: h["val_score"])
        stop.best_score, stop.best_epoch = float(best["val_score"]), int(best["epoch"])
        stop.best_state = copy.deepcopy(run.model.state_dict())
    stop.epochs = run.start_epoch
    return stop


def stop_line(summary: dict[str, Any]) -> str:
    """One line for the training log and ``dcmik info``: the criterion, the best epoch and the epochs run."""
    return (
        f"{summary['criterion']}: best {summary['best_score']:.4g} at epoch {summary['best_epoch']} of "
        f"{summary['epochs_run']} run (patience {summary['patience']}); weights of epoch {summary['best_epoch']}"
    )
