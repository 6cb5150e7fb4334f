"""Arm descriptions: analytic universal-joint chains and URDF arms (DESIGN §1).

An :class:`Arm` is a frozen, hashable description that round-trips through the ``ARM`` JSON object
stored in every dataset, checkpoint and solution (DESIGN §2.1), so any artefact can rebuild its arm.
The kinematics themselves live in :mod:`dcmik_cli.kinematics`; this module only parses and describes.
"""

from __future__ import annotations

import io
import logging
import math
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from dcmik_cli.errors import DcmikError

MOVABLE_TYPES = ("revolute", "continuous", "prismatic")
CHAIN_LIMITS = ((-math.pi / 4, math.pi / 4), (-math.pi / 2, math.pi / 2), (-math.pi / 2, math.pi / 2))

Matrix4 = tuple[tuple[float, float, float, float], ...]


def _as_matrix4(T: np.ndarray) -> Matrix4:
    return tuple(tuple(float(v) for v in row) for row in np.asarray(T, dtype=np.float64))  # type: ignore[return-value]


@dataclass(frozen=True)
class JointSpec:
    """One movable joint of a URDF path.

    ``T_prev_joint`` is the constant transform from the previous movable joint's moving frame (or the
    base link) to this joint's frame: the joint origins of any fixed joints in between are folded in.
    """

    name: str
    type: str
    axis: tuple[float, float, float]
    T_prev_joint: Matrix4


@dataclass(frozen=True)
class Arm:
    """A serial chain base → end effector with ``dof`` joint values (DESIGN §1)."""

    kind: str  # "chain" or "urdf"
    dof: int
    joint_names: tuple[str, ...]
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    scale: float
    joints: int | None = None  # chains: number of universal joints
    angle_scale: float = 1.0
    base_link: str | None = None
    ee_link: str | None = None
    urdf: str | None = field(default=None, repr=False)
    # URDF only, derived from `urdf`: the movable joints and the fixed tail to the end-effector frame.
    joint_specs: tuple[JointSpec, ...] = field(default=(), repr=False, compare=False)
    robot: str | None = field(default=None, compare=False)  # the URDF's <robot name>
    T_last_ee: Matrix4 | None = field(default=None, repr=False, compare=False)

    @property
    def step_width(self) -> int:
        """Joint values per recurrent step: 3 for a universal joint, 1 for a URDF joint."""
        return 3 if self.kind == "chain" else 1

    @property
    def steps(self) -> int:
        """Recurrent steps (joints) of the forward model."""
        return self.dof // self.step_width

    @property
    def name(self) -> str:
        """A short human-readable name: ``chain5``, or the URDF robot's name and end-effector link."""
        if self.kind == "chain":
            return f"chain{self.joints}"
        return f"{self.robot or 'urdf'}-{self.ee_link}"

    def limits(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lower, upper)`` as float64 arrays of shape ``(dof,)``."""
        return np.asarray(self.lower, dtype=np.float64), np.asarray(self.upper, dtype=np.float64)

    def middle(self) -> np.ndarray:
        """The middle of the joint limits, shape ``(dof,)``: the default solver start."""
        lo, hi = self.limits()
        return 0.5 * (lo + hi)

    def with_angle_scale(self, angle_scale: float) -> Arm:
        """The same arm with every joint range shrunk to ``angle_scale`` times its width, centred."""
        if not (0.0 < angle_scale <= 1.0) or not math.isfinite(angle_scale):
            raise DcmikError(f"--angle-scale must lie in (0, 1], got {angle_scale}")
        lo, hi = self.limits()
        mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo) * angle_scale
        return replace(
            self,
            lower=tuple(float(v) for v in mid - half),
            upper=tuple(float(v) for v in mid + half),
            angle_scale=self.angle_scale * angle_scale,
        )

    # --- JSON -----------------------------------------------------------------------------------
    def to_json(self) -> dict[str, Any]:
        """The ``ARM`` object of DESIGN §2.1."""
        d: dict[str, Any] = {
            "kind": self.kind,
            "dof": self.dof,
            "joint_names": list(self.joint_names),
            "lower": list(self.lower),
            "upper": list(self.upper),
            "scale": self.scale,
            "angle_scale": self.angle_scale,
        }
        if self.kind == "chain":
            d["joints"] = self.joints
        else:
            d.update(base_link=self.base_link, ee_link=self.ee_link, urdf=self.urdf)
        return d

    @staticmethod
    def from_json(d: dict[str, Any]) -> Arm:
        """Rebuild an arm from its ``ARM`` object; raises :class:`DcmikError` when it is malformed."""
        try:
            kind = d["kind"]
            if kind == "chain":
                arm = chain_arm(int(d["joints"]))
            elif kind == "urdf":
                arm = urdf_arm_from_text(d["urdf"], ee_link=d["ee_link"], base_link=d["base_link"])
            else:
                raise DcmikError(f"unknown arm kind {kind!r}")
            arm = replace(
                arm,
                lower=tuple(float(v) for v in d["lower"]),
                upper=tuple(float(v) for v in d["upper"]),
                angle_scale=float(d.get("angle_scale", 1.0)),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise DcmikError(f"malformed arm description: {exc!r}") from None
        if arm.dof != int(d["dof"]) or len(arm.lower) != arm.dof or len(arm.upper) != arm.dof:
            raise DcmikError("malformed arm description: dof does not match its joints and limits")
        return arm


# --- analytic chains ---------------------------------------------------------------------------
def chain_arm(joints: int, angle_scale: float = 1.0) -> Arm:
    """The universal-joint chain of DESIGN §1.1 with ``joints`` joints and ``3 * joints`` values."""
    if isinstance(joints, bool) or int(joints) != joints or joints < 1:
        raise DcmikError(f"--chain must be at least 1, got {joints}")
    joints = int(joints)
    lower = [lim[0] for _ in range(joints) for lim in CHAIN_LIMITS]
    upper = [lim[1] for _ in range(joints) for lim in CHAIN_LIMITS]
    names = tuple(f"j{j}_{axis}" for j in range(joints) for axis in ("a", "b", "c"))
    arm = Arm(
        kind="chain",
        dof=3 * joints,
        joint_names=names,
        lower=tuple(lower),
        upper=tuple(upper),
        scale=1.0,
        joints=joints,
    )
    return arm if angle_scale == 1.0 else arm.with_angle_scale(angle_scale)


# --- URDF arms ---------------------------------------------------------------------------------
def pybullet_data_path() -> Path:
    import pybullet_data

    return Path(pybullet_data.getDataPath())


def resolve_urdf_path(path: str | os.PathLike[str]) -> Path:
    """A URDF path as given, or relative to PyBullet's data folder (``franka_panda/panda.urdf``)."""
    p = Path(path)
    if p.is_file():
        return p
    shipped = pybullet_data_path() / p
    if not p.is_absolute() and shipped.is_file():
        return shipped
    raise DcmikError(f"URDF file not found: {path}")


