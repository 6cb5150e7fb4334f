"""The soft arm's spec, its Cosserat-rod equilibrium and its PCC model, against closed forms.

- the spec is read strictly: unknown fields, non-positive lengths or moduli, tendons outside the rod,
  limits out of order are one line naming the field;
- the static rod under its own weight sags as the closed-form (Timoshenko) cantilever
  ``w L⁴ / (8 E I) + w L² / (2 α G A)``, and a tip payload adds ``P L³ / (3 E I) + P L / (α G A)``;
- without gravity the rod is the PCC arc, shortened by the axial strain ``ΣT / (E A)``;
- the PCC model of one segment and of a planar chain of arcs is the closed-form circle;
- the batched equilibrium is the row-by-row one.
"""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest
import torch

from dcmik_cli.errors import DcmikError
from dcmik_cli.geometry.cosserat import SHEAR_FACTOR, centre_lines, tip_frames
from dcmik_cli.geometry.pcc import PccModel
from dcmik_cli.geometry.soft_spec import read_spec, spec_from_json


def tendon3_json() -> dict:
    with open("data/soft/tendon3.json") as f:
        return json.load(f)


ROD = {"length": 0.5, "radius": 0.01, "youngs_modulus": 2e9, "shear_modulus": 7e8, "density": 1000.0}


def one_segment(gravity=(0.0, -9.81, 0.0), payload=0.0, offset=0.005, **rod):
    seg = {**ROD, **rod, "tension_limits": [0.0, 50.0], "tendons": [{"offset": offset, "angle": 0.0}]}
    return spec_from_json({"segments": [seg], "gravity": list(gravity), "payload": payload, "elements": 32})


@pytest.mark.parametrize(
    ("edit", "words"),
    [
        (lambda d: d.update(colour="red"), "unknown field 'colour'"),
        (lambda d: d["segments"][1].update(length=-0.1), "segments[1].length must be positive"),
        (lambda d: d["segments"][0].update(youngs_modulus=0), "segments[0].youngs_modulus must be positive"),
        (lambda d: d["segments"][0].update(shear_modulus=float("nan")), "shear_modulus must be a finite number"),
        (lambda d: d["segments"][2]["tendons"][0].update(offset=0.0095), "lies outside the rod of segments[2]"),
        (lambda d: d["segments"][0]["tendons"][1].update(twist=1), "unknown field 'twist'"),
        (lambda d: d["segments"][0].update(tension_limits=[5, 1]), "must lie below high"),
        (lambda d: d["segments"][0].update(tension_limits=[-1, 1]), "must not be negative"),
        (lambda d: d["segments"][1]["tendons"].pop(), "every segment anchors the same number"),
        (lambda d: d.update(gravity=[0, 1]), "gravity must be"),
        (lambda d: d.update(payload=-0.1), "payload must not be negative"),
        (lambda d: d.update(elements=0), "elements must be an integer"),
        (lambda d: d["segments"][0].pop("density"), "missing field 'density'"),
    ],
)
def test_bad_specs_are_one_line(edit, words) -> None:
    d = tendon3_json()
    edit(d)
    with pytest.raises(DcmikError) as exc:
        spec_from_json(d, "spec.json")
    assert words in str(exc.value) and "\n" not in str(exc.value)


def test_shipped_specs() -> None:
    t3, trunk = read_spec("data/soft/tendon3.json"), read_spec("data/soft/trunk10.json")
    assert (len(t3.segments), t3.dof) == (3, 9) and len(trunk.segments) >= 10
    for spec in (t3, trunk):  # slack tendons: the sag under its own weight is at least 5 % of the length
        lo, _ = spec.limits()
        p, _ = tip_frames(spec, lo[None])
        g = np.asarray(spec.gravity) / np.linalg.norm(spec.gravity)
        assert spec.payload == 0 and float(p[0] @ g) >= 0.05 * spec.length


def test_cantilever_sag_under_its_weight() -> None:
    spec = one_segment()
    p, _ = tip_frames(spec, np.zeros((1, 1)))
    r, L, E, G = ROD["radius"], ROD["length"], ROD["youngs_modulus"], ROD["shear_modulus"]
    A, inertia = math.pi * r**2, math.pi * r**4 / 4
    w = ROD["density"] * A * 9.81
    closed = w * L**4 / (8 * E * inertia) + w * L**2 / (2 * SHEAR_FACTOR * G * A)
    assert -p[0, 1] == pytest.approx(closed, rel=1e-4)  # small deflection (0.3 % of L): the linear beam
    assert abs(p[0, 0]) < 1e-12


