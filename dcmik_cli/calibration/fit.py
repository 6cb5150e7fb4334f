"""The calibration fit: geometry and the joints' physics at once, on ``scipy.optimize.least_squares``.

The model of a measured pose at commanded joints ``q`` is the calibration chain
(:class:`~dcmik_cli.calibration.calibrate.CalibrationChain`, six geometric parameters per path joint) walked at
the angles the joints really take, :func:`dcmik_cli.geometry.joint_terms.actual_angles` (transmission harmonics
of each joint's own angle and of its neighbours', compliance under the arm's gravity torque from the
URDF's inertias and under an unknown payload). Everything is fitted **jointly**: a geometry fitted
alone absorbs part of the joints' error into biased origins, which the later terms cannot undo.

Each parameter is whitened by its prior width (``prior_*`` settings) and pulled toward zero by a
Tikhonov row, so that what the data cannot see stays nominal (the geometric stage's identifiability
rule, now for every term); the row residuals are the position difference over ``pos_sigma`` and the
skew-part vector of ``R_measᵀ·R_model`` over ``rot_sigma``. ``least_squares`` (trust region reflective)
minimises them under a robust ``loss`` (``soft_l1`` by default, ``f_scale`` in noise units: a row many
sigmas off — a mis-read tracker pose — pulls linearly, not quadratically), with compliances bounded at
zero from below, and the Jacobian passed in, by forward-mode autograd through the whole model.

**Which terms.** The geometry is always fitted. Then each group of terms — ``compliance`` (one per
joint), ``payload`` (mass and first moment), ``harmonic 1..H`` (sin and cos of ``n q_j`` per joint),
``coupled`` (first harmonic of each neighbour's angle) — is added in turn, the whole model refitted,
and kept only where the held-out rows' error (the mean whitened row error, its worst 2 % trimmed) falls
by more than ``min_gain``. A second sweep tries each dropped group once more, against the error left once
the others are in (not one tried after the last group kept: that trial would be the same fit); a share of
a large error is hard to win early (a 2 kg payload seen through the compliance, tried before the
transmission harmonics, lowered the score by 1.96 % where 2 % were asked).
The held-out rows choose the terms and report the result; they are never fitted.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from dcmik_cli.calibration.calibrate import (
    MAX_FIT_ROWS,
    CalibrationChain,
    CalibrationConfig,
    MeasuredPoses,
    error_summary,
    min_rows,
    rotation_residual,
    split_rows,
)
from dcmik_cli.errors import DcmikError
from dcmik_cli.geometry.joint_terms import GRAVITY, JointTerms, MassModel, actual_angles, mass_model
from dcmik_cli.geometry.units import geodesic_angle

GROUPS = ("compliance", "payload", "harmonic", "coupled")


@dataclass(frozen=True)
class Layout:
    """Where each parameter sits in the full vector: geometry, transmission ``(dof, H, 2)``, coupled
    ``(dof, dof, H, 2)``, compliance ``(dof,)``, payload mass (1) and moment (3)."""

    n_geo: int
    dof: int
    harmonics: int

    @property
    def slices(self) -> dict[str, slice]:
        d, H = self.dof, self.harmonics
        sizes = {
            "geometry": self.n_geo,
            "transmission": d * H * 2,
            "coupled": d * d * H * 2,
            "compliance": d,
            "payload_mass": 1,
            "payload_moment": 3,
        }
        out, at = {}, 0
        for name, n in sizes.items():
            out[name] = slice(at, at + n)
            at += n
        return out

    @property
    def size(self) -> int:
        return self.slices["payload_moment"].stop

    def group(self, name: str) -> np.ndarray:
        """Indices of a term group in the full vector."""
        s = self.slices
        d, H = self.dof, self.harmonics
        if name == "geometry":
            return np.arange(s["geometry"].start, s["geometry"].stop)
        if name == "compliance":
            return np.arange(s["compliance"].start, s["compliance"].stop)
        if name == "payload":
            return np.arange(s["payload_mass"].start, s["payload_moment"].stop)
        if name.startswith("harmonic "):
            n = int(name.split()[1]) - 1
            idx = np.arange(d * H * 2).reshape(d, H, 2)[:, n].ravel()
            return s["transmission"].start + idx
        if name == "coupled":
            idx = np.arange(d * d * H * 2).reshape(d, d, H, 2)
            pick = [idx[j, k, 0] for j in range(d) for k in (j - 1, j + 1) if 0 <= k < d]
            return s["coupled"].start + np.concatenate(pick) if pick else np.zeros(0, dtype=int)
        raise ValueError(name)


def candidate_groups(config: CalibrationConfig) -> list[str]:
    """The groups tried after the geometry, in order (none for ``terms == "geometric"``)."""
    if config.terms == "geometric":
        return []
    return ["compliance", "payload"] + [f"harmonic {n}" for n in range(1, config.harmonics + 1)] + ["coupled"]


def prior_widths(layout: Layout, chain: CalibrationChain, config: CalibrationConfig) -> np.ndarray:
    s = layout.slices
    w = np.empty(layout.size)
    w[s["geometry"]] = np.where(chain.is_rotation(), config.prior_rot, config.prior_pos)
    w[s["transmission"]] = config.prior_transmission
    w[s["coupled"]] = config.prior_transmission
    w[s["compliance"]] = config.prior_compliance
    w[s["payload_mass"]] = config.prior_payload_mass
    w[s["payload_moment"]] = config.prior_payload_mass * 0.1  # kg·m: the mass 0.1 m off the flange
    return w


@dataclass(frozen=True)
class PhysicalModel:
    """The chain, its masses and the layout: ``pose(theta, q)`` of a full parameter vector."""

    chain: CalibrationChain
    masses: MassModel
    layout: Layout
    gravity: float = GRAVITY

    def unpack(self, theta: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        s, d, H = self.layout.slices, self.layout.dof, self.layout.harmonics
        terms = {
            "transmission": theta[s["transmission"]].reshape(d, H, 2),
            "coupled": theta[s["coupled"]].reshape(d, d, H, 2),
            "compliance": theta[s["compliance"]],
            "payload_mass": theta[s["payload_mass"]][0],
            "payload_moment": theta[s["payload_moment"]],
        }
        return theta[s["geometry"]], terms

    def pose(self, theta: Tensor, q: Tensor, physics: bool = True) -> tuple[Tensor, Tensor]:
        """``(R (N, 3, 3), p (N, 3))`` at commanded ``q``; ``physics`` false skips the gravity torque
        (every compliance zero: the torque would be multiplied away)."""
        geo, terms = self.unpack(theta)
        folded = self.chain.fold(self.chain.origins(geo))  # once: every walk below shares the constants

        def frames(th: Tensor) -> tuple[Tensor, Tensor]:
            return self.chain.walk(folded, th, movable_frames=True)

        actual = actual_angles(q, terms, frames, self.masses if physics else None, self.gravity)
        return self.chain.walk(folded, actual)

    def jacobian(
        self, theta: Tensor, q: Tensor, R_meas: Tensor, p_meas: Tensor, config: CalibrationConfig, physics: bool
    ) -> np.ndarray:
        """``(6 N, size)`` d (whitened row residuals) / d (full parameters), by the chain rule:

        - the geometry: the parameters → origins map differentiated whole (small), then six backward
          passes through the chain (one per residual component) over a per-row copy of the origins and
          of the actual angles ``θ'``, which also gives ``d r / d θ'`` (N, 6, dof);
        - the terms, through ``θ'`` alone: ``θ' = θ − c ⊙ τ(θ)``, ``θ`` linear in the harmonics
          (their sines and cosines), so ``dθ'/dh = (I − diag(c) dτ/dθ) dθ/dh``, ``dθ'/dc = −τ`` and
          ``dθ'/d payload = −c ⊙ dτ/d payload`` (``dτ/dθ`` forward mode, ``dof`` tangents).

        Left out: the gravity torque's own dependence on the geometry (compliance × a shift of a few
        millimetres, second order); the residuals themselves are exact, so the fit's minimum is too."""
        from dcmik_cli.geometry.joint_terms import gravity_torque, harmonic_error

        s, d, H = self.layout.slices, self.layout.dof, self.layout.harmonics
        n = q.shape[0]
        geo, terms = self.unpack(theta)
        chain = self.chain
        folded = chain.fold(chain.origins(geo))

        def frames(th: Tensor) -> tuple[Tensor, Tensor]:
            return chain.walk(folded, th, movable_frames=True)

        with torch.no_grad():
            th0 = q + harmonic_error(q, terms["transmission"], terms["coupled"])
        comp = terms["compliance"]

        def torque(th: Tensor, pm: Tensor, ps: Tensor) -> Tensor:
            R, p = frames(th)
            return gravity_torque(self.masses, R, p, pm, ps, self.gravity)

        pm, ps = terms["payload_mass"], terms["payload_moment"]
        if physics:
            with torch.no_grad():
                tau = torque(th0, pm, ps)
            eye = torch.eye(d, dtype=q.dtype)
            dtau_dth = torch.func.vmap(
                lambda v: torch.func.jvp(lambda t: torque(t, pm, ps), (th0,), (v.expand(n, d),))[1], out_dims=2
            )(eye)  # (N, dof, dof): d τ_i / d θ_j
            pay = torch.eye(4, dtype=q.dtype)
            dtau_dpay = torch.func.vmap(
                lambda v: torch.func.jvp(lambda a, b: torque(th0, a, b), (pm, ps), (v[0], v[1:]))[1], out_dims=2
            )(pay)  # (N, dof, 4)
            actual = th0 - comp * tau
            through = eye - comp[:, None] * dtau_dth  # (N, dof, dof): d θ' / d θ
        else:
            tau = torch.zeros_like(th0)
            dtau_dpay = torch.zeros(n, d, 4, dtype=q.dtype)
            actual = th0
            through = torch.eye(d, dtype=q.dtype).expand(n, d, d)
        D = torch.func.jacrev(chain.flat_origins)(geo.detach())  # (13 K, P_geo)
        per_row = torch.zeros(n, chain.n_params, dtype=q.dtype, requires_grad=True)
        angles = actual.detach().clone().requires_grad_(True)
        flat = chain.flat_origins(geo.detach()).detach() + per_row @ D.T
        R, p = chain.walk(chain.fold(chain.unflat_origins(flat)), angles)
        r = torch.cat([(p - p_meas) / config.pos_sigma, rotation_residual(R, R_meas) / config.rot_sigma], 1)
        g_geo, g_ang = [], []
        for c in range(6):
            a, b = torch.autograd.grad(r[:, c].sum(), (per_row, angles), retain_graph=c < 5)
            g_geo.append(a)
            g_ang.append(b)
        J = torch.zeros(n, 6, self.layout.size, dtype=q.dtype)
        J[:, :, s["geometry"]] = torch.stack(g_geo, 1)
        dr_dact = torch.stack(g_ang, 1)  # (N, 6, dof)
        # d θ / d harmonics: sin and cos of n q_k for joint j's row
        harm = torch.arange(1, H + 1, dtype=q.dtype)
        basis = torch.stack([torch.sin(q[..., None] * harm), torch.cos(q[..., None] * harm)], -1)  # (N, dof, H, 2)
        dr_dth = dr_dact @ through  # (N, 6, dof): through the compliance
        J[:, :, s["transmission"]] = (dr_dth[..., None, None] * basis[:, None]).reshape(n, 6, -1)
        J[:, :, s["coupled"]] = (dr_dth[:, :, :, None, None, None] * basis[:, None, None]).reshape(n, 6, -1)
        J[:, :, s["compliance"]] = -dr_dact * tau[:, None, :]
        J[:, :, s["payload_mass"].start : s["payload_moment"].stop] = dr_dact @ (-comp[:, None] * dtau_dpay)
        return J.reshape(6 * n, -1).numpy()

    def terms(self, theta: np.ndarray) -> JointTerms:
        _, t = self.unpack(torch.from_numpy(theta))
        return JointTerms(
            self.chain.joint_names,
            t["transmission"].numpy().copy(),
            t["coupled"].numpy().copy(),
            t["compliance"].numpy().copy(),
            float(t["payload_mass"]),
            t["payload_moment"].numpy().copy(),
            self.gravity,
        )


