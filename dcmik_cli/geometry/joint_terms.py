"""Non-geometric joint terms: where a real joint goes when it is told ``q`` (docs/design.md §1.6).

A URDF says where the links are; it cannot say that a gear train turns a little more or less than
commanded, or that a joint gives way under the weight it holds. These terms do, in one map from the
commanded joints ``q (B, dof)`` to the angles the joints really take, ``θ'``::

    θ_j  = q_j + Σ_n a_jn sin(n q_j) + b_jn cos(n q_j)            transmission error, own angle
               + Σ_k Σ_n c_jkn sin(n q_k) + d_jkn cos(n q_k)       coupled transmission (other joints)
    θ'   = θ − c ⊙ G(θ)                                            compliance under gravity

``G(θ)`` is the torque that holds each joint still (static gravity, what PyBullet's inverse dynamics
gives at rest): the links' masses and centres from the URDF's ``<inertial>`` elements, lumped onto the
frame after each movable joint (side branches and links past the end effector at their zero, as
PyBullet takes them), plus an unknown **payload** on the end-effector link, a mass ``m`` and a first
moment ``s = m · centre`` (kg·m, end-effector frame) — linear in the torque, so a fit is well posed
where the centre alone would not be. Gravity points along −z of the base frame (``gravity`` m/s²).

The same numbers travel as the plant file of :mod:`dcmik_cli.solving.plants.joint_errors` (``--plant
PLANT.json``): ``transmission`` as ``[n, amplitude, phase]`` (``A sin(n q + φ)`` = ``a sin + b cos``),
``coupled`` as ``[joint, n, amplitude, phase]``, ``compliance`` per joint (rad/N·m), ``payload`` as
``{"mass": kg, "centre": [x, y, z] m}``. Everything here is torch, batched over rows and differentiable
in ``q`` and in the terms (the calibration's Jacobian and the calibrated arm's).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from dcmik_cli.geometry.arms.urdf_reader import origin_matrix

GRAVITY = 9.81


@dataclass(frozen=True)
class MassModel:
    """The arm's masses as seen by its movable joints: ``mass (dof,)`` kg lumped onto the frame after
    movable joint ``i`` (its child link's), ``moment (dof, 3)`` kg·m their first moment in that frame;
    ``tail (4, 4)`` the last movable joint's frame → the end-effector link (for the payload)."""

    mass: np.ndarray
    moment: np.ndarray
    tail: np.ndarray
    axes: np.ndarray  # (dof, 3) in each joint's own frame
    prismatic: np.ndarray  # (dof,) bool

    @property
    def total(self) -> float:
        return float(self.mass.sum())


def _inertial(link: ET.Element) -> tuple[float, np.ndarray]:
    inertial = link.find("inertial")
    if inertial is None:
        return 0.0, np.zeros(3)
    mass = inertial.find("mass")
    m = float(mass.get("value", "0")) if mass is not None else 0.0
    return m, origin_matrix(inertial.find("origin"))[:3, 3]


def mass_model(text: str, base_link: str, ee_link: str) -> MassModel:
    """The :class:`MassModel` of the path ``base_link`` → ``ee_link`` of URDF ``text`` (checked already
    by :func:`~dcmik_cli.geometry.arms.urdf.urdf_arm_from_text`)."""
    root = ET.fromstring(text)
    links = {link.get("name"): link for link in root.findall("link")}
    joints = root.findall("joint")
    by_child = {j.find("child").get("link"): j for j in joints}  # type: ignore[union-attr]
    children: dict[str, list[ET.Element]] = {}
    for j in joints:
        children.setdefault(j.find("parent").get("link"), []).append(j)  # type: ignore[union-attr,arg-type]
    path, cur = [], ee_link
    while cur != base_link:
        path.append(by_child[cur])
        cur = by_child[cur].find("parent").get("link")  # type: ignore[union-attr,assignment]
    path.reverse()
    on_path = {j.find("child").get("link") for j in path}  # type: ignore[union-attr]
    # segment of each path link: the index of the last movable joint above it (-1: rigid with the base)
    segment: dict[str, tuple[int, np.ndarray]] = {base_link: (-1, np.eye(4))}
    axes, prismatic = [], []
    i = -1
    T = np.eye(4)
    for j in path:
        child = j.find("child").get("link")  # type: ignore[union-attr]
        kind = j.get("type")
        if kind == "fixed":
            T = T @ origin_matrix(j.find("origin"))
        else:
            i += 1
            T = np.eye(4)
            a = np.array(
                [
                    float(v)
                    for v in (j.find("axis").get("xyz", "1 0 0") if j.find("axis") is not None else "1 0 0").split()
                ]
            )  # type: ignore[union-attr]
            axes.append(a if kind == "prismatic" else a / np.linalg.norm(a))
            prismatic.append(kind == "prismatic")
        segment[child] = (i, T.copy())  # type: ignore[index]
    dof = i + 1
    mass, moment = np.zeros(dof), np.zeros((dof, 3))
    # every link below the base: its own segment's frame, side branches at their joints' zero
    stack = [(name, seg, T) for name, (seg, T) in segment.items()]
    seen = set(segment)
    while stack:
        name, seg, T = stack.pop()
        if seg >= 0 and name in links:
            m, c = _inertial(links[name])
            mass[seg] += m
            moment[seg] += m * (T[:3, :3] @ c + T[:3, 3])
        for j in children.get(name, []):
            child = j.find("child").get("link")  # type: ignore[union-attr]
            if child in on_path or child in seen:
                continue
            seen.add(child)
            stack.append((child, seg, T @ origin_matrix(j.find("origin"))))  # type: ignore[arg-type]
    _, tail = segment[ee_link]
    return MassModel(mass, moment, tail, np.array(axes).reshape(dof, 3), np.array(prismatic, dtype=bool))


def gravity_torque(
    model: MassModel,
    R: Tensor,
    p: Tensor,
    payload_mass: Tensor | float = 0.0,
    payload_moment: Tensor | None = None,
    gravity: float = GRAVITY,
) -> Tensor:
    """``(B, dof)`` N·m (N for prismatic joints): the torque that holds each joint still, from the frames
    after every movable joint ``R (B, dof, 3, 3)``, ``p (B, dof, 3)`` metres (base frame)."""
    dt = R.dtype
    mass = torch.as_tensor(model.mass, dtype=dt)
    moment_local = torch.as_tensor(model.moment, dtype=dt)
    pm = torch.as_tensor(payload_mass, dtype=dt)
    tail = torch.as_tensor(model.tail, dtype=dt)
    ps = torch.zeros(3, dtype=dt) if payload_moment is None else payload_moment.to(dt)
    # the payload, in the last movable frame: mass m at the tail's origin plus the tail-turned moment
    last = pm * tail[:3, 3] + tail[:3, :3] @ ps
    mass = torch.cat([mass[:-1], (mass[-1] + pm)[None]])
    moment_local = torch.cat([moment_local[:-1], (moment_local[-1] + last)[None]])
    # first moments in the base frame: m_k p_k + R_k s_k
    W = mass[:, None] * p + (R @ moment_local[..., None])[..., 0]  # (B, dof, 3)
    W_below = W.flip(-2).cumsum(-2).flip(-2)
    M_below = mass.flip(0).cumsum(0).flip(0)  # (dof,)
    g = torch.tensor([0.0, 0.0, -gravity], dtype=dt)
    axes = (R @ torch.as_tensor(model.axes, dtype=dt)[..., None])[..., 0]  # world axes (B, dof, 3)
    lever = W_below - M_below[:, None] * p  # Σ m_k (c_k − o_i)
    torque = -(axes * torch.linalg.cross(lever, g.expand_as(lever))).sum(-1)
    if model.prismatic.any():
        force = -(axes * (M_below[:, None] * g)).sum(-1)
        torque = torch.where(torch.as_tensor(model.prismatic), force, torque)
    return torque


@dataclass(frozen=True)
class JointTerms:
    """The non-geometric terms of one arm (see the module docstring), in its movable joints' order."""

    joint_names: tuple[str, ...]
    transmission: np.ndarray = field(repr=False)  # (dof, H, 2): [a, b] of sin(n q), cos(n q), n = 1..H
    coupled: np.ndarray = field(repr=False)  # (dof, dof, H, 2): joint j's error from joint k's angle
    compliance: np.ndarray = field(repr=False)  # (dof,) rad/N·m
    payload_mass: float = 0.0  # kg
    payload_moment: np.ndarray = field(default_factory=lambda: np.zeros(3), repr=False)  # kg·m, ee frame
    gravity: float = GRAVITY

    @staticmethod
    def zero(joint_names: tuple[str, ...], harmonics: int = 3) -> JointTerms:
        n = len(joint_names)
        return JointTerms(tuple(joint_names), np.zeros((n, harmonics, 2)), np.zeros((n, n, harmonics, 2)), np.zeros(n))

    @property
    def needs_gravity(self) -> bool:
        return bool(np.any(self.compliance != 0.0))

    def error(self, q: np.ndarray) -> np.ndarray:
        """``(B, dof)``: the transmission error at commanded ``q`` (radians)."""
        with torch.no_grad():
            t = self.tensors()
            return harmonic_error(torch.as_tensor(q, dtype=torch.float64), t["transmission"], t["coupled"]).numpy()

    @property
    def empty(self) -> bool:
        return not (self.transmission.any() or self.coupled.any() or self.compliance.any())

    def tensors(self, dtype: torch.dtype = torch.float64) -> dict[str, Tensor]:
        return {
            "transmission": torch.as_tensor(self.transmission, dtype=dtype),
            "coupled": torch.as_tensor(self.coupled, dtype=dtype),
            "compliance": torch.as_tensor(self.compliance, dtype=dtype),
            "payload_mass": torch.as_tensor(self.payload_mass, dtype=dtype),
            "payload_moment": torch.as_tensor(self.payload_moment, dtype=dtype),
        }

    # --- the plant file's words ------------------------------------------------------------------
    def to_spec(self) -> dict[str, Any]:
        """The terms as the keys of a ``--plant PLANT.json`` file (amplitude and phase per harmonic)."""
        names = self.joint_names
        out: dict[str, Any] = {}

        def harmonics(ab: np.ndarray) -> list[tuple[int, float, float]]:
            return [(n + 1, float(math.hypot(a, b)), float(math.atan2(b, a))) for n, (a, b) in enumerate(ab) if a or b]

        transmission = {names[j]: [list(t) for t in harmonics(self.transmission[j])] for j in range(len(names))}
        out["transmission"] = {k: v for k, v in transmission.items() if v}
        coupled = {}
        for j, name in enumerate(names):
            terms = [[names[k], *t] for k in range(len(names)) for t in harmonics(self.coupled[j, k])]
            if terms:
                coupled[name] = terms
        out["coupled"] = coupled
        out["compliance"] = {n: float(c) for n, c in zip(names, self.compliance, strict=True) if c}
        if self.payload_mass or np.any(self.payload_moment):
            m = float(self.payload_mass)
            centre = self.payload_moment / m if abs(m) > 1e-9 else np.zeros(3)
            out["payload"] = {"mass": m, "centre": [float(v) for v in centre]}
        out["gravity"] = self.gravity
        return out

    @staticmethod
    def from_parts(
        joint_names: tuple[str, ...],
        transmission: dict[int, list[tuple[float, float, float]]],
        coupled: dict[int, list[tuple[int, float, float, float]]],
        compliance: np.ndarray,
        payload: tuple[float, np.ndarray],
        gravity: float,
    ) -> JointTerms:
        """From the plant file's checked numbers: ``[n, amplitude, phase]`` per joint index."""
        dof = len(joint_names)
        top = max(
            [int(t[0]) for ts in transmission.values() for t in ts]
            + [int(t[1]) for ts in coupled.values() for t in ts]
            + [1]
        )
        trans, coup = np.zeros((dof, top, 2)), np.zeros((dof, dof, top, 2))
        for j, ts in transmission.items():
            for n, amp, phase in ts:
                trans[j, int(n) - 1] += amp * np.array([math.cos(phase), math.sin(phase)])
        for j, ts in coupled.items():
            for k, n, amp, phase in ts:
                coup[j, k, int(n) - 1] += amp * np.array([math.cos(phase), math.sin(phase)])
        m, centre = payload
        return JointTerms(
            tuple(joint_names),
            trans,
            coup,
            np.asarray(compliance, float),
            float(m),
            m * np.asarray(centre, float),
            gravity,
        )


def harmonic_error(q: Tensor, transmission: Tensor, coupled: Tensor) -> Tensor:
    """``(B, dof)``: the transmission error of every joint at commanded ``q (B, dof)``."""
    H = transmission.shape[-2]
    n = torch.arange(1, H + 1, dtype=q.dtype)
    phase = q[..., None] * n  # (B, dof, H)
    basis = torch.stack([torch.sin(phase), torch.cos(phase)], -1)  # (B, dof, H, 2)
    own = (basis * transmission).sum((-1, -2))
    if coupled.shape[-2] != H:  # stored with another harmonic count
        Hc = coupled.shape[-2]
        nc = torch.arange(1, Hc + 1, dtype=q.dtype)
        basis = torch.stack([torch.sin(q[..., None] * nc), torch.cos(q[..., None] * nc)], -1)
    cross = torch.einsum("bkhc,jkhc->bj", basis, coupled)
    return own + cross


def actual_angles(
    q: Tensor,
    terms: dict[str, Tensor],
    frames: Any,
    model: MassModel | None,
    gravity: float = GRAVITY,
) -> Tensor:
    """``θ' (B, dof)`` for commanded ``q``: transmission error, then compliance under the torque at
    ``θ`` (``frames(θ) -> (R (B, dof, 3, 3), p (B, dof, 3))`` the frames after each movable joint)."""
    theta = q + harmonic_error(q, terms["transmission"], terms["coupled"])
    compliance = terms["compliance"]
    if model is None:
        return theta
    R, p = frames(theta)
    tau = gravity_torque(model, R, p, terms["payload_mass"], terms["payload_moment"], gravity)
    return theta - compliance * tau


# --- the plant file (``--plant PLANT.json``, ``calibrate --out X.json``) --------------------------
TERM_KEYS = {"transmission", "coupled", "compliance", "payload", "gravity"}
SPEC_KEYS = TERM_KEYS | {"urdf", "ee_link", "note", "calibration"}


def _number(value: Any, what: str) -> float:
    from dcmik_cli.errors import DcmikError

    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise DcmikError(f"{what} must be a finite number, got {value!r}")
    return float(value)


def _harmonic(t: Any, what: str, width: int) -> list[float]:
    from dcmik_cli.errors import DcmikError

    if not isinstance(t, list) or len(t) != width:
        raise DcmikError(what)
    n = t[-3]
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= 64:
        raise DcmikError(f"{what}; n is a harmonic number 1..64, got {n!r}")
    return [float(n), _number(t[-2], what), _number(t[-1], what)]


def read_spec(path: Any, where: str) -> dict[str, Any]:
    """The JSON object of a plant file, checked (one line on anything wrong; the terms are checked by
    :func:`terms_from_keys` once the arm's joints are known)."""
    import json
    from pathlib import Path

    from dcmik_cli.errors import DcmikError

    try:
        d = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise DcmikError(f"{where}: file not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DcmikError(f"{where}: not a readable JSON file ({str(exc).splitlines()[0][:120]})") from None
    if not isinstance(d, dict) or not isinstance(d.get("urdf"), str):
        raise DcmikError(f'{where}: expected a JSON object with "urdf" (and "transmission", "compliance")')
    unknown = sorted(set(d) - SPEC_KEYS)
    if unknown:
        raise DcmikError(f"{where}: unknown key {unknown[0]!r}; known: {', '.join(sorted(SPEC_KEYS))}")
    if d.get("ee_link") is not None and not isinstance(d["ee_link"], str):
        raise DcmikError(f"{where}: ee_link must be a link name")
    return d


def terms_from_keys(d: dict[str, Any], joint_names: tuple[str, ...], where: str) -> JointTerms:
    """The :class:`JointTerms` of a plant file's keys for the movable ``joint_names`` (joints by name)."""
    from dcmik_cli.errors import DcmikError

    names = list(joint_names)

    def joint(name: Any, what: str) -> int:
        if name not in names:
            raise DcmikError(f"{where}: {what} names joint {name!r}, not one of {', '.join(names)}")
        return names.index(name)

    transmission: dict[int, list[Any]] = {}
    t = d.get("transmission", {})
    if not isinstance(t, dict):
        raise DcmikError(f"{where}: transmission must map joint names to [[n, amplitude, phase], ...]")
    for name, terms in t.items():
        j = joint(name, "transmission")
        what = f"{where}: transmission of {name} must be a list of [n, amplitude, phase]"
        if not isinstance(terms, list):
            raise DcmikError(what)
        transmission[j] = [_harmonic(x, what, 3) for x in terms]
    coupled: dict[int, list[Any]] = {}
    c = d.get("coupled", {})
    if not isinstance(c, dict):
        raise DcmikError(f"{where}: coupled must map joint names to [[other joint, n, amplitude, phase], ...]")
    for name, terms in c.items():
        j = joint(name, "coupled")
        what = f"{where}: coupled of {name} must be a list of [other joint, n, amplitude, phase]"
        if not isinstance(terms, list):
            raise DcmikError(what)
        coupled[j] = [
            [joint(x[0] if isinstance(x, list) and x else None, f"coupled of {name}"), *_harmonic(x, what, 4)]
            for x in terms
        ]
    compliance = np.zeros(len(names))
    comp = d.get("compliance", 0.0)
    if isinstance(comp, dict):
        for name, value in comp.items():
            compliance[joint(name, "compliance")] = _number(value, f"{where}: compliance of {name}")
    else:
        compliance[:] = _number(comp, f"{where}: compliance")
    payload = d.get("payload", {"mass": 0.0, "centre": [0.0, 0.0, 0.0]})
    if not isinstance(payload, dict) or set(payload) - {"mass", "centre"}:
        raise DcmikError(f'{where}: payload must be {{"mass": kg, "centre": [x, y, z] m}}')
    mass = _number(payload.get("mass", 0.0), f"{where}: payload mass")
    centre = payload.get("centre", [0.0, 0.0, 0.0])
    if not isinstance(centre, list) or len(centre) != 3:
        raise DcmikError(f"{where}: payload centre must be [x, y, z] in metres")
    centre_m = np.array([_number(v, f"{where}: payload centre") for v in centre])
    gravity = _number(d.get("gravity", GRAVITY), f"{where}: gravity")
    return JointTerms.from_parts(tuple(names), transmission, coupled, compliance, (mass, centre_m), gravity)
