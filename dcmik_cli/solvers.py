"""Batched inverse kinematics through a learned forward model (DESIGN §6).

Three solvers share one batched loop over every target and every restart at once:

``gradient``
    The paper's method (eqs. 2–4): a forward pass of the model on ``Φ(τ)``, the pose loss
    back-propagated through time to the joint values, and the update
    ``Φ(τ+1) = Φ(τ) − η ∇L + μ (Φ(τ) − Φ(τ−1))`` projected onto the joint limits. With feedback the
    desired output is ``z̃ = y + γ (z − u)``, ``u`` the true pose of ``Φ(τ)`` and ``y`` the model's.
``lm``
    A damped Gauss–Newton (Levenberg–Marquardt) step with the model's Jacobian and the same
    feedback error ``e = z̃ − y``; the damping adapts per target (a step is kept only if it lowers the
    error, otherwise the damping grows and the next iteration retries from the same joints).
``exact``
    The same damped step with the true kinematics' Jacobian and no network: the baseline.

**The gradient loss.** The per-target loss is ``L = ½ (y − z̃)ᵀ M (y − z̃)``, back-propagated through
time once per iteration. Its metric ``M`` (9 × 9, per target) makes ``η`` mean the same on every arm:

- ``metric_every = K > 0`` (default 10): ``M = W½ V (Λ + ε s I)⁻¹ Vᵀ W½``, where ``V Λ Vᵀ`` holds the
  six leading eigenpairs of ``J_w J_wᵀ`` (``J_w = W½ J``, the model's weighted Jacobian, by nine
  vector–Jacobian products), ``s = tr(J_w J_wᵀ) / 6`` and ``ε = 0.01``; refreshed every ``K``
  iterations. At the refresh point the gradient ``Jᵀ M e`` is the damped Gauss–Newton step, so ``η``
  is the fraction of that step taken, whatever the arm's units, number of joints or conditioning:
  ``JᵀWJ`` of a chain or Panda spans two to three decades, and plain gradient descent with
  ``η = 0.2, μ = 0.5`` then reaches 1e-3 arm lengths in only ~5 % of the targets within 300
  iterations, against ~99 % with this metric. Only the six leading directions are kept (fewer with
  fewer free joints): the pose has six degrees of freedom, and the other three directions are the
  axes' unit-length and orthogonality constraints, which no joint moves and which a stale metric
  would amplify by ``1/ε``. Between refreshes an iteration costs one forward and one backward pass,
  as in the paper.
- ``metric_every = 0``: the paper's plain squared loss, ``M = W / s`` with ``s`` taken at the start
  (the mean curvature per pose degree of freedom, so the largest step factor ``η λ_max / s`` is at
  most ``6 η`` and the curvature's growth with ``dof`` is divided out; heavy-ball momentum
  oscillates from ``η ≈ 0.5`` at ``μ = 0.5``, as the paper observes). It descends, but slowly.
- In both, the gradient term of one iteration moves no joint by more than ``STEP_CAP`` (5 %) of its
  range (the whole step is scaled, its direction kept), so a metric taken near a singular
  configuration cannot throw the arm about.

**Weights.** ``W = diag(1, 1, 1, w_r × 6)``, ``w_r = rot_weight = 0.5``: positions are in arm lengths
and the axes are unit vectors, so one radian of joint motion moves both by at most about one unit,
and a small rotation by ``θ`` changes the two encoded axes by ``θ² (1 + n_y²) ∈ [θ², 2θ²]`` in squared
norm — the six orientation rows count a rotation about twice.

**Damping** (``lm``, ``exact``): ``Δ = (JᵀWJ + λ I)⁻¹ JᵀW e`` (Levenberg), in joint units: thanks to the
arm-length normalisation ``JᵀWJ`` is of order one on every arm, so one absolute ``λ`` means the same
on chains and URDF arms, and unlike Marquardt's ``diag(JᵀJ)`` it stays positive definite when a joint
has no effect (a singular configuration, a locked joint). ``λ`` starts at ``damping`` (1e-2), is
divided by 3 after an accepted step and multiplied by 10 after a rejected one, within
``[1e-9, 1e6]``. Arms with more than nine joint values solve the identical 9 × 9 system
``Δ = Jᵀ (J Jᵀ + λ I)⁻¹ e``. A joint at a limit that the step pushes outwards sits that step out
(the step is solved again without it): a merely clamped step crawls along the limits.

**Restarts.** Row ``k·N + i`` of the batch is start ``k`` of target ``i``; row ``i`` starts where
asked (the middle of the limits by default) and runs the method as it is. The ``restarts`` extra rows
start from uniform random joints (locked joints at the base start), and each of them begins again
from new random joints when it stalls: its true pose error falls by less than 10 % in ``patience``
iterations. A row freezes when it succeeds; the restart rows of a target also freeze once any of its
rows has succeeded, while its base row runs on exactly as it would alone. Each row returns the best
pose it visited (the closest pose found: for an unreachable target, or a method without a descent
guarantee), and the best row wins (success first, then the smallest ``pos_err + rot_err``), so
restarts never return a worse answer than the first start alone.

Every quantity reported (errors, success, the curves) is measured with the true kinematics.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from numbers import Real
from typing import Any

import numpy as np
import torch
from torch import Tensor

from dcmik_cli.arms import Arm
from dcmik_cli.errors import DcmikError
from dcmik_cli.kinematics import POSE_DIM, chain_frames, forward_kinematics, pose_errors, sample_joints, urdf_frames

METHODS = ("gradient", "lm", "exact")
POSE_DOF = 6  # degrees of freedom of a pose: the curvature normaliser of the gradient loss
METRIC_EPS = 1e-2  # regularisation of the gradient's Gauss–Newton metric, relative to its mean curvature
STEP_CAP = 0.05  # the gradient term moves no joint by more than this fraction of its range per iteration
LAMBDA_MIN, LAMBDA_MAX = 1e-9, 1e6
LAMBDA_DOWN, LAMBDA_UP = 1.0 / 3.0, 10.0
STALL_GAIN = 0.9  # a restart row stalls when its error stays above this fraction for `patience` iterations

# random restarts draw from their own stream of the seed, so that they never repeat the joint vectors
# of targets drawn with ``default_rng(seed)`` (which would hand the solver the answers)
RESTART_STREAM = 0x5EED

Model = Callable[[Tensor], Tensor]


@dataclass(frozen=True)
class SolveConfig:
    """Settings of one inverse solve (DESIGN §6); validated on construction."""

    method: str = "gradient"  # gradient | lm | exact
    iterations: int = 500
    eta: float = 0.2
    momentum: float = 0.5
    feedback: bool = True
    gamma_pos: float = 1.0
    gamma_rot: float = 1.0
    damping: float = 1e-2  # initial λ of lm / exact; adaptive per target
    lock: tuple[int, ...] = ()
    restarts: int = 0
    pos_tol: float = 1e-3
    rot_tol: float = 0.01
    seed: int = 0
    trace: bool = False
    trace_q: bool = False
    rot_weight: float = 0.5  # weight of the six orientation rows against the three position rows
    metric_every: int = 10  # gradient: refresh period of the loss metric; 0 = the paper's plain loss
    patience: int = 10  # restart rows begin again after this many iterations without progress; 0: never

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise DcmikError(f"unknown --method {self.method!r}; use one of {', '.join(METHODS)}")
        for name, least in (("iterations", 1), ("restarts", 0), ("metric_every", 0), ("patience", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < least:
                raise DcmikError(f"--{name.replace('_', '-')} must be an integer of at least {least}, got {value}")
        for name in ("eta", "damping", "pos_tol", "rot_tol", "rot_weight"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, Real) or not (math.isfinite(value) and value > 0):
                raise DcmikError(f"--{name.replace('_', '-')} must be positive, got {value}")
        if not (isinstance(self.momentum, Real) and math.isfinite(self.momentum) and 0.0 <= self.momentum < 1.0):
            raise DcmikError(f"--momentum must lie in [0, 1), got {self.momentum}")
        for name in ("gamma_pos", "gamma_rot"):
            value = getattr(self, name)
            if not (isinstance(value, Real) and math.isfinite(value) and value >= 0):
                raise DcmikError(f"--{name.replace('_', '-')} must be non-negative, got {value}")
        if any(isinstance(j, bool) or not isinstance(j, (int, np.integer)) for j in self.lock):
            raise DcmikError(f"--lock must list joint indices, got {self.lock!r}")
        if len(set(self.lock)) != len(self.lock):
            raise DcmikError(f"--lock lists a joint twice: {','.join(map(str, self.lock))}")
        if self.trace_q and not self.trace:
            object.__setattr__(self, "trace", True)

    def to_json(self) -> dict[str, Any]:
        """The settings as a plain JSON object (solution metadata)."""
        d = asdict(self)
        d["lock"] = [int(j) for j in self.lock]
        return d


@dataclass
class SolveResult:
    """The solutions of one call, one row per target (the best start of each)."""

    q: np.ndarray  # (N, dof) float64, within the limits
    pose: np.ndarray  # (N, 9) true forward kinematics of q
    pos_err: np.ndarray  # (N,) arm lengths
    rot_err: np.ndarray  # (N,) radians
    iterations: np.ndarray  # (N,) int64: iterations the returned row ran until its target froze
    converged: np.ndarray  # (N,) bool: pos_err <= pos_tol and rot_err <= rot_tol
    # (iterations + 1,) pose MSE (DESIGN §4) per iteration, [0] = the starts; like the traces it follows
    # each returned row's best pose so far (what the solve would return if stopped then), and a row
    # that froze keeps its final value
    mse_curve: np.ndarray
    trace_pos_err: np.ndarray | None = None  # (iterations + 1, N)
    trace_rot_err: np.ndarray | None = None  # (iterations + 1, N)
    trace_q: np.ndarray | None = None  # (iterations + 1, N, dof)
    seconds: float = 0.0
    restart: np.ndarray | None = None  # (N,) the start each returned row came from (0: the base start)

    @property
    def success_rate(self) -> float:
        return float(np.mean(self.converged)) if len(self.converged) else 0.0

    @property
    def targets_per_s(self) -> float:
        return len(self.q) / max(self.seconds, 1e-9)


# --- building blocks ---------------------------------------------------------------------------
def parse_lock(text: str | None, dof: int) -> tuple[int, ...]:
    """``"0,3,5"`` as joint indices, checked against ``dof``; raises :class:`DcmikError`."""
    if text is None or text.strip() == "":
        return ()
    items = [s.strip() for s in text.split(",")]
    try:
        lock = tuple(int(s) for s in items)
    except ValueError:
        raise DcmikError(f"--lock must be comma-separated joint indices, got {text!r}") from None
    check_lock(lock, dof)
    return lock


def check_lock(lock: tuple[int, ...], dof: int) -> None:
    bad = [j for j in lock if not 0 <= j < dof]
    if bad:
        raise DcmikError(f"--lock index {bad[0]} is out of range: the arm has joint values 0..{dof - 1}")
    if len(set(lock)) != len(lock):
        raise DcmikError("--lock lists a joint twice")


def pose_weights(rot_weight: float, dtype: torch.dtype = torch.float64, device: Any = "cpu") -> Tensor:
    """The row weights ``w`` (9,) of the pose error: 1 on the positions, ``rot_weight`` on the axes."""
    w = torch.full((POSE_DIM,), float(rot_weight), dtype=dtype, device=device)
    w[:3] = 1.0
    return w


def _gammas(config: SolveConfig, dtype: torch.dtype, device: Any) -> Tensor:
    g = torch.full((POSE_DIM,), float(config.gamma_rot), dtype=dtype, device=device)
    g[:3] = config.gamma_pos
    return g


def model_dtype(model: Model) -> torch.dtype:
    """The float dtype a model computes in: its parameters' (a PoseModel's float32), else float64."""
    if isinstance(model, torch.nn.Module):
        for p in model.parameters():
            if p.is_floating_point():
                return p.dtype
    return torch.float64


def jacobian(fn: Model, q: Tensor, dtype: torch.dtype = torch.float64) -> tuple[Tensor, Tensor]:
    """``(y (B, 9), J (B, 9, dof))`` of any differentiable ``fn`` at ``q (B, dof)``, float64.

    One forward pass and nine backward passes (BPTT for a recurrent model), one per pose component:
    nine batched vector–Jacobian products, which need nothing but first-order autograd from ``fn``
    (about twice as fast on CPU as one backward pass through a nine times replicated batch).
    """
    B = q.shape[0]
    with torch.enable_grad():
        qm = q.detach().to(dtype).requires_grad_(True)
        y = fn(qm)
        eye = torch.eye(POSE_DIM, dtype=y.dtype, device=y.device)
        rows = [
            torch.autograd.grad(y, qm, grad_outputs=eye[k].expand(B, POSE_DIM), retain_graph=k < POSE_DIM - 1)[0]
            for k in range(POSE_DIM)
        ]
    J = torch.stack(rows, dim=1).detach().to(torch.float64)
    return _finite(y.detach().to(torch.float64)), _finite(J)


def input_gradient(fn: Model, q: Tensor, grad_out: Callable[[Tensor], Tensor], dtype: torch.dtype) -> tuple[
    Tensor, Tensor
]:
    """One forward pass of ``fn`` at ``q (B, dof)`` and the back-propagated input gradient.

    ``grad_out(y)`` gives ``∂L/∂y (B, 9)`` from the detached float64 output; returns
    ``(y (B, 9), ∂L/∂q (B, dof))``, both float64.
    """
    with torch.enable_grad():
        qm = q.detach().to(dtype).requires_grad_(True)
        y = fn(qm)
        y64 = _finite(y.detach().to(torch.float64))
        (g,) = torch.autograd.grad(y, qm, grad_outputs=grad_out(y64).to(y.dtype))
    return y64, _finite(g.detach().to(torch.float64))


def fk_jacobian(arm: Arm, q: Tensor) -> tuple[Tensor, Tensor]:
    """The true pose ``(B, 9)`` and its analytic (geometric) Jacobian ``(B, 9, dof)`` at ``q (B, dof)``.

    A rotation by ``θ`` about the world axis ``ω`` through the point ``o`` moves the end effector by
    ``ω × (p − o)`` and turns each encoded axis ``a`` by ``ω × a``; a prismatic joint moves it along
    its axis. Equal to autograd through :func:`forward_kinematics` (tested), one pass, float64.
    """
    q = q.to(torch.float64)
    B, dof = q.shape
    if arm.kind == "chain":
        R, p = chain_frames(arm, q)  # (B, n, 3, 3), (B, n, 3): frame after every joint
        n = arm.steps
        eye = torch.eye(3, dtype=q.dtype, device=q.device).expand(B, 1, 3, 3)
        R_prev = torch.cat([eye, R[:, :-1]], dim=1)
        origin = torch.cat([torch.zeros_like(p[:, :1]), p[:, :-1]], dim=1)  # (B, n, 3)
        a = q.view(B, n, 3)[..., 0]
        local_y = torch.stack([-torch.sin(a), torch.cos(a), torch.zeros_like(a)], dim=-1)
        w_a = R_prev[..., :, 2]
        w_b = (R_prev @ local_y[..., None])[..., 0]
        w_c = R[..., :, 0]
        omega = torch.stack([w_a, w_b, w_c], dim=2).reshape(B, dof, 3)
        origin = origin.repeat_interleave(3, dim=1)
        R_ee, p_ee = R[:, -1], p[:, -1]
        scale = 1.0
        prismatic = torch.zeros(dof, dtype=torch.bool, device=q.device)
    else:
        Rf, pf = urdf_frames(arm, q)  # (B, dof + 1, ...): after every movable joint, then the ee
        axes = torch.tensor([s.axis for s in arm.joint_specs], dtype=q.dtype, device=q.device)
        omega = (Rf[:, :-1] @ axes[None, :, :, None])[..., 0]  # (B, dof, 3) world axes
        origin = pf[:, :-1]
        R_ee, p_ee = Rf[:, -1], pf[:, -1]
        scale = arm.scale
        prismatic = torch.tensor([s.type == "prismatic" for s in arm.joint_specs], device=q.device)
    z_ee, x_ee = R_ee[:, :, 2], R_ee[:, :, 0]
    dp = torch.linalg.cross(omega, (p_ee[:, None, :] - origin)) / scale
    dz = torch.linalg.cross(omega, z_ee[:, None, :].expand_as(omega))
    dx = torch.linalg.cross(omega, x_ee[:, None, :].expand_as(omega))
    if bool(prismatic.any()):
        dp = torch.where(prismatic[None, :, None], omega / scale, dp)
        dz = torch.where(prismatic[None, :, None], torch.zeros_like(dz), dz)
        dx = torch.where(prismatic[None, :, None], torch.zeros_like(dx), dx)
    J = torch.cat([dp, dz, dx], dim=-1).transpose(1, 2)  # (B, 9, dof)
    pose = torch.cat([p_ee / scale, z_ee, x_ee], dim=-1)
    return pose, J


def damped_step(J: Tensor, e: Tensor, w: Tensor, lam: Tensor, free: Tensor) -> Tensor:
    """The damped least-squares step ``Δ = (Jᵀ W J + λ I)⁻¹ Jᵀ W e`` over the free joints.

    ``J (B, 9, dof)``, ``e (B, 9)``, ``w (9,)`` row weights, ``lam (B,)``, ``free (dof,)`` or
    ``(B, dof)`` bool: the columns of joints that are not free are zeroed, so their step is exactly 0.
    For ``dof > 9`` the identical ``Jᵀ (J Jᵀ + λ I)⁻¹ e`` form (a 9 × 9 solve) is used. Non-finite
    values come back as 0.
    """
    sw = torch.sqrt(w)
    free_b = free.to(J.dtype).expand(J.shape[0], J.shape[2])
    Jw = J * sw[None, :, None] * free_b[:, None, :]
    ew = (e * sw)[..., None]
    m, dof = Jw.shape[1], Jw.shape[2]
    Jt = Jw.transpose(1, 2)
    if dof <= m:
        A = Jt @ Jw + lam[:, None, None] * torch.eye(dof, dtype=J.dtype, device=J.device)
        delta = torch.linalg.solve(A, Jt @ ew)[..., 0]
    else:
        A = Jw @ Jt + lam[:, None, None] * torch.eye(m, dtype=J.dtype, device=J.device)
        delta = (Jt @ torch.linalg.solve(A, ew))[..., 0]
    return _finite(delta)


def gradient_metric(J: Tensor, w: Tensor, free: Tensor, whiten: bool) -> Tensor:
    """The metric ``M (B, 9, 9)`` of the gradient loss ``½ (y − z̃)ᵀ M (y − z̃)`` (module docstring)."""
    sw = torch.sqrt(w)
    Jw = J * sw[None, :, None] * free.to(J.dtype)[None, None, :]
    G = Jw @ Jw.transpose(1, 2)  # (B, 9, 9)
    s = torch.clamp(torch.diagonal(G, dim1=1, dim2=2).sum(-1) / POSE_DOF, min=1e-12)  # (B,)
    if not whiten:
        return torch.diag(w)[None] / s[:, None, None]
    # the pose has six degrees of freedom (fewer with fewer free joints): the other eigendirections
    # of G are the axes' unit-length and orthogonality constraints, which no joint motion changes
    k = min(POSE_DOF, int(free.sum()))
    lam, V = torch.linalg.eigh(G)
    lam, V = torch.clamp(lam[:, -k:], min=0.0), V[:, :, -k:]
    inner = (V / (lam + (METRIC_EPS * s)[:, None])[:, None, :]) @ V.transpose(1, 2)
    inner = 0.5 * (inner + inner.transpose(1, 2))
    return _finite(sw[None, :, None] * inner * sw[None, None, :])


def _finite(x: Tensor) -> Tensor:
    return torch.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)


def _as_batch(x: Tensor | np.ndarray, width: int, rows: int | None, what: str) -> Tensor:
    t = x if isinstance(x, Tensor) else torch.as_tensor(np.asarray(x, dtype=np.float64))
    t = t.detach().to(torch.float64)
    if t.ndim == 1:
        t = t[None, :]
    if t.ndim != 2 or t.shape[1] != width:
        raise DcmikError(f"{what} must have {width} values per row, got shape {tuple(t.shape)}")
    if t.shape[0] == 0:
        raise DcmikError(f"{what} has no rows")
    if rows is not None and t.shape[0] not in (1, rows):
        raise DcmikError(f"{what} has {t.shape[0]} rows; give one per target ({rows}) or a single row")
    if not torch.isfinite(t).all():
        raise DcmikError(f"{what} has NaN or infinite values")
    return t


# --- the solver --------------------------------------------------------------------------------
def solve(
    arm: Arm,
    targets: Tensor | np.ndarray,
    config: SolveConfig,
    model: Model | None = None,
    start: Tensor | np.ndarray | None = None,
    device: str | torch.device = "cpu",
    on_iteration: Callable[[int, int], None] | None = None,
) -> SolveResult:
    """Solve the inverse kinematics of every target pose in one batch (DESIGN §6).

    ``targets (N, 9)``; ``model``: any differentiable callable ``q (B, dof) -> pose (B, 9)`` (needed by
    ``gradient`` and ``lm``; a :class:`~dcmik_cli.model.PoseModel` on ``device``); ``start (N, dof)``
    or ``(dof,)``, default the middle of the limits, projected onto the limits. ``on_iteration(τ,
    active_rows)`` is called after every iteration (progress bars). Raises :class:`DcmikError` on
    bad input.
    """
    t0 = time.perf_counter()
    dev = torch.device(device)
    f64 = torch.float64
    method = config.method
    if method != "exact" and model is None:
        raise DcmikError(f"--method {method} needs a model")
    check_lock(tuple(config.lock), arm.dof)
    z = _as_batch(targets, POSE_DIM, None, "targets").to(dev)
    N, dof, K1, T = z.shape[0], arm.dof, config.restarts + 1, config.iterations
    lo = torch.tensor(arm.lower, dtype=f64, device=dev)
    hi = torch.tensor(arm.upper, dtype=f64, device=dev)
    span = torch.clamp(hi - lo, min=1e-9)

    def project(q: Tensor) -> Tensor:
        return torch.minimum(torch.maximum(q, lo), hi)

    base = torch.as_tensor(arm.middle(), dtype=f64) if start is None else _as_batch(start, dof, N, "start")
    base = project(base.to(dev).expand(N, dof).clone())
    free = torch.ones(dof, dtype=torch.bool, device=dev)
    free[list(config.lock)] = False
    rng = np.random.default_rng([config.seed, RESTART_STREAM])

    def random_starts(rows: Tensor) -> Tensor:
        """Uniform random joints for ``rows``; locked joints keep their base start."""
        qs = torch.as_tensor(sample_joints(arm, int(rows.numel()), rng), dtype=f64, device=dev)
        qs[:, ~free] = base[rows % N][:, ~free]
        return qs

    B = N * K1
    all_rows = torch.arange(B, device=dev)
    q = torch.cat([base, random_starts(all_rows[N:])]) if K1 > 1 else base.clone()
    locked_values = q[:, ~free].clone()  # (B, locked): equal to the base start in every row
    zz = z.repeat(K1, 1)
    target_of = all_rows % N
    is_restart = all_rows >= N

    w = pose_weights(config.rot_weight, f64, dev)
    gam = _gammas(config, f64, dev)
    mdtype = model_dtype(model) if model is not None else f64
    reference_true = method == "exact"  # y is the true pose: the error is always the feedback form

    def true_pose(qr: Tensor) -> Tensor:
        with torch.no_grad():
            return forward_kinematics(arm, qr)

    def linearise(qr: Tensor) -> tuple[Tensor, Tensor]:
        """``(y, J)`` of the solver's forward model (the network, or the true kinematics) at ``qr``."""
        if method == "exact":
            with torch.no_grad():
                return fk_jacobian(arm, qr)
        assert model is not None
        return jacobian(model, qr, mdtype)

    def lm_error(y_: Tensor, u_: Tensor, z_: Tensor) -> Tensor:
        """``e = z̃ − y``: ``γ (z − u)`` with feedback (and for ``exact``), ``z − y`` without."""
        return gam * (z_ - u_) if (config.feedback or reference_true) else z_ - y_

    def score_of(pe_: Tensor, re_: Tensor, conv_: Tensor) -> Tensor:
        return torch.where(conv_, 0.0, 1e6) + torch.nan_to_num(pe_ + re_, nan=1e5, posinf=1e5)

    # --- per-row state ---
    u = true_pose(q)
    pe, re = pose_errors(u, zz)
    pe, re = torch.nan_to_num(pe, nan=math.inf), torch.nan_to_num(re, nan=math.inf)
    sq = ((u - zz) ** 2).mean(-1)
    conv = (pe <= config.pos_tol) & (re <= config.rot_tol)
    true_obj = (w * (zz - u) ** 2).sum(-1)  # the restart rows' progress measure
    ref_obj, since = true_obj.clone(), torch.zeros(B, dtype=torch.long, device=dev)
    iters = torch.zeros(B, dtype=torch.long, device=dev)
    done = torch.zeros(B, dtype=torch.bool, device=dev)
    # each row's best pose so far: what it returns (the closest pose found, also for unreachable
    # targets and across the new attempts of restart rows)
    best_q, best_pe, best_re, best_sq = q.clone(), pe.clone(), re.clone(), sq.clone()
    best_conv, best_score = conv.clone(), score_of(pe, re, conv)

    if method == "gradient":
        q_prev = q.clone()
        whiten = config.metric_every > 0

        def metric(qr: Tensor) -> Tensor:
            assert model is not None
            return gradient_metric(jacobian(model, qr, mdtype)[1], w, free, whiten)

        M = metric(q)
    else:
        lam = torch.full((B,), float(config.damping), dtype=f64, device=dev)
        y, J = linearise(q)
        if reference_true:
            y = u.clone()
        e = lm_error(y, u, zz)
        obj = (w * e**2).sum(-1)

    curve = torch.empty(T + 1, B, dtype=f64, device=dev)
    tr_pe = torch.empty(T + 1, B, dtype=f64, device=dev) if config.trace else None
    tr_re = torch.empty(T + 1, B, dtype=f64, device=dev) if config.trace else None
    tr_q = torch.empty(T + 1, B, dof, dtype=f64, device=dev) if config.trace_q else None

    def keep_best(rows: Tensor) -> None:
        """Remember the current pose of ``rows`` where it is their best so far."""
        s = score_of(pe[rows], re[rows], conv[rows])
        better = s < best_score[rows]
        r = rows[better]
        best_q[r], best_pe[r], best_re[r], best_sq[r] = q[r], pe[r], re[r], sq[r]
        best_conv[r], best_score[r] = conv[r], s[better]

    def freeze() -> None:
        nonlocal done
        solved = torch.zeros(N, dtype=torch.bool, device=dev)
        solved[target_of[conv]] = True
        # a solved target stops its restart rows; its base row runs on exactly as it would alone, so
        # that the best of all rows is never worse than the base start's answer
        done = done | conv | (solved[target_of] & is_restart)

    def record(tau: int) -> None:
        # what each row would return if the solve stopped now: its best pose so far
        curve[tau] = best_sq
        if tr_pe is not None and tr_re is not None:
            tr_pe[tau], tr_re[tau] = best_pe, best_re
        if tr_q is not None:
            tr_q[tau] = best_q

    def restart_rows(rows: Tensor) -> None:
        """Stalled restart rows begin again from new random joints."""
        keep_best(rows)
        q[rows] = random_starts(rows)
        u[rows] = true_pose(q[rows])
        pe_r, re_r = pose_errors(u[rows], zz[rows])
        pe[rows], re[rows] = torch.nan_to_num(pe_r, nan=math.inf), torch.nan_to_num(re_r, nan=math.inf)
        sq[rows] = ((u[rows] - zz[rows]) ** 2).mean(-1)
        conv[rows] = (pe[rows] <= config.pos_tol) & (re[rows] <= config.rot_tol)
        true_obj[rows] = (w * (zz[rows] - u[rows]) ** 2).sum(-1)
        ref_obj[rows], since[rows] = true_obj[rows], 0
        if method == "gradient":
            q_prev[rows] = q[rows]
            M[rows] = metric(q[rows])
        else:
            lam[rows] = config.damping
            y_r, J_r = linearise(q[rows])
            y[rows], J[rows] = (u[rows] if reference_true else y_r), J_r
            e[rows] = lm_error(y[rows], u[rows], zz[rows])
            obj[rows] = (w * e[rows] ** 2).sum(-1)

    freeze()
    record(0)
    recorded = 0
    for tau in range(1, T + 1):
        rows = (~done).nonzero()[:, 0]
        if rows.numel() == 0:
            break
        qa, za = q[rows], zz[rows]
        if method == "gradient":
            ua, Ma = u[rows], M[rows]

            def grad_out(ya: Tensor, ua: Tensor = ua, za: Tensor = za, Ma: Tensor = Ma) -> Tensor:
                z_tilde = ya + gam * (za - ua) if config.feedback else za
                return (Ma @ (ya - z_tilde)[..., None])[..., 0]

            _, g = input_gradient(model, qa, grad_out, mdtype)  # type: ignore[arg-type]
            step = config.eta * (g * free)
            # no joint moves by more than STEP_CAP of its range in one gradient step (the direction
            # is kept): a stale metric near a singular start would otherwise throw the arm about
            big = (step.abs() / span).amax(-1, keepdim=True)
            step = step * torch.clamp(STEP_CAP / torch.clamp(big, min=1e-300), max=1.0)
            new = project(qa - step + config.momentum * (qa - q_prev[rows]))
            new[:, ~free] = locked_values[rows]
            q_prev[rows] = qa
            q[rows] = new
            u[rows] = true_pose(new)
        else:
            Ja, ea, lama = J[rows], e[rows], lam[rows]
            delta = damped_step(Ja, ea, w, lama, free)
            # a joint at a limit that the step pushes outwards sits this step out
            blocked = ((qa <= lo) & (delta < 0)) | ((qa >= hi) & (delta > 0))
            if bool(blocked.any()):
                delta = damped_step(Ja, ea, w, lama, free & ~blocked)
            cand = project(qa + delta)
            cand[:, ~free] = locked_values[rows]
            yc, Jc = linearise(cand)
            uc = yc if reference_true else true_pose(cand)
            ec = lm_error(yc, uc, za)
            objc = (w * ec**2).sum(-1)
            pe_c, re_c = pose_errors(uc, za)
            conv_c = (pe_c <= config.pos_tol) & (re_c <= config.rot_tol)
            accept = (torch.isfinite(objc) & (objc < obj[rows])) | conv_c
            r = rows[accept]
            q[r], u[r], y[r], J[r], e[r], obj[r] = cand[accept], uc[accept], yc[accept], Jc[accept], ec[accept], objc[
                accept
            ]
            lam[rows] = torch.where(
                accept,
                torch.clamp(lama * LAMBDA_DOWN, min=LAMBDA_MIN),
                torch.clamp(lama * LAMBDA_UP, max=LAMBDA_MAX),
            )
        ua, za = u[rows], zz[rows]
        pe_a, re_a = pose_errors(ua, za)
        pe[rows], re[rows] = torch.nan_to_num(pe_a, nan=math.inf), torch.nan_to_num(re_a, nan=math.inf)
        sq[rows] = ((ua - za) ** 2).mean(-1)
        conv[rows] = (pe[rows] <= config.pos_tol) & (re[rows] <= config.rot_tol)
        true_obj[rows] = (w * (za - ua) ** 2).sum(-1)
        iters[rows] = tau
        keep_best(rows)
        freeze()
        if config.restarts and config.patience and tau < T:
            act = rows[~done[rows]]
            gained = true_obj[act] < STALL_GAIN * ref_obj[act]
            ref_obj[act[gained]] = true_obj[act[gained]]
            since[act] = torch.where(gained, 0, since[act] + 1)
            stalled = act[is_restart[act] & (since[act] >= config.patience)]
            if stalled.numel():
                restart_rows(stalled)
                freeze()
        if method == "gradient" and config.metric_every and tau % config.metric_every == 0 and tau < T:
            act = rows[~done[rows]]
            if act.numel():
                M[act] = metric(q[act])
        record(tau)
        recorded = tau
        if on_iteration is not None:
            on_iteration(tau, int((~done).sum()))
    if recorded < T:  # every target froze early: the curves keep their final values
        for rest in range(recorded + 1, T + 1):
            record(rest)
        if on_iteration is not None:
            on_iteration(T, 0)

    keep_best(all_rows)
    best = best_score.view(K1, N).argmin(dim=0)  # (N,): success first, then pos_err + rot_err
    sel = best * N + torch.arange(N, device=dev)
    q_out = best_q[sel]

    def trace(x: Tensor | None) -> np.ndarray | None:
        return None if x is None else x[:, sel].cpu().numpy()

    return SolveResult(
        q=q_out.cpu().numpy(),
        pose=true_pose(q_out).cpu().numpy(),
        pos_err=best_pe[sel].cpu().numpy(),
        rot_err=best_re[sel].cpu().numpy(),
        iterations=iters[sel].cpu().numpy().astype(np.int64),
        converged=best_conv[sel].cpu().numpy().astype(bool),
        mse_curve=curve[:, sel].mean(dim=1).cpu().numpy(),
        trace_pos_err=trace(tr_pe),
        trace_rot_err=trace(tr_re),
        trace_q=trace(tr_q),
        seconds=time.perf_counter() - t0,
        restart=best.cpu().numpy().astype(np.int64),
    )
