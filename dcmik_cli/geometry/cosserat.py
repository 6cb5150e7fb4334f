"""Static equilibrium of a soft arm's Cosserat rod under tendon tensions, gravity and a tip payload.

The rod (docs/design.md §1.8) is a Cosserat rod clamped at the base: centre line ``p(s)``, material
frame ``R(s)`` (its third column the tangent direction), arc length ``s ∈ [0, L]``. With ``n(s)`` and
``m(s)`` the force and moment the part beyond ``s`` exerts on the part before it (base frame), the
external loads (the rod's weight ``ρ A g`` per metre and the payload ``m_p g`` at the tip) give::

    n(s) = g · (mass of the rod beyond s + m_p)         (known before the shape is)
    p' = R v,   R' = R [u]×,   m' = −p' × n,            p(0) = 0, R(0) = I, m(L) = 0

Each tendon runs at a fixed offset ``r`` in the cross-section along the rod's tangent and is anchored at
its segment's end; cutting rod and tendons at ``s`` shows that a tendon of tension ``T`` crossing the cut
adds the body couple ``T (e3 × r)`` and the axial compression ``T`` to what the rod's material carries.
The constitutive law (linear elastic, the straight rod unstressed) then gives the body curvature and
strain::

    u = K⁻¹ (Rᵀ m + Σ T (e3 × r)),   v = e3 + S⁻¹ (Rᵀ n − Σ T e3)
    K = diag(E I, E I, G J),   S = diag(α G A, α G A, E A),   α = 27/28 (PyElastica's shear factor)

The boundary-value problem is solved by shooting: the base moment ``m(0)`` (three unknowns) is found by
Newton's method with a forward-difference Jacobian (four integrations side by side) so that the tip is
free, ``m(L) = 0``; each integration is classical Runge–Kutta (``elements`` steps per segment, the frame
re-orthonormalised after every step). The first guess is the base moment of the weight hung on the
gravity-free shape. Everything is batched over samples in numpy float64: no loop over samples.

Without gravity and payload the tendons' couples are constant along each segment and the solution is
the piecewise-constant-curvature arc (:mod:`dcmik_cli.geometry.pcc`), shortened by the axial strain. The solver
is checked against the closed-form cantilever sag ``w L⁴ / (8 E I)`` and against PyElastica, the same
rod relaxed dynamically to rest (tests/test_soft_rod.py, tests/test_soft_elastica.py; agreement in
docs/design.md §1.8).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dcmik_cli.errors import DcmikError
from dcmik_cli.geometry.soft_spec import SoftSpec

SHEAR_FACTOR = 27.0 / 28.0  # PyElastica's Timoshenko shear coefficient for a circular section
NEWTON_ITERATIONS = 30
TOLERANCE = 1e-10  # |m(L)| relative to the weight's moment scale
CHUNK = 4096  # samples per integration batch


@dataclass(frozen=True)
class RodTables:
    """The spec's per-step constants along the integration grid (``steps = segments × elements``)."""

    h: np.ndarray  # (steps,) step length
    s0: np.ndarray  # (steps,) arc length at each step's start
    k_inv: np.ndarray  # (steps, 3) 1 / diag(K)
    s_inv: np.ndarray  # (steps, 3) 1 / diag(S)
    couple: np.ndarray  # (steps, dof, 3): body couple per newton of each tendon (zero where it does not cross)
    axial: np.ndarray  # (steps, dof): 1 where the tendon crosses the step
    mass_after: np.ndarray  # (steps, 3) mass beyond the step's start, at its middle and at its end (+ payload)
    g: np.ndarray  # (3,)
    weight_moment: float  # |g| (M + m_p) L: the scale of the base moment