def physical_model(chain: CalibrationChain, harmonics: int, gravity: float = GRAVITY) -> PhysicalModel:
    layout = Layout(chain.n_params, len(chain.joint_names), harmonics)
    return PhysicalModel(chain, mass_model(chain.urdf, chain.base_link, chain.ee_link), layout, gravity)


def _row_errors(R: Tensor, p: Tensor, data: MeasuredPoses) -> tuple[np.ndarray, np.ndarray]:
    pos = np.linalg.norm(p.numpy() - data.p, axis=1)
    M = np.swapaxes(data.R, 1, 2) @ R.numpy()
    diff = np.linalg.norm(M - np.eye(3), axis=(1, 2))
    return pos, geodesic_angle(diff)


def model_errors(model: PhysicalModel, theta: np.ndarray, data: MeasuredPoses) -> tuple[np.ndarray, np.ndarray]:
    """``(position error (N,) m, rotation error (N,) rad)`` of the model at ``theta`` on ``data``."""
    with torch.no_grad():
        R, p = model.pose(torch.from_numpy(theta), torch.from_numpy(data.q), _has_physics(model, theta))
    return _row_errors(R, p, data)


def _has_physics(model: PhysicalModel, theta: np.ndarray) -> bool:
    return bool(np.any(theta[model.layout.slices["compliance"]] != 0.0))


