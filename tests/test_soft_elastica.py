"""The soft arm's static Cosserat rod against PyElastica: the same rod relaxed dynamically to rest.

PyElastica (tests/elastica_reference.py) discretises the rod into 20 elements per segment and steps
its dynamics with damping until the rod rests; dcmik shoots the static boundary-value problem. Their
tips agree to within 4 mm (1.3 % of the 0.3 m arm; 0.7 to 3.0 mm measured) on tendon3 slack, with
one tendon per segment at its limit, at random tensions and with a tip payload; the gap is
PyElastica's discretisation (it halves with every doubling of its elements without gravity) and its
finite-strain bending law (stiffer by ``1/ε³`` under the tendons' 1 % compression). docs/design.md
§1.8 states the measured numbers.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dcmik_cli.geometry.cosserat import tip_frames
from dcmik_cli.geometry.soft_spec import read_spec
from tests.elastica_reference import elastica_centre_line

TOLERANCE_M = 4e-3


@pytest.mark.slow
def test_static_rod_agrees_with_pyelastica_at_rest() -> None:
    spec = read_spec("data/soft/tendon3.json")
    lo, hi = spec.limits()
    rows = [
        (spec, lo),  # slack: the sag under its own weight
        (spec, hi * np.array([1, 0, 0, 0, 1, 0, 0, 0, 1])),  # one tendon per segment at its limit
        (spec, lo + (hi - lo) * np.random.default_rng(3).random(spec.dof)),
        (dataclasses.replace(spec, payload=0.02), lo + 0.5 * (hi - lo) * np.array([0, 1, 1, 0, 0, 1, 1, 0, 0])),
    ]
    gaps = []
    for s, tensions in rows:  # PyElastica has no batch: one rod at a time
        ours, _ = tip_frames(s, tensions[None])
        theirs = elastica_centre_line(s, tensions, seconds=0.8)[-1]
        gaps.append(float(np.linalg.norm(ours[0] - theirs)))
        moved = float(np.linalg.norm(theirs - [0, 0, s.length]))
        assert moved > 0.015  # every configuration really deflects (by more than 5x the tolerance)
    print("tip gaps to PyElastica (mm):", [round(1e3 * g, 2) for g in gaps])
    assert max(gaps) < TOLERANCE_M, gaps