def rod_tables(spec: SoftSpec) -> RodTables:
    n_seg, e = len(spec.segments), spec.elements
    width = spec.tendons_per_segment
    lengths = np.array([s.length for s in spec.segments])
    lin_mass = np.array([s.density * np.pi * s.radius**2 for s in spec.segments])
    h = np.repeat(lengths / e, e)
    seg = np.repeat(np.arange(n_seg), e)
    s0 = np.concatenate([[0.0], np.cumsum(h)[:-1]])
    area = np.array([np.pi * s.radius**2 for s in spec.segments])
    inertia = np.array([np.pi * s.radius**4 / 4 for s in spec.segments])
    youngs = np.array([s.youngs_modulus for s in spec.segments])
    shear = np.array([s.shear_modulus for s in spec.segments])
    k = np.stack([youngs * inertia, youngs * inertia, shear * 2 * inertia], axis=1)
    sm = np.stack([SHEAR_FACTOR * shear * area, SHEAR_FACTOR * shear * area, youngs * area], axis=1)
    offsets = np.array([s.offsets for s in spec.segments]).reshape(-1)  # (dof,)
    angles = np.array([s.angles for s in spec.segments]).reshape(-1)
    r = np.stack([offsets * np.cos(angles), offsets * np.sin(angles), np.zeros_like(offsets)], axis=1)
    e3_cross_r = np.cross(np.array([0.0, 0.0, 1.0]), r)  # (dof, 3)
    anchor = np.repeat(np.arange(n_seg), width)  # the segment each tendon ends in
    crosses = (seg[:, None] <= anchor[None, :]).astype(np.float64)  # (steps, dof)
    seg_mass = lin_mass * lengths
    mass_beyond_seg_end = np.concatenate([np.cumsum(seg_mass[::-1])[::-1][1:], [0.0]])  # after each segment
    s_in_seg = s0 - np.concatenate([[0.0], np.cumsum(lengths)])[seg]
    rest = mass_beyond_seg_end[seg] + spec.payload
    mass_after = np.stack(
        [
            rest + lin_mass[seg] * (lengths[seg] - s_in_seg),
            rest + lin_mass[seg] * (lengths[seg] - s_in_seg - h / 2),
            rest + lin_mass[seg] * (lengths[seg] - s_in_seg - h),
        ],
        axis=1,
    )
    g = np.asarray(spec.gravity, dtype=np.float64)
    scale = float(np.linalg.norm(g) * (spec.mass() + spec.payload) * spec.length)
    return RodTables(
        h=h,
        s0=s0,
        k_inv=1.0 / k[seg],
        s_inv=1.0 / sm[seg],
        couple=crosses[:, :, None] * e3_cross_r[None, :, :],
        axial=crosses,
        mass_after=mass_after,
        g=g,
        weight_moment=max(scale, 1e-12),
    )


def _orthonormal(R: np.ndarray) -> np.ndarray:
    """Gram–Schmidt on the columns, the tangent (third) column first."""
    z = R[..., 2]
    z = z / np.linalg.norm(z, axis=-1, keepdims=True)
    x = R[..., 0] - np.sum(R[..., 0] * z, axis=-1, keepdims=True) * z
    x = x / np.linalg.norm(x, axis=-1, keepdims=True)
    return np.stack([x, np.cross(z, x), z], axis=-1)