def held_out_score(pos: np.ndarray, rot: np.ndarray, config: CalibrationConfig) -> float:
    """The selection's yardstick: the mean whitened row error, its worst 2 % trimmed (an outlier row
    among the held-out ones does not decide)."""
    e = np.sqrt((pos / config.pos_sigma) ** 2 + (rot / config.rot_sigma) ** 2)
    keep = np.sort(e)[: max(1, math.ceil(0.98 * len(e)))]
    return float(keep.mean())


@dataclass
class FitResult:
    """The fitted parameters (full vector, metres, radians, rad/N·m, kg, kg·m) and what they did."""

    model: PhysicalModel
    theta: np.ndarray
    kept: list[str]
    stages: list[dict[str, Any]]
    fit_rows: int
    holdout_rows: int
    evaluations: int
    before: dict[str, float]
    geometric: dict[str, float]  # held out, the geometry-only stage
    after: dict[str, float]
    fit_after: dict[str, float]
    identifiable: int
    prior: np.ndarray = field(repr=False)
    seconds: float = 0.0

    @property
    def chain(self) -> CalibrationChain:
        return self.model.chain

    @property
    def geometry(self) -> np.ndarray:
        return self.theta[self.model.layout.slices["geometry"]]

    @property
    def terms(self) -> JointTerms:
        return self.model.terms(self.theta)

    def moved(self, top: int = 8) -> list[dict[str, Any]]:
        """The geometric parameters that moved most relative to their prior's width, largest first."""
        from dcmik_cli.calibration.calibrate import PARAMS_PER_JOINT

        geo, width = self.geometry, self.prior[self.model.layout.slices["geometry"]]
        rot, labels = self.chain.is_rotation(), self.chain.labels()
        out = []
        for i in np.argsort(-np.abs(geo) / width)[:top]:
            k = int(i) // PARAMS_PER_JOINT
            out.append(
                {
                    "parameter": labels[i],
                    "role": self.chain.role(k),
                    "value": float(geo[i]),
                    "unit": "rad" if rot[i] else "m",
                }
            )
        return out


