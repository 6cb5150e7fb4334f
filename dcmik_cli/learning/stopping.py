"""How a residual's training (``dcmik train --prior``) is held to its prior: it starts at the zero
correction, can be pulled back toward it by a decay sized by the data count, and stops early on the
held-out pose error.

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

**Epoch 0 is the prior alone.** Before the first epoch the same rows score the prior with no correction
(:func:`zero_correction`: the network's output layer zero, its bias the negated normalised mean, so its
correction is exactly nothing), and that is the score to beat: a residual whose every epoch is worse on
the held-out rows than its prior (a calibrated arm already at the tracker's noise, say, where the network
can only learn the noise) is saved as the prior itself. An epoch is a candidate only where it beats the
prior **row by row**: the mean over the validation rows of its per-row score (mm + mrad) less the prior's
is below zero by more than :data:`PRIOR_MARGIN_SE` standard errors of that paired difference — on a few
dozen noisy rows a lower median alone is often luck (on a calibrated Panda at the noise floor, 50
validation rows chose a first epoch 4 % worse than the prior on rows it never saw). The first epoch's
record carries the prior's score (``val_prior_score``), and the summary the prior's errors.

Under torchrun the errors are rank 0's (it gathers every validation row), and the score reaches every
rank, so all stop in the same epoch. A resumed run takes its best score from the history and the
checkpoint's weights as the best so far.

**The start and the pull toward it (shrinkage).** A new residual's network starts at the zero correction
(:func:`zero_correction` of its seeded init: the prior's pose, to the float rounding of ``out_mean``), so that
it leaves "no correction" only as far as the data ask. Training still works from there: the output layer's
gradient is the loss's error times the hidden state, not zero, and after its first step the hidden layers get
gradient through it. Every optimizer step is followed by a **decoupled** pull toward that start (L2-SP's
target, AdamW's form): ``θ ← θ − lr · λ · (θ − θ₀)`` over every trainable parameter, ``λ = K / n`` (``K`` =
``residual_shrink``, default :data:`RESIDUAL_SHRINK`, measured in ``reports/realarm/learning.md``; ``n`` the
training rows; ``K = 0`` turns it off; under the paper schedule, whose gradient is a batch's sum, × the
batch's rows). Why decoupled, not ``λ Σ‖θ − θ₀‖²`` in the loss: from the zero correction the hidden layers'
data gradient is zero (the output layer is) and then small, and Adam divides every gradient by its own running
scale, so a loss penalty's gradient, however small ``λ``, turns into full-sized steps back to ``θ₀`` for
exactly the weights that have yet to learn (the decoupled pull weighs ``lr · λ`` per step whatever the
gradient's scale; under SGD the two are the same). Measured once (one seed, so not separated from chance): on
the payload plant's 3,000 random poses the loss penalty at K = 0.1 (λ = 4e-5) kept the training loss flat for
ten epochs and the prior alone was kept. Under torchrun every rank applies the pull to the same weights, so
they stay equal. **The default is K = 0** (no pull, the zero-correction start alone): no K > 0 did better than
K = 0 on the real-arm cells measured. The recorded ``train_loss`` is the data term.
``train_config["shrinkage"]`` records ``K``, ``n``, ``λ`` and the start; a resumed run takes ``θ₀`` from the
checkpoint's training state (``resume["anchor"]``). ``--init-from`` a residual keeps that model's weights as
its start and ``θ₀``.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from dcmik_cli.errors import DcmikError, ref
from dcmik_cli.learning import distributed
from dcmik_cli.settings import non_negative

RESIDUAL_PATIENCE = 10  # epochs without a lower held-out score before a residual's run stops
PRIOR_MARGIN_SE = 2.0  # an epoch beats the prior alone by this many standard errors of the paired row difference
CRITERION = "held-out position error median (mm) + rotation error median (mrad)"
RESIDUAL_SHRINK = 0.0  # K of λ = K / n: off; no K > 0 did better on the real-arm cells (reports/realarm/learning.md)
SHRINK_KIND = "decoupled decay toward the start (L2-SP), lr·λ per step, λ = K / n"
SHRINK_HELP = (
    f"residual ({ref('prior')}): K of the pull toward the zero correction, lr·λ per step, λ = K / training rows "
    f"(default {RESIDUAL_SHRINK:g}{': none' if not RESIDUAL_SHRINK else '; 0: none'})"
)


@dataclass
class EarlyStop:
    """The best epoch so far of a residual's run, by :data:`CRITERION`."""

    metres: float  # metres per arm length of the model's arm
    patience: int = RESIDUAL_PATIENCE
    best_score: float = math.inf
    best_epoch: int = 0
    epochs: int = 0
    best_state: dict[str, Any] | None = field(default=None, repr=False)
    prior_score: float | None = None  # epoch 0's: the prior alone
    prior_errors: dict[str, float] | None = None
    prior_rows: np.ndarray | None = field(default=None, repr=False)  # per-row mm + mrad of the prior alone

    def score(self, errors: dict[str, float]) -> float:
        """mm + mrad of one epoch's validation :func:`~dcmik_cli.learning.training.error_summary`."""
        if "val_pos_median" not in errors:
            return math.nan
        return errors["val_pos_median"] * self.metres * 1e3 + errors["val_rot_median"] * 1e3

    def row_scores(self, rows: dict[str, np.ndarray]) -> np.ndarray:
        """Per-row mm + mrad of the validation's per-row errors (arm lengths and radians)."""
        return np.asarray(rows["pos"]) * self.metres * 1e3 + np.asarray(rows["rot"]) * 1e3

    def beats_prior(self, rows: dict[str, np.ndarray] | None) -> bool:
        """Whether these per-row errors are below the prior alone's by more than :data:`PRIOR_MARGIN_SE`
        standard errors of the paired difference (no prior scored, or no rows: yes)."""
        if self.prior_rows is None or rows is None or len(self.prior_rows) != len(rows["pos"]):
            return True
        d = self.row_scores(rows) - self.prior_rows
        se = float(np.std(d, ddof=1) / math.sqrt(len(d))) if len(d) > 1 else 0.0
        return bool(np.mean(d) + PRIOR_MARGIN_SE * se < 0.0)

    def update(
        self, model: Any, epoch: int, errors: dict[str, float], rows: dict[str, np.ndarray] | None = None
    ) -> float:
        """Record ``epoch``'s score (rank 0's, on every rank); keep the weights when it is the best and
        beats the prior alone row by row (``rows``: rank 0's per-row errors)."""
        main = distributed.is_main()
        value = distributed.all_reduce_mean(self.score(errors) if main else 0.0, 1.0 if main else 0.0)
        beats = distributed.all_reduce_mean(float(main and self.beats_prior(rows)), 1.0 if main else 0.0) > 0.5
        self.epochs = epoch
        if value < self.best_score and beats:
            self.best_score, self.best_epoch = value, epoch
            self.best_state = copy.deepcopy(model.state_dict())
        return value

    def baseline(self, model: Any, validate: Any) -> float:
        """Score the prior alone (``model`` with :func:`zero_correction`; ``validate()`` the validation's
        :func:`~dcmik_cli.learning.training.error_summary` and per-row errors) as epoch 0, the best so far;
        ``model`` is left as it was."""
        initial = copy.deepcopy(model.state_dict())
        zero = zero_correction(model)
        model.load_state_dict(zero)
        try:
            errors, rows = validate()
        finally:
            model.load_state_dict(initial)
        main = distributed.is_main()
        value = distributed.all_reduce_mean(self.score(errors) if main else 0.0, 1.0 if main else 0.0)
        self.prior_score = value
        if main:
            self.prior_errors = dict(errors)
            self.prior_rows = None if rows is None else self.row_scores(rows)
        if value < self.best_score:
            self.best_score, self.best_epoch, self.best_state = value, 0, zero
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
        out = {
            "criterion": CRITERION,
            "patience": self.patience,
            "best_epoch": self.best_epoch,
            "best_score": self.best_score,
            "epochs_run": self.epochs,
            "weights": f"epoch {self.best_epoch}" if self.best_epoch else "the prior alone (no epoch beat it)",
        }
        if self.prior_score is not None:
            out["prior_score"] = self.prior_score
            out["prior_errors"] = self.prior_errors
        return out


