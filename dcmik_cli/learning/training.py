"""Training the forward model (``dcmik train``): data split, normalisation, schedules, checkpoints.

- A seeded ``val_fraction`` of the rows is held out; the normalisation (per step feature of the input, per pose
  component of the output) is fitted on the training rows and stored in the model's buffers. The loss is the MSE of
  the *normalised* outputs; the reported validation MSE is in real pose units (mean over the 9 components,
  docs/design.md §4), and every epoch also records the validation pose error a roboticist reads
  (:func:`error_summary`: position median and p95 in arm lengths, orientation in radians; ``dcmik train``, ``info``
  and ``eval`` show mm and degrees).
- The schedule (``paper``, ``default``: :mod:`dcmik_cli.learning.schedules`) gives the length of the run, every
  batch's learning rate, the optimizer, the gradient's sum or mean over a batch and the clip.
- ``init_from``: a checkpoint of the same cell and step width and any joint count (curriculum). Its weights *and its
  normalisation* are kept, so training starts from the function it learned.
- After every epoch the checkpoint is written atomically, with the optimizer state and the epoch count under
  ``"resume"``, so that ``resume`` continues an interrupted run and an interrupt or a diverging (NaN / inf) loss
  leaves the last good epoch on disk.
- Several processes (``torchrun``, :mod:`dcmik_cli.learning.distributed`): the model is wrapped in
  ``DistributedDataParallel``. ``batch_size`` is the batch *per process*; the global batch is ``batch_size ×
  processes``, fixed for the whole run (also on ``resume`` under another process count). Every epoch the seeded
  permutation of the training rows (the same on every rank) is cut into global batches, and rank ``r`` takes the
  ``r``-th contiguous part of each; each rank's loss is scaled so that DDP's gradient average is the gradient of the
  mean (default) or sum (paper) over the global batch. So 1 process with batch ``2b`` and 2 processes with batch ``b``
  take the same steps (to rounding). The epoch's loss and the validation MSE (validation rows split over ranks) are
  reduced over ranks, so a NaN on any rank stops every rank in the same epoch; rank 0 alone writes the checkpoint. The
  checkpoint's ``train_config`` then also records ``processes`` and ``global_batch``.
- A residual (``prior``) starts at the zero correction, is pulled back toward it (L2-SP, ``λ = residual_shrink / n``)
  and stops early on the held-out mm + mrad: :mod:`dcmik_cli.learning.stopping`.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from dcmik_cli.data.datasets import read_dataset
from dcmik_cli.errors import DcmikError, FieldError, ref
from dcmik_cli.geometry.arms import Arm
from dcmik_cli.geometry.kinematics import pose_errors
from dcmik_cli.learning import distributed, stopping
from dcmik_cli.learning.checkpoint import (
    check_optimizer_state,
    load_checkpoint,
    model_from_dict,
    read_checkpoint_dict,
    save_checkpoint,
)
from dcmik_cli.learning.model import CELLS, ModelConfig, PoseModel
from dcmik_cli.learning.residual import in_arm_lengths, prior_of_run, residual_arm, residual_targets
from dcmik_cli.learning.schedules import DEFAULT_EPOCHS, PAPER_LRS, PAPER_STAGE_EPOCHS, SCHEDULES, Schedule
from dcmik_cli.limits import MAX_WIDTH
from dcmik_cli.settings import at_least, integer_in, one_of, optional_positive, setting, share, validate

EVAL_BATCH = 8192


def _cell_help() -> str:  # from the registries when the help is shown: a cell or schedule registered later too
    return f"{CELLS.choices()} (default dcm, or {ref('init_from')}'s)"


def _check_width(name: str, value: Any) -> None:
    if value is None or value == "auto":
        return
    if isinstance(value, str):
        raise FieldError(name, f"must be a positive integer or auto, got {value!r}")
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= MAX_WIDTH:
        raise FieldError(name, f"must be auto or an integer in [1, {MAX_WIDTH:,}], got {value!r}")


@dataclass(frozen=True)
class TrainConfig:
    """Settings of one training run. ``None`` means: the schedule's or the ``init_from`` model's.

    Every field is a :func:`~dcmik_cli.settings.setting` (default, bound, help, flag), and ``dcmik
    train``'s options are made from them (docs/design.md §9.3)."""

    cell: str | None = setting(None, _cell_help, check=one_of(lambda: CELLS, optional=True))
    blocks: int | None = setting(None, "blocks per hidden layer (default 24)", check=at_least(1, optional=True))
    cells: int | None = setting(None, "cells per block (default 3)", check=at_least(1, optional=True))
    # mlp: units per layer; None / "auto": the DCM's parameter count matched (the flag's text "12" -> 12)
    width: int | str | None = setting(
        None,
        f"mlp: units per layer, or auto (default: the DCM of {ref('blocks')} x {ref('cells')}' size)",
        check=_check_width,
        option_type=str | None,
    )
    depth: int | None = setting(None, "mlp: hidden layers (default 2)", check=at_least(1, optional=True))
    epochs: int | None = setting(
        None,
        f"epochs (default {DEFAULT_EPOCHS}; paper {PAPER_STAGE_EPOCHS} per stage)",
        check=at_least(1, optional=True),
    )
    schedule: str = setting("default", lambda: SCHEDULES.choices(lambda s: s.summary), check=one_of(lambda: SCHEDULES))
    lr: float | None = setting(None, "peak / first-stage learning rate", check=optional_positive)
    batch_size: int = setting(128, "minibatch size per process (torchrun: × processes in all)", check=at_least(1))
    skip_stages: int = setting(0, "skip the first K learning-rate stages", check=integer_in(0, len(PAPER_LRS) - 1))
    val_fraction: float = setting(0.1, "held-out validation fraction", check=share)
    seed: int = setting(0, "random seed", check=at_least(0))
    init_from: str | None = setting(None, "start from this model (curriculum)", option_type=Path | None)
    # a URDF: learn the residual over its kinematics (dcmik_cli.learning.residual)
    prior: str | None = setting(None, "a URDF (nominal or calibrated): learn the residual over its kinematics")
    prior_ee_link: str | None = setting(None, "the prior URDF's end-effector link")
    residual_shrink: float | None = setting(None, stopping.SHRINK_HELP, check=stopping.check_shrink)  # λ = K / n

    def __post_init__(self) -> None:
        if isinstance(self.width, str) and self.width.isdigit():
            object.__setattr__(self, "width", int(self.width))  # the flag's text
        if isinstance(self.init_from, os.PathLike):
            object.__setattr__(self, "init_from", os.fspath(self.init_from))
        validate(self)

    @property
    def total_epochs(self) -> int:
        if self.epochs is not None:
            return int(self.epochs)
        return self.schedule_rules.epochs(self)

    @property
    def schedule_rules(self) -> type[Schedule]:
        """The :class:`~dcmik_cli.learning.schedules.Schedule` named by ``schedule``."""
        return SCHEDULES[self.schedule]

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_json(d: dict[str, Any]) -> TrainConfig:
        known = {f.name for f in fields(TrainConfig)}
        try:
            return TrainConfig(**{k: v for k, v in d.items() if k in known})
        except TypeError as exc:
            raise DcmikError(f"malformed training configuration: {exc}") from None