def _rhs(
    R: np.ndarray, m: np.ndarray, n: np.ndarray, tc: np.ndarray, ta: np.ndarray, k_inv: np.ndarray, s_inv: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(p', R', m')`` of rows ``R (B, 3, 3)``, ``m (B, 3)`` under the force ``n (3,)`` (world), the
    tendons' body couple ``tc (B, 3)`` and axial compression ``ta (B,)``."""
    Rt_m = np.einsum("bji,bj->bi", R, m)
    Rt_n = np.einsum("bji,j->bi", R, n)
    u = k_inv * (Rt_m + tc)
    v = s_inv * Rt_n
    v[:, 2] -= s_inv[2] * ta
    v[:, 2] += 1.0
    dp = np.einsum("bij,bj->bi", R, v)
    zero = np.zeros_like(u[:, 0])
    hat = np.stack(
        [
            np.stack([zero, -u[:, 2], u[:, 1]], -1),
            np.stack([u[:, 2], zero, -u[:, 0]], -1),
            np.stack([-u[:, 1], u[:, 0], zero], -1),
        ],
        axis=1,
    )
    dR = R @ hat
    dm = -np.cross(dp, n)
    return dp, dR, dm


def integrate(
    tables: RodTables, tensions: np.ndarray, m0: np.ndarray, keep_shape: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """Shoot from the base: ``tensions (B, dof)``, base moments ``m0 (B, 3)`` → tip ``p (B, 3)``,
    ``R (B, 3, 3)``, tip moment ``m (B, 3)`` and, with ``keep_shape``, the centre line ``(B, steps + 1, 3)``."""
    B = len(tensions)
    p = np.zeros((B, 3))
    R = np.broadcast_to(np.eye(3), (B, 3, 3)).copy()
    m = np.array(m0, dtype=np.float64, copy=True)
    shape = [p.copy()] if keep_shape else None
    tc_all = np.einsum("bd,sdk->sbk", tensions, tables.couple)  # (steps, B, 3)
    ta_all = tensions @ tables.axial.T  # (B, steps)
    for i, h in enumerate(tables.h):  # the integration grid, not samples
        tc, ta, ki, si = tc_all[i], ta_all[:, i], tables.k_inv[i], tables.s_inv[i]
        n0, n1, n2 = (tables.g * tables.mass_after[i, j] for j in range(3))
        dp1, dR1, dm1 = _rhs(R, m, n0, tc, ta, ki, si)
        dp2, dR2, dm2 = _rhs(R + h / 2 * dR1, m + h / 2 * dm1, n1, tc, ta, ki, si)
        dp3, dR3, dm3 = _rhs(R + h / 2 * dR2, m + h / 2 * dm2, n1, tc, ta, ki, si)
        dp4, dR4, dm4 = _rhs(R + h * dR3, m + h * dm3, n2, tc, ta, ki, si)
        p = p + h / 6 * (dp1 + 2 * dp2 + 2 * dp3 + dp4)
        R = _orthonormal(R + h / 6 * (dR1 + 2 * dR2 + 2 * dR3 + dR4))
        m = m + h / 6 * (dm1 + 2 * dm2 + 2 * dm3 + dm4)
        if shape is not None:
            shape.append(p.copy())
    return p, R, m, (np.stack(shape, axis=1) if shape is not None else None)


def _first_guess(tables: RodTables, tensions: np.ndarray) -> np.ndarray:
    """The base moment of the weight and payload hung on the gravity-free shape."""
    gravity_free = RodTables(**{**tables.__dict__, "mass_after": np.zeros_like(tables.mass_after)})
    _, _, _, shape = integrate(gravity_free, tensions, np.zeros((len(tensions), 3)), keep_shape=True)
    assert shape is not None
    mids = 0.5 * (shape[:, 1:] + shape[:, :-1])  # (B, steps, 3)
    dm = (tables.mass_after[:, 0] - tables.mass_after[:, 2])[None, :, None] * tables.g  # weight of each step
    moment = np.cross(mids, dm).sum(axis=1)
    payload = tables.mass_after[-1, 2]
    return moment + np.cross(shape[:, -1], payload * tables.g)


def solve_rod(
    tables: RodTables, tensions: np.ndarray, keep_shape: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Equilibrium of ``tensions (B, dof)`` newtons: tip ``p (B, 3)`` metres, ``R (B, 3, 3)`` and, with
    ``keep_shape``, the centre line ``(B, steps + 1, 3)``. A row Newton cannot bring to a free tip
    (a rod buckled under its weight, say) is a :class:`DcmikError`."""
    B = len(tensions)
    m0 = _first_guess(tables, tensions)
    scale = tables.weight_moment
    eps = 1e-6 * scale
    done = np.zeros(B, dtype=bool)
    resid = np.full(B, np.inf)
    for _ in range(NEWTON_ITERATIONS):
        todo = ~done
        if not todo.any():
            break
        t, m = tensions[todo], m0[todo]
        k = len(t)
        probes = np.concatenate([m, m + eps * np.eye(3)[0], m + eps * np.eye(3)[1], m + eps * np.eye(3)[2]])
        _, _, tip_m, _ = integrate(tables, np.concatenate([t] * 4), probes)
        f = tip_m[:k]
        J = np.stack([(tip_m[(j + 1) * k : (j + 2) * k] - f) / eps for j in range(3)], axis=-1)  # (k, 3, 3)
        norm = np.linalg.norm(f, axis=1) / scale
        resid[todo] = norm
        ok = norm < TOLERANCE
        idx = np.flatnonzero(todo)
        done[idx[ok]] = True
        step = np.linalg.solve(J[~ok], -f[~ok][:, :, None])[:, :, 0]
        cap = 0.5 * scale / np.maximum(np.linalg.norm(step, axis=1, keepdims=True), 1e-300)  # no wild steps
        m0[idx[~ok]] = m[~ok] + step * np.minimum(1.0, cap)
    if not done.all():
        bad = int(np.argmax(~done))
        raise DcmikError(
            f"the rod's equilibrium did not converge for tensions {np.round(tensions[bad], 3).tolist()} N "
            f"(tip moment {resid[bad]:.2g} of the weight's); the arm may buckle under its weight"
        )
    p, R, _, shape = integrate(tables, tensions, m0, keep_shape=keep_shape)
    return p, R, shape


def tip_frames(spec: SoftSpec, tensions: np.ndarray, chunk: int = CHUNK) -> tuple[np.ndarray, np.ndarray]:
    """Tip positions ``(N, 3)`` in metres and frames ``(N, 3, 3)`` of ``tensions (N, dof)`` newtons,
    solved ``chunk`` rows at a time."""
    tensions = np.asarray(tensions, dtype=np.float64).reshape(-1, spec.dof)
    tables = rod_tables(spec)
    ps, Rs = [], []
    for i in range(0, len(tensions), chunk):  # memory bounded; every chunk is one batch
        p, R, _ = solve_rod(tables, tensions[i : i + chunk])
        ps.append(p)
        Rs.append(R)
    if not ps:
        return np.zeros((0, 3)), np.zeros((0, 3, 3))
    return np.concatenate(ps), np.concatenate(Rs)


def centre_lines(spec: SoftSpec, tensions: np.ndarray) -> np.ndarray:
    """The equilibrium centre lines ``(N, steps + 1, 3)`` in metres (figures, the PyElastica check)."""
    tensions = np.asarray(tensions, dtype=np.float64).reshape(-1, spec.dof)
    _, _, shape = solve_rod(rod_tables(spec), tensions, keep_shape=True)
    assert shape is not None
    return shape