def _solve(
    model: PhysicalModel,
    data: MeasuredPoses,
    theta0: np.ndarray,
    active: np.ndarray,
    width: np.ndarray,
    config: CalibrationConfig,
) -> tuple[np.ndarray, int]:
    """One ``least_squares`` over the ``active`` parameters from ``theta0``; the others stay put."""
    from scipy.optimize import least_squares

    q = torch.from_numpy(data.q)
    R_meas, p_meas = torch.from_numpy(data.R), torch.from_numpy(data.p)
    base = torch.from_numpy(theta0.copy())
    idx = torch.from_numpy(active)
    w = torch.from_numpy(width[active])
    physics = bool(np.isin(model.layout.group("compliance"), active).any()) or _has_physics(model, theta0)

    def rows(u: Tensor) -> Tensor:
        theta = base.index_put((idx,), u * w)
        R, p = model.pose(theta, q, physics)
        return torch.cat([(p - p_meas) / config.pos_sigma, rotation_residual(R, R_meas) / config.rot_sigma], 1).reshape(
            -1
        )

    def fun(u: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            r = rows(torch.from_numpy(u)).numpy()
        return np.concatenate([r, u])

    def jac(u: np.ndarray) -> np.ndarray:
        theta = base.index_put((idx,), torch.from_numpy(u) * w)
        J = model.jacobian(theta, q, R_meas, p_meas, config, physics)[:, active] * width[active]
        return np.concatenate([J, np.eye(len(u))])

    lower = np.full(len(active), -np.inf)
    lower[np.isin(active, model.layout.group("compliance"))] = 0.0  # a joint gives way, never stiffens
    u0 = np.clip(theta0[active] / width[active], lower, np.inf)
    sol = least_squares(
        fun,
        u0,
        jac=jac,
        bounds=(lower, np.full(len(active), np.inf)),
        method="trf",
        loss=config.loss,
        f_scale=config.f_scale,
        max_nfev=config.iterations,
        x_scale=1.0,
        xtol=1e-10,
        ftol=1e-10,
        gtol=1e-10,
    )
    theta = theta0.copy()
    theta[active] = sol.x * width[active]
    if not np.isfinite(theta).all():
        raise DcmikError("calibration diverged (non-finite parameters); check the measurements' units (metres)")
    return theta, int(sol.nfev)


def check_rows(chain: CalibrationChain, data: MeasuredPoses, config: CalibrationConfig) -> None:
    """Refuse too few rows at distinct joint values for the geometric parameters (a million copies of
    one row are one row)."""
    need = min_rows(chain, config.holdout)
    distinct = len(np.unique(data.q, axis=0))
    if distinct < need:
        raise DcmikError(
            f"calibrating {chain.n_params} parameters of the path {chain.base_link} -> {chain.ee_link} needs at "
            f"least {need} measured rows at distinct joint values ({config.holdout:g} of them held out); got "
            f"{distinct} distinct of {len(data)}"
        )


def fit(chain: CalibrationChain, data: MeasuredPoses, config: CalibrationConfig | None = None) -> FitResult:
    """Calibrate the chain and the joints' terms to ``data`` (see the module docstring); raises
    :class:`DcmikError` on too few distinct rows or a fit that does not stay finite. The tensors are
    small (rows × joints, a dense Jacobian of a few hundred columns): one torch and one BLAS thread,
    which a busy machine does not stall (two OpenBLAS threads on two shared cores took 50 times as
    long for the trust region's SVD)."""
    import scipy.optimize  # noqa: F401  before the limit: threadpoolctl limits only the BLAS libraries loaded
    from threadpoolctl import threadpool_limits

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with threadpool_limits(limits=1):
            return _fit(chain, data, config)
    finally:
        torch.set_num_threads(threads)


def _fit(chain: CalibrationChain, data: MeasuredPoses, config: CalibrationConfig | None) -> FitResult:
    config = config or CalibrationConfig()
    config.check()
    t0 = time.perf_counter()
    model = physical_model(chain, config.harmonics)
    layout = model.layout
    check_rows(chain, data, config)
    fit_idx, hold_idx = split_rows(len(data), config.holdout, config.seed)
    if len(fit_idx) > MAX_FIT_ROWS:  # the Jacobian's memory, bounded: a seeded sample of the rest
        fit_idx = np.sort(np.random.default_rng(config.seed).choice(fit_idx, MAX_FIT_ROWS, replace=False))
    if len(hold_idx) > MAX_FIT_ROWS:
        hold_idx = np.sort(np.random.default_rng(config.seed + 1).choice(hold_idx, MAX_FIT_ROWS, replace=False))
    train, held = data.take(fit_idx), data.take(hold_idx)
    width = prior_widths(layout, chain, config)
    theta = np.zeros(layout.size)
    before = error_summary(*model_errors(model, theta, held))
    active = layout.group("geometry")
    theta, evaluations = _solve(model, train, theta, active, width, config)
    best = held_out_score(*model_errors(model, theta, held), config)
    geometric = error_summary(*model_errors(model, theta, held))
    stages: list[dict[str, Any]] = [{"terms": "geometry", "held_out_score": best, "kept": True}]
    kept: list[str] = []
    tried_with: dict[str, int] = {}  # how many groups were kept when each group was last tried
    for sweep in (1, 2):  # the second sweep tries again each group the first dropped, against what is left
        for group in candidate_groups(config):
            if group in kept or tried_with.get(group) == len(kept):  # kept, or its trial would be the same fit
                continue
            if group == "payload" and "compliance" not in kept:
                if sweep == 1:
                    stages.append({"terms": group, "held_out_score": None, "kept": False, "why": "no compliance kept"})
                continue
            trial_active = np.concatenate([active, layout.group(group)])
            trial, n = _solve(model, train, theta, trial_active, width, config)
            evaluations += n
            score = held_out_score(*model_errors(model, trial, held), config)
            keep = score < best * (1.0 - config.min_gain)
            tried_with[group] = len(kept)
            stages.append({"terms": group, "held_out_score": score, "kept": keep, "sweep": sweep})
            if keep:
                theta, active, best = trial, trial_active, score
                kept.append(group)
    # identifiable directions: singular values above 1 of the whitened data Jacobian of what was kept
    J = model.jacobian(
        torch.from_numpy(theta),
        torch.from_numpy(train.q),
        torch.from_numpy(train.R),
        torch.from_numpy(train.p),
        config,
        _has_physics(model, theta),
    )[:, active]
    identifiable = int((np.linalg.svd(J * width[active], compute_uv=False) > 1.0).sum())
    return FitResult(
        model=model,
        theta=theta,
        kept=kept,
        stages=stages,
        fit_rows=len(train),
        holdout_rows=len(held),
        evaluations=evaluations,
        before=before,
        geometric=geometric,
        after=error_summary(*model_errors(model, theta, held)),
        fit_after=error_summary(*model_errors(model, theta, train)),
        identifiable=identifiable,
        prior=width,
        seconds=time.perf_counter() - t0,
    )
