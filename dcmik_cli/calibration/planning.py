"""Which poses to measure for a calibration (``dcmik plan-poses``): a D-optimal design, chosen greedily.

What a set of measured rows tells the geometric calibration (:mod:`dcmik_cli.calibration.fit`) is its
information about the parameters: the fit is maximum a posteriori with a Gaussian prior of width
``prior_pos`` / ``prior_rot`` on each geometric parameter and rows whitened by ``pos_sigma`` / ``rot_sigma``,
so in the fit's own whitened parameters ``u = θ / width`` the posterior covariance of a design ``S`` is
``M(S)⁻¹`` with

    M(S) = I + Σ_{i ∈ S} J_iᵀ J_i        J_i (6, P): d (whitened residuals of row i) / d u

(``J_i`` is :meth:`~dcmik_cli.calibration.fit.PhysicalModel.jacobian`'s geometric columns times the prior
widths, at the nominal parameters: the planned and the fitted parameters are the same). The
observability index is the **D-optimality** ``log det M(S)``: the log volume by which the measurements
shrink the prior's uncertainty ellipsoid. The prior's ``I`` keeps it finite where the data cannot see a
combination (a shift along a revolute axis), so no parameter subset must be chosen first, and the
whitening keeps metres and radians from weighing by their units.

``log det M`` is monotone submodular in ``S`` (``log det(I + ·)`` of a sum of positive semi-definite
terms), so picking greedily, each time the candidate with the largest gain, reaches at least
``1 − 1/e`` of the best subset's index (Nemhauser, Wolsey and Fisher 1978). The gain of candidate ``c``
is, by the matrix determinant lemma, ``log det(I₆ + J_c M⁻¹ J_cᵀ)`` — a 6 × 6 determinant; the state is
``G_c = J_c M⁻¹ J_cᵀ`` for every candidate at once, and after candidate ``b`` is added, with
``U = M⁻¹ J_bᵀ`` and ``S = I₆ + J_b U``, Woodbury's rank-6 update ``M⁻¹ ← M⁻¹ − U S⁻¹ Uᵀ`` gives
``G_c ← G_c − (J_c U) S⁻¹ (J_c U)ᵀ`` for all candidates in one batched product: a step costs
``O(candidates · 6 · P · 6)``, no loop over candidates.

The candidates are joint vectors drawn uniformly within the URDF's limits from ``seed``; the plan is
deterministic for a seed (one torch and one BLAS thread, as the fit).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from dcmik_cli.calibration.calibrate import CalibrationChain, CalibrationConfig, min_rows
from dcmik_cli.errors import DcmikError, ref
from dcmik_cli.settings import at_least, default_of, positive, setting, validate

MIN_CANDIDATES = 2000  # the pool's default is 20 candidates per planned pose, at least this many
POOL_PER_POSE = 20
MAX_CANDIDATES = 200_000  # the pool's Jacobian: 6 · P float64 per candidate (a 54-parameter Panda: 2.6 kB)
JACOBIAN_ROWS = 4096  # rows per Jacobian evaluation (bounded temporaries)
RANK_RTOL = 1e-9  # an eigenvalue of the pool's information below this share of the largest: not identifiable


@dataclass(frozen=True)
class PlanConfig:
    """The settings of ``dcmik plan-poses``, each a :func:`~dcmik_cli.settings.setting` (its flag is made
    from it); the noise and prior widths weigh the index as :class:`CalibrationConfig`'s weigh the fit."""

    count: int = setting(100, "joint vectors to plan (the poses to measure)", check=at_least(1))
    seed: int = setting(0, "seed of the candidate pool", check=at_least(0))
    candidates: int | None = setting(
        None,
        f"candidate joint vectors drawn (default {POOL_PER_POSE} per planned pose, at least {MIN_CANDIDATES:,})",
        check=at_least(1, optional=True),
    )
    pos_sigma: float = setting(
        default_of(CalibrationConfig, "pos_sigma"), "tracker position noise, metres (as calibrate's)", check=positive
    )
    rot_sigma: float = setting(
        default_of(CalibrationConfig, "rot_sigma"), "tracker rotation noise, radians (as calibrate's)", check=positive
    )
    prior_pos: float = setting(
        default_of(CalibrationConfig, "prior_pos"),
        "prior std of an origin's shift, metres (as calibrate's)",
        check=positive,
    )
    prior_rot: float = setting(
        default_of(CalibrationConfig, "prior_rot"),
        "prior std of an origin's turn or zero offset, radians (as calibrate's)",
        check=positive,
    )

    def __post_init__(self) -> None:
        validate(self)

    @property
    def pool(self) -> int:
        """The candidate pool's size: ``candidates``, or its default for ``count``."""
        return self.candidates if self.candidates is not None else max(MIN_CANDIDATES, POOL_PER_POSE * self.count)

    def calibration(self) -> CalibrationConfig:
        """The fit's config whose weights the index uses."""
        return CalibrationConfig(
            pos_sigma=self.pos_sigma, rot_sigma=self.rot_sigma, prior_pos=self.prior_pos, prior_rot=self.prior_rot
        )


