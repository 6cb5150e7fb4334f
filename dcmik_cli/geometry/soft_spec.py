"""The JSON spec of a tendon-driven soft continuum arm (docs/design.md §1.8), read strictly.

A soft arm is a slender elastic rod clamped at its base, leaving the base frame along its ``+z`` axis,
made of ``segments`` laid end to end. Each segment is a uniform solid circular rod (``length``,
``radius`` in metres, ``youngs_modulus`` and ``shear_modulus`` in pascals, ``density`` in kg/m³) and
ends its own ``tendons``: each runs straight from the base, parallel to the rod's centre line at a fixed
``offset`` (m) from it and at an ``angle`` (rad, about the rod's axis from the base frame's ``x``) in the
cross-section, through every segment before its own, and is anchored at its segment's end. A tendon's
tension in newtons, within its segment's ``tension_limits`` ``[low, high]`` (``0 ≤ low < high``; a
tendon cannot push), is the arm's joint value. ``gravity`` (m/s², a 3-vector in the base frame) and an
optional point ``payload`` (kg) at the tip load the rod; ``elements`` (per segment, default 16) is the
simulator's integration grid.

Every segment has the same number of tendons: one recurrent step of the forward model is one segment,
its step input the tensions of the tendons anchored there. Joint ``s{k}_t{j}`` is tendon ``j`` of
segment ``k``. Anything else — an unknown field, a length, radius, modulus or density that is not a
positive finite number, a tendon outside the rod of a segment it passes, limits out of order — is one
:class:`~dcmik_cli.errors.DcmikError` line naming the field (``segments[1].length``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dcmik_cli.errors import DcmikError
from dcmik_cli.limits import MAX_STEP_WIDTH

MAX_SEGMENTS = 64
MAX_TENDONS = MAX_STEP_WIDTH  # per segment: one recurrent step's input (three at 120° is the usual)
MAX_ELEMENTS = 256  # integration steps per segment
SPEC_KEYS = {"name", "segments", "gravity", "payload", "elements", "note"}
SEGMENT_KEYS = {"length", "radius", "youngs_modulus", "shear_modulus", "density", "tendons", "tension_limits"}
TENDON_KEYS = {"offset", "angle"}
MAX_SPEC_BYTES = 1_000_000


@dataclass(frozen=True)
class Segment:
    """One uniform segment: its rod and the tendons anchored at its end."""

    length: float
    radius: float
    youngs_modulus: float
    shear_modulus: float
    density: float
    offsets: tuple[float, ...]  # each tendon's distance from the centre line (m)
    angles: tuple[float, ...]  # each tendon's angle in the cross-section (rad)
    tension_limits: tuple[float, float]  # newtons


@dataclass(frozen=True)
class SoftSpec:
    """A checked soft-arm spec; :meth:`to_json` gives back its canonical JSON object."""

    name: str
    segments: tuple[Segment, ...]
    gravity: tuple[float, float, float]
    payload: float
    elements: int

    @property
    def tendons_per_segment(self) -> int:
        return len(self.segments[0].offsets)

    @property
    def dof(self) -> int:
        return len(self.segments) * self.tendons_per_segment

    @property
    def length(self) -> float:
        """The rod's length in metres (the arm length of the 9-vector)."""
        return float(sum(s.length for s in self.segments))

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(f"s{k}_t{j}" for k in range(len(self.segments)) for j in range(self.tendons_per_segment))

    def limits(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lower, upper)`` tensions in newtons, ``(dof,)`` each."""
        t = self.tendons_per_segment
        lo = np.repeat([s.tension_limits[0] for s in self.segments], t).astype(np.float64)
        hi = np.repeat([s.tension_limits[1] for s in self.segments], t).astype(np.float64)
        return lo, hi

    def mass(self) -> float:
        """The rod's mass in kg (the payload apart)."""
        return float(sum(s.density * math.pi * s.radius**2 * s.length for s in self.segments))

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "gravity": list(self.gravity),
            "payload": self.payload,
            "elements": self.elements,
            "segments": [
                {
                    "length": s.length,
                    "radius": s.radius,
                    "youngs_modulus": s.youngs_modulus,
                    "shear_modulus": s.shear_modulus,
                    "density": s.density,
                    "tension_limits": list(s.tension_limits),
                    "tendons": [{"offset": o, "angle": a} for o, a in zip(s.offsets, s.angles, strict=True)],
                }
                for s in self.segments
            ],
        }