def zero_correction(model: Any) -> dict[str, Any]:
    """The state of a residual's network (a :class:`~dcmik_cli.learning.model.PoseModel`) whose output is
    exactly zero, its normalisation kept: the output layer's weights zero and its bias ``-out_mean / out_std``
    (training can go on from it: the layer's gradient is not zero)."""
    state = copy.deepcopy(model.state_dict())
    state["out.weight"].zero_()
    state["out.bias"].copy_(-state["out_mean"] / state["out_std"])
    return state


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
        prior = [h["val_prior_score"] for h in run.history if isinstance(h.get("val_prior_score"), (int, float))]
        if prior:
            stop.prior_score = float(prior[0])
            if stop.prior_score < stop.best_score:  # the checkpoint holds the prior alone
                stop.best_score, stop.best_epoch = stop.prior_score, 0
    stop.epochs = run.start_epoch
    return stop


def stop_line(summary: dict[str, Any]) -> str:
    """One line for the training log and ``dcmik info``: the criterion, the best epoch and the epochs run."""
    prior = summary.get("prior_score")
    against = "" if prior is None else f" (the prior alone: {prior:.4g})"
    if not summary["best_epoch"]:
        return (
            f"{summary['criterion']}: no epoch of {summary['epochs_run']} run beat the prior alone{against} "
            f"(patience {summary['patience']}); kept: the prior, a zero correction"
        )
    return (
        f"{summary['criterion']}: best {summary['best_score']:.4g} at epoch {summary['best_epoch']} of "
        f"{summary['epochs_run']} run{against} (patience {summary['patience']}); "
        f"weights of epoch {summary['best_epoch']}"
    )