def identification_blocks(chain: CalibrationChain, q: np.ndarray, config: CalibrationConfig) -> np.ndarray:
    """``(N, 6, P)``: each row's whitened identification Jacobian at the nominal parameters, d (the fit's
    whitened residuals of that row) / d (the geometric parameters over their prior widths) — the fit's own
    Jacobian (:meth:`~dcmik_cli.calibration.fit.PhysicalModel.jacobian`), measurements at the nominal poses."""
    from dcmik_cli.calibration.fit import physical_model, prior_widths

    model = physical_model(chain, 1)
    geo = model.layout.slices["geometry"]
    width = prior_widths(model.layout, chain, config)[geo]
    theta = torch.zeros(model.layout.size, dtype=torch.float64)
    out = np.empty((len(q), 6, chain.n_params))
    for i in range(0, len(q), JACOBIAN_ROWS):
        qt = torch.from_numpy(np.ascontiguousarray(q[i : i + JACOBIAN_ROWS], dtype=np.float64))
        with torch.no_grad():
            R, p = chain.end_effector(theta[geo], qt)
        J = model.jacobian(theta, qt, R, p, config, physics=False)[:, geo] * width
        out[i : i + len(qt)] = J.reshape(len(qt), 6, chain.n_params)
    return out


def information(blocks: np.ndarray) -> np.ndarray:
    """``M = I + Σ JᵢᵀJᵢ`` ``(P, P)`` of rows ``blocks (N, 6, P)``."""
    flat = blocks.reshape(-1, blocks.shape[-1])
    return np.eye(blocks.shape[-1]) + flat.T @ flat


def d_optimality(blocks: np.ndarray) -> float:
    """The observability index of a design, computed directly: ``log det(I + Σ JᵢᵀJᵢ)``."""
    sign, logdet = np.linalg.slogdet(information(blocks))
    return float(logdet) if sign > 0 else -math.inf


def identifiable_count(blocks: np.ndarray, threshold: float | None = None) -> int:
    """How many parameter combinations rows ``blocks`` identify: eigenvalues of ``Σ JᵢᵀJᵢ`` above
    ``threshold`` (the fit's rule: 1, a direction the data sees better than the prior), or by default
    above :data:`RANK_RTOL` of the largest (what any number of such rows could identify)."""
    flat = blocks.reshape(-1, blocks.shape[-1])
    eig = np.linalg.eigvalsh(flat.T @ flat)
    cut = RANK_RTOL * max(float(eig[-1]), 0.0) if threshold is None else threshold
    return int((eig > cut).sum())