def _number(value: Any, where: str, *, positive: bool = False, non_negative: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise DcmikError(f"{where} must be a finite number, got {value!r}")
    if positive and not value > 0:
        raise DcmikError(f"{where} must be positive, got {value!r}")
    if non_negative and value < 0:
        raise DcmikError(f"{where} must not be negative, got {value!r}")
    return float(value)


def _object(value: Any, keys: set[str], where: str, required: set[str]) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise DcmikError(f"{where} must be a JSON object")
    unknown = sorted(set(value) - keys)
    if unknown:
        raise DcmikError(f"{where}: unknown field {unknown[0]!r}; known: {', '.join(sorted(keys))}")
    missing = sorted(required - set(value))
    if missing:
        raise DcmikError(f"{where}: missing field {missing[0]!r}")
    return value


def _segment(d: Any, where: str) -> Segment:
    d = _object(d, SEGMENT_KEYS, where, SEGMENT_KEYS)
    length = _number(d["length"], f"{where}.length", positive=True)
    radius = _number(d["radius"], f"{where}.radius", positive=True)
    youngs = _number(d["youngs_modulus"], f"{where}.youngs_modulus", positive=True)
    shear = _number(d["shear_modulus"], f"{where}.shear_modulus", positive=True)
    density = _number(d["density"], f"{where}.density", positive=True)
    limits = d["tension_limits"]
    if not isinstance(limits, list) or len(limits) != 2:
        raise DcmikError(f"{where}.tension_limits must be [low, high] in newtons")
    lo = _number(limits[0], f"{where}.tension_limits[0]", non_negative=True)
    hi = _number(limits[1], f"{where}.tension_limits[1]", positive=True)
    if not lo < hi:
        raise DcmikError(f"{where}.tension_limits: low {lo:g} N must lie below high {hi:g} N")
    tendons = d["tendons"]
    if not isinstance(tendons, list) or not 1 <= len(tendons) <= MAX_TENDONS:
        raise DcmikError(f"{where}.tendons must be a list of 1 to {MAX_TENDONS} tendons")
    offsets, angles = [], []
    for j, t in enumerate(tendons):
        tw = f"{where}.tendons[{j}]"
        t = _object(t, TENDON_KEYS, tw, TENDON_KEYS)
        offsets.append(_number(t["offset"], f"{tw}.offset", non_negative=True))
        angles.append(_number(t["angle"], f"{tw}.angle"))
    return Segment(length, radius, youngs, shear, density, tuple(offsets), tuple(angles), (lo, hi))


def spec_from_json(d: Any, where: str = "soft arm") -> SoftSpec:
    """Check a spec's JSON object (or a stored copy of it) and make it a :class:`SoftSpec`."""
    d = _object(d, SPEC_KEYS, where, {"segments"})
    name = d.get("name", "soft")
    if not isinstance(name, str) or not name or len(name) > 64:
        raise DcmikError(f"{where}: name must be a short string")
    raw = d["segments"]
    if not isinstance(raw, list) or not 1 <= len(raw) <= MAX_SEGMENTS:
        raise DcmikError(f"{where}: segments must be a list of 1 to {MAX_SEGMENTS} segments")
    segments = tuple(_segment(s, f"{where}: segments[{k}]") for k, s in enumerate(raw))
    width = len(segments[0].offsets)
    for k, s in enumerate(segments):
        if len(s.offsets) != width:
            raise DcmikError(
                f"{where}: segments[{k}] has {len(s.offsets)} tendons, segments[0] {width}; every segment "
                "anchors the same number (one recurrent step is one segment)"
            )
        for j, offset in enumerate(s.offsets):  # a tendon runs through every segment up to its own
            for i in range(k + 1):
                if offset >= segments[i].radius:
                    raise DcmikError(
                        f"{where}: segments[{k}].tendons[{j}].offset {offset:g} m lies outside the rod of "
                        f"segments[{i}] (radius {segments[i].radius:g} m)"
                    )
    gravity = d.get("gravity", [0.0, 0.0, -9.81])
    if not isinstance(gravity, list) or len(gravity) != 3:
        raise DcmikError(f"{where}: gravity must be [gx, gy, gz] in m/s² (base frame)")
    g = tuple(_number(v, f"{where}: gravity[{i}]") for i, v in enumerate(gravity))
    payload = _number(d.get("payload", 0.0), f"{where}: payload", non_negative=True)
    elements = d.get("elements", 16)
    if isinstance(elements, bool) or not isinstance(elements, int) or not 1 <= elements <= MAX_ELEMENTS:
        raise DcmikError(f"{where}: elements must be an integer from 1 to {MAX_ELEMENTS}, got {elements!r}")
    return SoftSpec(name, segments, (g[0], g[1], g[2]), payload, elements)


def is_soft_spec_file(path: str | Path) -> bool:
    """Whether ``path`` is a JSON file whose object has ``segments`` (a soft-arm spec, not another JSON)."""
    p = Path(path)
    if p.suffix.lower() != ".json" or not p.is_file():
        return False
    try:
        if p.stat().st_size > MAX_SPEC_BYTES:
            return False
        d = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, ValueError, RecursionError):
        return False
    return isinstance(d, dict) and "segments" in d


def read_spec(path: str | Path, where: str | None = None) -> SoftSpec:
    """The spec in the JSON file ``path``; unreadable or bad: one :class:`DcmikError` line."""
    p = Path(path)
    where = where or str(p)
    try:
        if p.stat().st_size > MAX_SPEC_BYTES:
            raise DcmikError(f"{where}: larger than {MAX_SPEC_BYTES:,} bytes; not a soft-arm spec")
        d = json.loads(p.read_text())
    except FileNotFoundError:
        raise DcmikError(f"{where}: file not found") from None
    except RecursionError:
        raise DcmikError(f"{where}: nested too deeply; not a soft-arm spec") from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise DcmikError(f"{where}: not a readable JSON file ({str(exc).splitlines()[0][:120]})") from None
    return spec_from_json(d, where)