def learning_rate(config: TrainConfig, epoch: int, step: int, steps_per_epoch: int) -> float:
    """The learning rate of batch ``step`` (0-based) of ``epoch`` (0-based), by the config's schedule."""
    return config.schedule_rules.learning_rate(config, epoch, step, steps_per_epoch)


def make_optimizer(config: TrainConfig, model: PoseModel) -> torch.optim.Optimizer:
    params = [p for p in model.parameters() if p.requires_grad]
    # The fused (single-kernel) optimizers are several times faster per step on CPU and CUDA.
    fused = all(p.device.type in ("cpu", "cuda") and p.dtype == torch.float32 for p in params)
    return config.schedule_rules.optimizer(config, params, fused)


@dataclass(frozen=True)
class Split:
    """Normalised training and validation tensors (float32, on the training device)."""

    u_train: Tensor  # (n, T, w) normalised step inputs
    y_train: Tensor  # (n, 9) normalised poses
    u_val: Tensor
    pose_val: Tensor  # (m, 9) real poses
    prior_val: Tensor | None = None  # (m, 9) a residual model's prior poses: errors are of the composed pose


def split_indices(n: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Seeded (train, val) row indices; at least one row each."""
    if n < 2:
        raise DcmikError(f"the dataset has {n} row(s); training needs at least 2 (train and validation)")
    n_val = min(n - 1, max(1, round(val_fraction * n)))
    perm = np.random.default_rng(seed).permutation(n)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


def fit_normalisation(model: PoseModel, q: np.ndarray, pose: np.ndarray) -> None:
    w = model.config.step_width
    steps = q.reshape(len(q), -1, w)
    model.set_normalisation(
        torch.from_numpy(steps.mean(axis=(0, 1))),
        torch.from_numpy(steps.std(axis=(0, 1))),
        torch.from_numpy(pose.mean(axis=0)),
        torch.from_numpy(pose.std(axis=0)),
    )


def make_split(
    model: PoseModel,
    q: np.ndarray,
    pose: np.ndarray,
    train_idx: np.ndarray,
    val_idx: np.ndarray,
    device: torch.device,
) -> Split:
    with torch.no_grad():
        qt = torch.from_numpy(q).to(device=device, dtype=torch.float32)
        pt = torch.from_numpy(pose).to(device=device, dtype=torch.float32)
        u = model.normalise_input(qt)
        y = (pt - model.out_mean) / model.out_std
        ti = torch.from_numpy(train_idx).to(device)
        vi = torch.from_numpy(val_idx).to(device)
        return Split(
            u_train=u[ti].contiguous(),
            y_train=y[ti].contiguous(),
            u_val=u[vi].contiguous(),
            pose_val=pt[vi].contiguous(),
        )


@torch.no_grad()
def validation_errors(
    model: PoseModel, u: Tensor, pose: Tensor, prior: Tensor | None = None
) -> tuple[float, np.ndarray, np.ndarray]:
    """``(pose MSE, pos_err (m,), rot_err (m,))`` of the model on ``m`` validation rows ``u (m, T, w)``
    with true poses ``pose (m, 9)``: the MSE in real pose units (the mean over rows and the 9
    components), each row's position error in arm lengths and orientation error in radians
    (:func:`~dcmik_cli.geometry.kinematics.pose_errors`, the predicted axes orthonormalised), in float64. A
    residual model's ``pose`` are corrections: both sides are composed with ``prior (m, 9)`` for the
    errors (:func:`dcmik_cli.learning.residual.compose`)."""
    was_training = model.training
    model.eval()
    total = torch.zeros((), dtype=torch.float64, device=u.device)
    pos, rot = [], []
    for i in range(0, len(u), EVAL_BATCH):
        est = model.denormalise_output(model.core(u[i : i + EVAL_BATCH])).double()
        true = pose[i : i + EVAL_BATCH].double()
        total += ((est - true) ** 2).sum()
        if prior is not None:
            from dcmik_cli.learning.residual import compose

            ref = prior[i : i + EVAL_BATCH].double()
            est, true = compose(ref, est), compose(ref, true)
        pe, re = pose_errors(est, true)
        pos.append(pe.cpu())
        rot.append(re.cpu())
    model.train(was_training)
    mse = float(total) / (len(u) * pose.shape[1])
    cat = (lambda parts: torch.cat(parts).numpy()) if pos else (lambda parts: np.zeros(0))
    return mse, cat(pos), cat(rot)


def validation_mse(model: PoseModel, u: Tensor, pose: Tensor) -> float:
    """Pose MSE in real units: the mean over rows and the 9 components."""
    return validation_errors(model, u, pose)[0]


def error_summary(pos_err: np.ndarray, rot_err: np.ndarray) -> dict[str, float]:
    """The validation error a roboticist reads, as recorded in every epoch of a checkpoint's history:
    ``val_pos_median``, ``val_pos_p95`` (arm lengths: × ``arm.scale`` for metres) and
    ``val_rot_median``, ``val_rot_p95`` (radians), of per-row errors ``(m,)``."""
    if len(pos_err) == 0:
        return {}
    return {
        "val_pos_median": float(np.median(pos_err)),
        "val_pos_p95": float(np.percentile(pos_err, 95)),
        "val_rot_median": float(np.median(rot_err)),
        "val_rot_p95": float(np.percentile(rot_err, 95)),
    }


class TrainingInterrupted(Exception):  # noqa: N818 - not an error: the user pressed Ctrl-C
    """Ctrl-C during training; ``epoch`` epochs are saved in ``path`` (0: nothing saved)."""

    def __init__(self, epoch: int, path: Path) -> None:
        super().__init__(f"interrupted after epoch {epoch}")
        self.epoch, self.path = epoch, path


class TrainingDiverged(DcmikError):  # noqa: N818 - reads better than ...Error
    """The loss became NaN or infinite; the last good checkpoint (if any) is kept."""


@dataclass(frozen=True)
class TrainResult:
    model: PoseModel
    arm: Arm
    config: TrainConfig
    history: list[dict[str, Any]]
    out: Path
    start_epoch: int  # epochs already done before this call (resume)
    seconds: float
    train_rows: int
    val_rows: int
    processes: int = 1  # torchrun's world size of this call
    global_batch: int = 0  # rows per optimizer step over all processes (config.batch_size × processes)
    early_stopping: dict[str, Any] | None = None  # a residual's (learning/stopping.py): criterion, best epoch
    shrinkage: dict[str, Any] | None = None  # a residual's (learning/stopping.py): K, n, λ


@dataclass
class _Run:
    """Everything a run needs, built before any output is written (so bad input writes nothing)."""

    config: TrainConfig
    model: PoseModel
    arm: Arm
    optimizer: torch.optim.Optimizer
    split: Split
    history: list[dict[str, Any]]
    start_epoch: int
    info: dict[str, Any]
    global_batch: int  # rows per optimizer step over all processes
    net: Callable[[Tensor], Tensor] | None = None  # the training forward: model.core, or its DDP wrapper
    prior: Any = None  # the kinematic prior of a residual model (dcmik_cli.learning.residual.Prior), saved with it
    shrink: Any = None  # a residual's L2 pull toward its start (dcmik_cli.learning.stopping.Shrink)


def _global_batch(stored: dict[str, Any], config: TrainConfig) -> int:
    """The global batch of a run being resumed: recorded by several processes, else the batch of one."""
    value = stored.get("global_batch")
    return value if isinstance(value, int) and not isinstance(value, bool) and value >= 1 else int(config.batch_size)


def _resolve_architecture(config: TrainConfig, arm: Arm, init: ModelConfig | None, path: str | None) -> ModelConfig:
    if init is None:
        mc = ModelConfig(
            cell=config.cell or "dcm",
            blocks=config.blocks or 24,
            cells=config.cells or 3,
            step_width=arm.step_width,
        )
        return CELLS[mc.cell].configure(mc, config, arm)  # a feed-forward cell: width, depth, this arm's joints
    if init.step_width != arm.step_width:
        raise DcmikError(
            f"{ref('init_from')} {path} has step width {init.step_width}, the data's arm has {arm.step_width}"
        )
    if init.angles and init.angles != CELLS[init.cell].configure(init, config, arm).angles:
        raise DcmikError(
            f"the model to start from ({path}) is a feed-forward model of {len(init.angles)} joint values, "
            f"of other types or number than the data's arm ({arm.dof}); it takes no curriculum"
        )
    for name in ("cell", "blocks", "cells", "width", "depth"):
        wanted = getattr(config, name)
        if wanted is not None and wanted != "auto" and wanted != getattr(init, name):
            raise DcmikError(
                f"{ref('init_from')} {path} has {name} {getattr(init, name)!r}, but {ref(name)} {wanted!r} was given"
            )
    return init


def _prepare(data: str | os.PathLike[str], out: Path, config: TrainConfig, device: torch.device, resume: bool) -> _Run:
    ds = read_dataset(data)
    arm = ds.arm
    history: list[dict[str, Any]] = []
    start_epoch = 0
    init = prior = None
    if resume:
        d = read_checkpoint_dict(out) if out.is_file() else None
        if d is None:
            raise DcmikError(f"{ref('resume')}: no checkpoint at {out} to continue")
        state = d.get("resume")
        if not isinstance(state, dict) or "optimizer" not in state or "epoch" not in state:
            raise DcmikError(f"{ref('resume')}: {out} holds no training state to continue from")
        stored = TrainConfig.from_json(d.get("train_config", {}))
        if "prior" in d:  # a residual's arm: the prior's name and reach (or, written before, the data's)
            from dcmik_cli.learning.residual import prior_from_json

            prior = prior_from_json(d["prior"], ds.arm, str(out))
            arm, prior = residual_arm(ds.arm, prior) if not ds.arm.same_json(d["arm"]) else (ds.arm, prior)
        if not arm.same_json(d["arm"]) or state.get("rows") != len(ds):
            raise DcmikError(f"{ref('resume')}: {data} is not the dataset that {out} was trained on")
        config = stored if config.epochs is None else replace(stored, epochs=config.epochs)
        global_batch = _global_batch(d.get("train_config", {}), stored)
        # The global batch (the schedule) stays; the per-process batch follows the process count.
        config = replace(config, batch_size=max(1, math.ceil(global_batch / distributed.world_size())))
        recorded = "global_batch" in d.get("train_config", {})
        model = model_from_dict(d, out, device).train()
        history = list(d.get("history", []))
        start_epoch = int(state["epoch"])
    else:
        torch.manual_seed(config.seed)
        init = load_checkpoint(config.init_from, device) if config.init_from else None
        prior = prior_of_run(config, arm, init)
        if prior is not None:  # the data in the prior's units: radians within its limits, metres within its reach
            prior.check_data(ds.q, ds.pose, arm, f"{ref('data')} {data}")
            arm, prior = residual_arm(arm, prior)  # a measured arm takes the prior's name and reach
        if init is not None:  # a nominal model onto its measured twin
            from dcmik_cli.data.measurements import check_init_arm

            check_init_arm(init.arm, arm, config.init_from)
        mc = _resolve_architecture(config, arm, init.config if init else None, config.init_from)
        config = replace(
            config, cell=mc.cell, blocks=mc.blocks, cells=mc.cells, width=mc.width or None, depth=mc.depth or None
        )
        model = PoseModel(mc).to(device)
        global_batch, recorded = config.batch_size * distributed.world_size(), False
    config = replace(config, residual_shrink=stopping.shrink_constant(config.residual_shrink, prior, resume))
    train_idx, val_idx = split_indices(len(ds), config.val_fraction, config.seed)
    pose = ds.pose
    if prior is not None:  # the network learns what the prior's kinematics miss, in the model arm's lengths
        pose = residual_targets(prior, ds.q, in_arm_lengths(ds.pose, ds.arm, arm))
    if not resume:
        if init is not None:
            model.load_state_dict(getattr(init.model, "net", init.model).state_dict())  # weights and normalisation
        else:
            fit_normalisation(model, ds.q[train_idx], pose[train_idx])
            if prior is not None:  # a residual starts at the zero correction: the prior's pose (stopping.py)
                model.load_state_dict(stopping.zero_correction(model))
    model.train()
    split = make_split(model, ds.q, pose, train_idx, val_idx, device)
    if prior is not None:
        with torch.no_grad():
            prior_val = prior.pose9(torch.from_numpy(ds.q[val_idx])).to(device=device, dtype=torch.float32)
        split = replace(split, prior_val=prior_val)
    optimizer = make_optimizer(config, model)
    if resume:
        check_optimizer_state(state["optimizer"], optimizer, out)  # hook: bad shapes segfault
        try:
            optimizer.load_state_dict(state["optimizer"])
        except (ValueError, KeyError, TypeError) as exc:
            raise DcmikError(f"{ref('resume')}: {out} has an unusable optimizer state ({exc})") from None
    info: dict[str, Any] = {
        "data": str(data),
        "rows": len(ds),
        "train_rows": len(train_idx),
        "val_rows": len(val_idx),
    }
    if distributed.world_size() > 1 or recorded:  # one process records exactly what it always did
        info.update(processes=distributed.world_size(), global_batch=global_batch)
    run = _Run(config, model, arm, optimizer, split, history, start_epoch, info, global_batch, prior=prior)
    run.shrink = stopping.shrink_of(run, d if resume else None)  # θ₀: the start, or a resumed run's stored one
    return run


def _train_epoch(
    run: _Run, epoch: int, on_batch: Callable[[int, int, float], None] | None
) -> tuple[float, float, float]:
    """One pass over the training rows; returns ``(mean loss over this rank's rows, last lr, seconds)``.

    ``run.global_batch`` rows per step; with several processes this rank takes its contiguous part of
    each global batch (see the module docstring for the loss scaling).
    """
    model, opt, split, config = run.model, run.optimizer, run.split, run.config
    schedule = config.schedule_rules
    net = run.net if run.net is not None else model.core
    n, bs = len(split.u_train), run.global_batch
    world = distributed.world_size()
    steps = math.ceil(n / bs)
    g = torch.Generator().manual_seed(config.seed * 1_000_003 + epoch)
    perm = torch.randperm(n, generator=g).to(split.u_train.device)
    total = torch.zeros((), dtype=torch.float64, device=split.u_train.device)
    lr = 0.0
    params = [p for p in model.parameters() if p.requires_grad]
    seen = 0  # rows this rank has trained on in this epoch
    start = time.perf_counter()
    for step in range(steps):
        idx = perm[step * bs : (step + 1) * bs]
        # DDP averages the W ranks' gradients: rank r's mean loss over its n_r rows is scaled by
        # W·n_r/B (the mean over the global batch of B rows) or W·n_r (the sum: paper schedule). A
        # rank without rows (a last batch smaller than W) still joins the all-reduce, one row at weight 0.
        scale, rows = 1.0, len(idx)
        weight = rows if schedule.sums_gradient else 1  # the global batch's loss: its sum (paper) or mean
        if world > 1:
            lo, hi = distributed.rank_part(len(idx))
            global_rows, rows = len(idx), hi - lo
            idx = idx[lo:hi] if rows else idx[:1]
            scale = world * rows / (1 if schedule.sums_gradient else global_rows)
        lr = learning_rate(config, epoch, step, steps)
        for group in opt.param_groups:
            group["lr"] = lr
        opt.zero_grad(set_to_none=True)
        loss = torch.nn.functional.mse_loss(net(split.u_train[idx]), split.y_train[idx])
        # The paper's rates are online (per-sample) rates: its minibatch gradient is the sum of the
        # per-sample gradients. Adam (default) is scale-free and uses the mean.
        loss_grad = loss * (scale if world > 1 else len(idx) if schedule.sums_gradient else 1.0)
        loss_grad.backward()
        if schedule.clip is not None:
            torch.nn.utils.clip_grad_norm_(params, schedule.clip, foreach=True)
        opt.step()
        if run.shrink is not None and run.shrink.active:  # decoupled: lr·λ·(θ − θ₀), as the batch's loss weighs
            run.shrink.decay(params, lr * weight)
        total += loss.detach() * rows
        seen += rows
        if on_batch is not None and (step % 16 == 15 or step == steps - 1):
            # this rank's running loss (no collective for a progress bar)
            on_batch(step + 1, steps, float(total) / max(seen, 1))
    return float(total) / max(seen, 1), lr, time.perf_counter() - start


def _validation(run: _Run) -> tuple[float, dict[str, float], dict[str, np.ndarray] | None]:
    """The validation pose MSE of all ranks' validation rows (each rank scores its contiguous part) and,
    on rank 0, their :func:`error_summary` and per-row errors ``{"pos", "rot"}`` (empty and ``None`` on the
    other ranks)."""
    u, pose, prior = run.split.u_val, run.split.pose_val, run.split.prior_val
    if distributed.world_size() == 1:
        mse, pos_err, rot_err = validation_errors(run.model, u, pose, prior)
        return mse, error_summary(pos_err, rot_err), {"pos": np.asarray(pos_err), "rot": np.asarray(rot_err)}
    part = distributed.shard(len(u))
    rows = part.stop - part.start
    mine = None if prior is None else prior[part]
    local, pos_err, rot_err = validation_errors(run.model, u[part], pose[part], mine) if rows else (0.0, [], [])
    errors = distributed.gather_rows({"pos": np.asarray(pos_err), "rot": np.asarray(rot_err)})
    summary = error_summary(errors["pos"], errors["rot"]) if errors is not None else {}
    return distributed.all_reduce_mean(local, rows), summary, errors


def _prior_extra(run: _Run) -> dict[str, Any]:
    return {} if run.prior is None else {"prior": run.prior.to_json()}


def _resume_state(run: _Run, epoch: int) -> dict[str, Any]:
    anchor = {"anchor": run.shrink.state(run.model)} if run.shrink is not None and run.shrink.active else {}
    return {"epoch": epoch, "optimizer": run.optimizer.state_dict(), "rows": run.info["rows"], **anchor}


def train_model(
    data: str | os.PathLike[str],
    out: str | os.PathLike[str],
    config: TrainConfig,
    device: str | torch.device = "cpu",
    resume: bool = False,
    on_start: Callable[[_Run], None] | None = None,
    on_epoch: Callable[[dict[str, Any]], None] | None = None,
    on_batch: Callable[[int, int, float], None] | None = None,
) -> TrainResult:
    """Train (or continue training) a forward model on a gen-data file and save it to ``out``.

    Raises :class:`DcmikError` on bad input (before anything is written), :class:`TrainingDiverged`
    when the loss stops being finite and :class:`TrainingInterrupted` on Ctrl-C. Under torchrun
    (:func:`dcmik_cli.learning.distributed.init_from_env` called first) every rank calls this with the same
    arguments; each gets the same result, rank 0 alone writes ``out``, and a peer that dies raises
    :class:`dcmik_cli.learning.distributed.PeerFailure`. The callbacks are best given on rank 0 only.
    """
    out = Path(out)
    device = torch.device(device)
    run = _prepare(data, out, config, device, resume)
    config = run.config
    train_config = {**config.to_json(), **run.info, **({} if run.shrink is None else run.shrink.record())}
    world = distributed.world_size()
    if world > 1:
        run.net = distributed.data_parallel(run.model, device)
    if on_start is not None:
        on_start(run)
    began = time.perf_counter()
    done = run.start_epoch
    local_rows = distributed.local_rows(len(run.split.u_train), run.global_batch)
    stop = stopping.early_stop_of(run)  # a residual's: on the held-out mm + mrad (learning/stopping.py)
    if stop is not None and run.start_epoch == 0:  # epoch 0: the prior alone, the score to beat
        stop.baseline(run.model, lambda: _validation(run)[1:])
    try:
        for epoch in range(run.start_epoch, config.total_epochs):
            epoch_start = time.perf_counter()
            with distributed.peer_guard():
                loss, lr, seconds = _train_epoch(run, epoch, on_batch)
                loss = distributed.all_reduce_mean(loss, local_rows)  # every rank: the same loss
                val, errors, val_rows = _validation(run) if math.isfinite(loss) else (math.nan, {}, None)
            if not (math.isfinite(loss) and math.isfinite(val)):
                kept = f"kept the last good checkpoint (epoch {done}) at {out}" if done else "nothing was saved"
                raise TrainingDiverged(
                    f"training diverged in epoch {epoch + 1} (train loss {loss:.4g}, val MSE {val:.4g}); "
                    f"{kept}; try a smaller {ref('lr')}"
                )
            record = {
                "epoch": epoch + 1,
                "train_loss": loss,
                "val_mse": val,
                **errors,  # the validation pose error in arm lengths and radians (error_summary)
                "lr": lr,
                "seconds": time.perf_counter() - epoch_start,
                "samples_per_s": len(run.split.u_train) / max(seconds, 1e-9),
            }
            if stop is not None:
                if epoch == 0 and stop.prior_score is not None:
                    record["val_prior_score"] = stop.prior_score
                record["val_score"] = stop.update(run.model, epoch + 1, errors, val_rows)
                train_config["early_stopping"] = stop.summary()
            run.history.append(record)
            if distributed.is_main():
                save_checkpoint(
                    out,
                    run.model,
                    run.arm,
                    train_config,
                    run.history,
                    extra={"resume": _resume_state(run, epoch + 1), **_prior_extra(run)},
                )
            done = epoch + 1
            if on_epoch is not None:
                on_epoch(record)
            if stop is not None and stop.done():
                break
        if stop is not None and stop.restore(run.model) and distributed.is_main():  # the best epoch's weights
            extra = {"resume": _resume_state(run, done), **_prior_extra(run)}
            save_checkpoint(out, run.model, run.arm, train_config, run.history, extra=extra)
    except KeyboardInterrupt:
        raise TrainingInterrupted(done, out) from None
    run.model.eval()
    return TrainResult(
        model=run.model,
        arm=run.arm,
        config=config,
        history=run.history,
        out=out,
        start_epoch=run.start_epoch,
        seconds=time.perf_counter() - began,
        train_rows=run.info["train_rows"],
        val_rows=run.info["val_rows"],
        processes=world,
        global_batch=run.global_batch,
        early_stopping=None if stop is None else stop.summary(),
        shrinkage=train_config.get("shrinkage"),
    )
