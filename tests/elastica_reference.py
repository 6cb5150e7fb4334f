"""PyElastica's answer for a soft arm: the same Cosserat rod, relaxed dynamically to rest (tests only).

The rod of a spec (:mod:`dcmik_cli.geometry.soft_spec`) as a PyElastica ``CosseratRod`` clamped at its base
(``OneEndFixedBC``), loaded by ``GravityForces`` and the payload as ``EndpointForces``, damped by
``AnalyticalLinearDamper`` and stepped with ``PositionVerlet`` until it rests. The tendons enter as
what they are in the rod's balance (:mod:`dcmik_cli.geometry.cosserat`): a tendon of tension ``T`` at offset
``r`` adds the body couple ``T (e3 × r)`` and the axial compression ``T`` wherever it runs, i.e. it
shifts the rod's unstressed curvature by ``B⁻¹ T (e3 × r)`` and its unstressed axial strain by
``−T / (E A)`` (PyElastica's ``rest_kappa`` and ``rest_sigma``); where a tendon ends between two
elements the Voronoi node takes the mean of the couples on either side.
"""

from __future__ import annotations

import numpy as np

from dcmik_cli.geometry.soft_spec import SoftSpec


def elastica_centre_line(
    spec: SoftSpec,
    tensions: np.ndarray,
    per_segment: int = 20,
    seconds: float = 1.5,
    dt: float = 2e-5,
    damping: float = 30.0,
) -> np.ndarray:
    """The rod's centre line at rest ``(nodes, 3)`` in metres for one row of ``tensions`` (newtons)."""
    import elastica as ea

    class Rod(ea.BaseSystemCollection, ea.Constraints, ea.Forcing, ea.Damping):
        pass

    sim = Rod()
    n_seg = len(spec.segments)
    n = n_seg * per_segment
    seg = np.repeat(np.arange(n_seg), per_segment)
    radius = np.array([s.radius for s in spec.segments])[seg]
    E = spec.segments[0].youngs_modulus
    G = spec.segments[0].shear_modulus
    if any(s.youngs_modulus != E or s.shear_modulus != G for s in spec.segments):
        raise ValueError("the reference takes one Young's and one shear modulus for the whole rod")
    lengths = np.array([s.length for s in spec.segments])
    if np.ptp(lengths) > 1e-12 or len({s.density for s in spec.segments}) != 1:
        raise ValueError("the reference takes segments of one length and one density")
    rod = ea.CosseratRod.straight_rod(
        n,
        np.zeros(3),
        np.array([0.0, 0.0, 1.0]),
        np.array([1.0, 0.0, 0.0]),
        spec.length,
        radius,
        spec.segments[0].density,
        youngs_modulus=E,
        shear_modulus=G,
    )
    width = spec.tendons_per_segment
    offsets = np.array([s.offsets for s in spec.segments]).reshape(-1)
    angles = np.array([s.angles for s in spec.segments]).reshape(-1)
    e3_cross_r = np.stack([-offsets * np.sin(angles), offsets * np.cos(angles), np.zeros_like(offsets)], axis=1)
    anchor = np.repeat(np.arange(n_seg), width)
    crosses = (seg[:, None] <= anchor[None, :]).astype(np.float64)  # (elements, dof)
    couple = (crosses * tensions[None, :]) @ e3_cross_r  # (elements, 3) body couple per element
    couple_v = 0.5 * (couple[1:] + couple[:-1])  # Voronoi nodes between elements
    bend = rod.bend_matrix  # (3, 3, voronoi)
    rest_kappa = np.stack([np.linalg.solve(bend[:, :, i], couple_v[i]) for i in range(n - 1)], axis=1)
    rod.rest_kappa[:] = rest_kappa
    area = np.pi * radius**2
    rod.rest_sigma[2, :] = -(crosses @ tensions) / (E * area)
    sim.append(rod)
    sim.constrain(rod).using(ea.OneEndFixedBC, constrained_position_idx=(0,), constrained_director_idx=(0,))
    sim.add_forcing_to(rod).using(ea.GravityForces, acc_gravity=np.asarray(spec.gravity))
    if spec.payload > 0:
        tip = np.asarray(spec.gravity) * spec.payload
        sim.add_forcing_to(rod).using(ea.EndpointForces, start_force=np.zeros(3), end_force=tip, ramp_up_time=1e-3)
    sim.dampen(rod).using(ea.AnalyticalLinearDamper, uniform_damping_constant=damping, time_step=dt)
    sim.finalize()
    ea.integrate(ea.PositionVerlet(), sim, seconds, round(seconds / dt), progress_bar=False)
    return np.array(rod.position_collection.T)