def urdf_arm(path: str | os.PathLike[str], ee_link: str | None = None, base_link: str | None = None) -> Arm:
    """Parse a URDF file (or a PyBullet data path) into an :class:`Arm`."""
    resolved = resolve_urdf_path(path)
    try:
        text = resolved.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DcmikError(f"cannot read URDF {path}: {exc}") from None
    return urdf_arm_from_text(text, ee_link=ee_link, base_link=base_link, source=str(path))


def _parse_urdf(text: str, source: str) -> Any:
    import xml.etree.ElementTree as ET

    import yourdfpy

    data = text.encode("utf-8")
    # Parse strictly first: on malformed XML yourdfpy logs two lines to stderr and retries with a
    # recovering parser that turns garbage or a truncated file into a half robot.
    try:
        ET.fromstring(data)
    except ET.ParseError as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise DcmikError(f"cannot parse URDF {source}: {msg}") from None
    logger = logging.getLogger("yourdfpy")  # parent of yourdfpy.urdf, which logs the warnings
    saved_level = logger.level
    logger.setLevel(logging.CRITICAL + 1)  # keep them off stderr: an error stays one line (DESIGN §3)
    try:
        robot = yourdfpy.URDF.load(
            io.BytesIO(data),
            build_scene_graph=False,
            build_collision_scene_graph=False,
            load_meshes=False,
            load_collision_meshes=False,
        )
    except Exception as exc:  # yourdfpy raises lxml, ValueError, AttributeError... on bad files
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise DcmikError(f"cannot parse URDF {source}: {msg}") from None
    finally:
        logger.setLevel(saved_level)
    if robot is None or not robot.robot.links:
        raise DcmikError(f"cannot parse URDF {source}: no links")
    return robot.robot