def greedy_d_optimal(blocks: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """``(picks (count,), index after each pick (count,))``: the greedy D-optimal subset of the candidates
    ``blocks (M, 6, P)`` (see the module docstring), each candidate taken once; ties go to the lower index."""
    m, k, p = blocks.shape
    if count > m:
        raise ValueError(f"{count} picks from {m} candidates")
    minv = np.eye(p)
    G = blocks @ blocks.transpose(0, 2, 1)  # (M, 6, 6): J_c M⁻¹ J_cᵀ with M = I
    eye = np.eye(k)
    taken = np.zeros(m, dtype=bool)
    picks = np.empty(count, dtype=np.int64)
    trace = np.empty(count)
    value = 0.0
    for step in range(count):
        sign, gain = np.linalg.slogdet(eye + G)  # batched over the candidates
        gain = np.where((sign > 0) & ~taken, gain, -np.inf)
        b = int(np.argmax(gain))
        value += float(gain[b])
        picks[step], trace[step], taken[b] = b, value, True
        U = minv @ blocks[b].T  # (P, 6)
        s_inv = np.linalg.inv(eye + blocks[b] @ U)
        minv = minv - U @ s_inv @ U.T
        minv = 0.5 * (minv + minv.T)
        W = blocks @ U  # (M, 6, 6): J_c M⁻¹ J_bᵀ
        G = G - W @ s_inv @ W.transpose(0, 2, 1)
        G = 0.5 * (G + G.transpose(0, 2, 1))
    return picks, trace


@dataclass(frozen=True)
class PosePlan:
    """The planned joint vectors and what they are worth."""

    q: np.ndarray  # (count, dof), the chain's movable joints in path order
    index: float  # log det M of the plan
    random_index: float  # the same of the pool's first `count` candidates (a uniform random design)
    identifiable: int  # parameter combinations any number of poses identify (the pool's information rank)
    identified: int  # those the plan sees better than the prior (the fit's count)
    random_identified: int
    candidates: int
    seconds: float
    trace: np.ndarray = field(repr=False)  # index after each pick


def plan_poses(chain: CalibrationChain, config: PlanConfig) -> PosePlan:
    """Plan ``config.count`` poses for the geometric calibration of ``chain`` (the module docstring);
    raises :class:`DcmikError` for a count below the parameters the poses must identify or above the
    pool."""
    from threadpoolctl import threadpool_limits

    from dcmik_cli.geometry.arms.urdf import urdf_arm_from_text

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with threadpool_limits(limits=1):
            t0 = time.perf_counter()
            pool = config.pool
            if pool > MAX_CANDIDATES:
                raise DcmikError(f"{ref('candidates')} {pool:,}: at most {MAX_CANDIDATES:,} candidates")
            if config.count > pool:
                raise DcmikError(
                    f"{ref('count')} {config.count:,} is more than the {pool:,} candidates to choose from; "
                    f"give {ref('candidates')} of at least {config.count:,}"
                )
            arm = urdf_arm_from_text(chain.urdf, ee_link=chain.ee_link, base_link=chain.base_link)
            q = arm.sample_joints(pool, np.random.default_rng(config.seed))
            blocks = identification_blocks(chain, q, config.calibration())
            identifiable = identifiable_count(blocks)
            need = max(identifiable, min_rows(chain, default_of(CalibrationConfig, "holdout")))
            if config.count < need:
                raise DcmikError(
                    f"{ref('count')} {config.count}: the path {chain.base_link} -> {chain.ee_link} has {identifiable} "
                    f"identifiable combinations of its {chain.n_params} geometric parameters, and calibrate needs "
                    f"{min_rows(chain, default_of(CalibrationConfig, 'holdout'))} rows; plan at least {need} poses"
                )
            picks, trace = greedy_d_optimal(blocks, config.count)
            chosen, first = blocks[picks], blocks[: config.count]
            return PosePlan(
                q=q[picks],
                index=d_optimality(chosen),
                random_index=d_optimality(first),
                identifiable=identifiable,
                identified=identifiable_count(chosen, 1.0),
                random_identified=identifiable_count(first, 1.0),
                candidates=pool,
                seconds=time.perf_counter() - t0,
                trace=trace,
            )
    finally:
        torch.set_num_threads(threads)