@dataclass
class Shrink:
    """The decoupled pull of a residual's run toward its start ``θ₀``: ``lr · λ`` per step, ``λ = constant / rows``."""

    constant: float  # K (residual_shrink)
    rows: int  # n: the training rows (all ranks')
    anchor: list[Tensor] = field(repr=False)  # θ₀, one tensor per trainable parameter, in parameters() order
    start: str = "the zero correction"

    @property
    def strength(self) -> float:
        """λ = K / n."""
        return self.constant / max(self.rows, 1)

    @property
    def active(self) -> bool:
        """Whether the pull is on (K > 0)."""
        return bool(self.constant > 0 and self.anchor)

    @torch.no_grad()
    def decay(self, params: list[Tensor], rate: float) -> None:
        """One decoupled step toward the start after the optimizer's: ``θ ← θ − rate · λ · (θ − θ₀)``
        (``rate`` the step's learning rate, times the batch's rows where its gradient is their sum)."""
        factor = min(1.0, rate * self.strength)
        for p, a in zip(params, self.anchor, strict=True):
            p.sub_((p - a) * factor)

    def state(self, model: Any) -> dict[str, Tensor]:
        """``resume["anchor"]``: θ₀ by the name of ``model``'s trainable parameter."""
        names = [n for n, p in model.named_parameters() if p.requires_grad]
        return {n: a.detach().cpu().clone() for n, a in zip(names, self.anchor, strict=True)}

    def summary(self) -> dict[str, Any]:
        """``train_config["shrinkage"]``."""
        return {"kind": SHRINK_KIND, "K": self.constant, "n": self.rows, "lambda": self.strength, "start": self.start}

    def record(self) -> dict[str, Any]:
        """``{"shrinkage": summary()}``: the entry of ``train_config``."""
        return {"shrinkage": self.summary()}


def check_shrink(name: str, value: Any) -> None:
    """``residual_shrink``: ``None`` (the default K) or a finite number of at least 0."""
    if value is not None:
        non_negative(name, value)


def shrink_constant(configured: float | None, prior: Any, resumed: bool) -> float | None:
    """K of a run: ``None`` without a prior (no residual), the configured one, else the default (a run
    resumed from a checkpoint written before the setting existed: 0, as it was trained)."""
    if prior is None:
        return None
    if configured is not None:
        return float(configured)
    return 0.0 if resumed else RESIDUAL_SHRINK


def shrink_of(run: Any, checkpoint: dict[str, Any] | None) -> Shrink | None:
    """The pull of ``run`` (a residual's, else ``None``; K = ``run.config.residual_shrink``): θ₀ the
    model's weights now (a new run), or the ``checkpoint``'s ``resume["anchor"]`` (a resumed run: checked
    against the model's parameters); K = 0 keeps no anchor and pulls nothing."""
    k = run.config.residual_shrink
    if run.prior is None or k is None:
        return None
    named = [(n, p) for n, p in run.model.named_parameters() if p.requires_grad]
    record = (checkpoint or {}).get("train_config")
    record = record.get("shrinkage") if isinstance(record, dict) else None
    if isinstance(record, dict) and isinstance(record.get("start"), str):
        start = record["start"]
    else:
        start = f"the model {run.config.init_from}" if run.config.init_from else "the zero correction"
    if not k:
        anchor: list[Tensor] = []
    elif checkpoint is None:
        anchor = [p.detach().clone() for _, p in named]
    else:
        stored = (checkpoint.get("resume") or {}).get("anchor")
        ok = isinstance(stored, dict) and all(
            isinstance(stored.get(n), Tensor) and stored[n].shape == p.shape and bool(torch.isfinite(stored[n]).all())
            for n, p in named
        )
        if not ok:
            raise DcmikError(f"{ref('resume')}: the checkpoint's training state has no usable shrinkage anchor")
        anchor = [stored[n].to(device=p.device, dtype=p.dtype) for n, p in named]
    return Shrink(float(k), len(run.split.u_train), anchor, start)


def shrink_line(summary: dict[str, Any]) -> str:
    """One line for the training log and ``dcmik info``: the pull's K, n and λ (or that it is off)."""
    if not summary.get("K"):
        return f"none (K = 0; started at {summary.get('start', 'the zero correction')})"
    return (
        f"{summary['kind']}: K {summary['K']:g} / n {summary['n']:,} = λ {summary['lambda']:.4g} "
        f"(toward {summary['start']})"
    )