def test_cantilever_with_tip_payload() -> None:
    mass = 0.05
    r, L, E, G = ROD["radius"], ROD["length"], ROD["youngs_modulus"], ROD["shear_modulus"]
    A, inertia = math.pi * r**2, math.pi * r**4 / 4
    bare, _ = tip_frames(one_segment(), np.zeros((1, 1)))
    loaded, _ = tip_frames(one_segment(payload=mass), np.zeros((1, 1)))
    P = mass * 9.81
    closed = P * L**3 / (3 * E * inertia) + P * L / (SHEAR_FACTOR * G * A)
    assert bare[0, 1] - loaded[0, 1] == pytest.approx(closed, rel=1e-3)


def test_weightless_rod_is_the_pcc_arc() -> None:
    spec = spec_from_json({**tendon3_json(), "gravity": [0.0, 0.0, 0.0]}, "weightless")
    lo, hi = spec.limits()
    q = lo + np.random.default_rng(1).random((64, spec.dof)) * (hi - lo)
    p, R = tip_frames(spec, q)
    Rp, pp = PccModel(spec).tip(torch.from_numpy(q))
    strain = max(q.sum(axis=1).max() / (s.youngs_modulus * math.pi * s.radius**2) for s in spec.segments)
    assert np.abs(p - pp.numpy()).max() < 2 * strain * spec.length  # the shortening PCC leaves out
    assert np.abs(R - Rp.numpy()).max() < 4 * strain
    bent = np.linalg.norm(pp.numpy()[:, :2], axis=1)
    assert bent.min() > 0.01  # the tendons really bend it


def test_pcc_single_arc_closed_form() -> None:
    spec = one_segment(gravity=(0, 0, 0), offset=0.004, youngs_modulus=1e7)
    T = torch.tensor([[0.0], [1e-9], [0.2], [3.0]], dtype=torch.float64)
    R, p = PccModel(spec).tip(T)
    EI = 1e7 * math.pi * 0.01**4 / 4
    for t, pk, Rk in zip(T[:, 0].tolist(), p, R, strict=True):
        kappa, L = t * 0.004 / EI, 0.5
        theta = kappa * L
        # a tendon at +x bends the rod towards +x in the x-z plane: the circle of radius 1/kappa
        x = 2 * math.sin(theta / 2) ** 2 / kappa if kappa > 0 else 0.0  # (1 - cos θ) / κ without cancelling
        z = math.sin(theta) / kappa if kappa > 0 else L
        assert pk.tolist() == pytest.approx([x, 0.0, z], abs=1e-12)
        assert Rk[:, 2].tolist() == pytest.approx([math.sin(theta), 0.0, math.cos(theta)], abs=1e-12)


def test_pcc_planar_chain_closed_form() -> None:
    d = tendon3_json()
    d["gravity"] = [0.0, 0.0, 0.0]
    for k, seg in enumerate(d["segments"]):  # every tendon in the x-z plane, at +x
        seg["tendons"] = [{"offset": 0.005, "angle": 0.0}]
        d["segments"][k] = seg
    spec = spec_from_json(d)
    q = np.array([[3.0, 1.0, 2.0], [0.0, 0.0, 5.0]])
    _, p = PccModel(spec).tip(torch.from_numpy(q))
    for row, pk in zip(q, p, strict=True):
        x = z = heading = 0.0
        for k, seg in enumerate(spec.segments):  # segment k carries the tendons of segments k and beyond
            EI = seg.youngs_modulus * math.pi * seg.radius**4 / 4
            kappa, L = row[k:].sum() * 0.005 / EI, seg.length
            if kappa > 0:
                dx, dz = (1 - math.cos(kappa * L)) / kappa, math.sin(kappa * L) / kappa
            else:
                dx, dz = 0.0, L
            c, s = math.cos(heading), math.sin(heading)
            x, z = x + c * dx + s * dz, z - s * dx + c * dz
            heading += kappa * L
        assert pk.tolist() == pytest.approx([x, 0.0, z], abs=1e-12)


def test_batched_equals_row_by_row_and_shape_ends_at_tip() -> None:
    spec = read_spec("data/soft/tendon3.json")
    lo, hi = spec.limits()
    q = lo + np.random.default_rng(2).random((6, spec.dof)) * (hi - lo)
    p, R = tip_frames(spec, q)
    rows = [tip_frames(spec, q[i : i + 1]) for i in range(len(q))]
    assert np.abs(p - np.concatenate([r[0] for r in rows])).max() < 1e-9
    assert np.abs(R - np.concatenate([r[1] for r in rows])).max() < 1e-9
    assert np.abs(centre_lines(spec, q)[:, -1] - p).max() < 1e-12
    assert np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max() < 1e-12


def test_spec_round_trip() -> None:
    spec = read_spec("data/soft/trunk10.json")
    assert spec_from_json(copy.deepcopy(spec.to_json())) == spec