def urdf_arm_from_text(
    text: str, ee_link: str | None = None, base_link: str | None = None, source: str = "<text>"
) -> Arm:
    """Parse URDF text into an :class:`Arm` (DESIGN §1.2): the path base → end effector."""
    from dcmik_cli.urdf_checks import check_urdf_text  # hook (issue 13): refuse what PyBullet/trimesh choke on

    check_urdf_text(text, source)
    robot = _parse_urdf(text, source)
    links = [link.name for link in robot.links]
    known = set(links)
    for j in robot.joints:
        for role, name in (("parent", j.parent), ("child", j.child)):
            if name not in known:
                raise DcmikError(
                    f"cannot parse URDF {source}: joint {j.name!r} names an unknown {role} link {name!r}"
                )
    joint_by_child = {j.child: j for j in robot.joints}
    if len(joint_by_child) != len(robot.joints):
        twice = sorted({j.child for j in robot.joints if sum(k.child == j.child for k in robot.joints) > 1})
        raise DcmikError(f"cannot parse URDF {source}: link {twice[0]!r} is the child of several joints")
    children: dict[str, list[str]] = {}
    for j in robot.joints:
        children.setdefault(j.parent, []).append(j.child)
    roots = [name for name in links if name not in joint_by_child]
    if len(roots) != 1:
        raise DcmikError(f"cannot parse URDF {source}: expected one root link, found {len(roots)}")
    root = roots[0]
    base = base_link or root
    if base not in links:
        raise DcmikError(f"unknown base link {base!r} in {source}; links: {', '.join(links)}")

    def depth_from(link: str) -> dict[str, int]:
        depths, stack = {link: 0}, [link]
        while stack:
            cur = stack.pop()
            for child in children.get(cur, []):
                depths[child] = depths[cur] + 1
                stack.append(child)
        return depths

    below_base = depth_from(base)
    if ee_link is None:
        deepest = max(below_base.values())
        ee = next(name for name in links if below_base.get(name) == deepest)  # first in file order
    else:
        ee = ee_link
    if ee not in links:
        raise DcmikError(f"unknown --ee-link {ee!r} in {source}; links: {', '.join(links)}")
    if ee not in below_base:
        raise DcmikError(f"--ee-link {ee!r} is not below the base link {base!r} in {source}")

    path = []  # joints from base to ee
    cur = ee
    while cur != base:
        joint = joint_by_child[cur]
        path.append(joint)
        cur = joint.parent
    path.reverse()

    specs: list[JointSpec] = []
    lower: list[float] = []
    upper: list[float] = []
    pending = np.eye(4)
    scale = 0.0
    for joint in path:
        origin = np.eye(4) if joint.origin is None else np.asarray(joint.origin, dtype=np.float64)
        scale += float(np.linalg.norm(origin[:3, 3]))
        pending = pending @ origin
        if joint.type == "fixed":
            continue
        if joint.type not in MOVABLE_TYPES:
            raise DcmikError(f"joint {joint.name!r} in {source} has unsupported type {joint.type!r}")
        axis = np.array([1.0, 0.0, 0.0]) if joint.axis is None else np.asarray(joint.axis, dtype=np.float64)
        norm = float(np.linalg.norm(axis))
        if norm == 0.0 or not math.isfinite(norm):
            raise DcmikError(f"joint {joint.name!r} in {source} has a zero axis")
        if joint.type != "prismatic":
            # Rotation axes are normalised (as PyBullet and yourdfpy do); a prismatic joint moves by
            # q times the axis as written, which is what PyBullet and yourdfpy do with a non-unit axis.
            axis = axis / norm
        limit = joint.limit
        if joint.type == "continuous":
            lo, hi = -math.pi, math.pi
        elif limit is None:  # required by the URDF spec; PyBullet refuses to load such a file
            raise DcmikError(
                f"{joint.type} joint {joint.name!r} in {source} has no <limit> element"
                + ("; use type continuous for an unlimited joint" if joint.type == "revolute" else "")
            )
        elif limit.lower is None or limit.upper is None:
            if joint.type == "prismatic":
                raise DcmikError(f"prismatic joint {joint.name!r} in {source} has no limits")
            lo, hi = -math.pi, math.pi
        else:
            lo, hi = float(limit.lower), float(limit.upper)
        if not (lo <= hi):
            raise DcmikError(f"joint {joint.name!r} in {source} has lower limit above upper")
        specs.append(JointSpec(joint.name, joint.type, (axis[0], axis[1], axis[2]), _as_matrix4(pending)))
        lower.append(lo)
        upper.append(hi)
        pending = np.eye(4)
    if not specs:
        raise DcmikError(f"no movable joint on the path {base} -> {ee} in {source}")
    if scale <= 0.0:
        raise DcmikError(f"the path {base} -> {ee} in {source} has zero length")
    return Arm(
        kind="urdf",
        dof=len(specs),
        joint_names=tuple(s.name for s in specs),
        lower=tuple(lower),
        upper=tuple(upper),
        scale=scale,
        base_link=base,
        ee_link=ee,
        urdf=text,
        joint_specs=tuple(specs),
        T_last_ee=_as_matrix4(pending),
        robot=getattr(robot, "name", None) or None,
    )
