"""Checks of a URDF's text for what PyBullet cannot survive and what would give silently wrong data.

:func:`check_urdf_text` is called before any parser or simulator sees the text (by
:class:`dcmik_cli.geometry.arms.pybullet.PyBulletArm` and by the arm parser) and raises :class:`DcmikError`,
naming the element, for:

- two joints, or two links, of the same name (PyBullet segfaults on duplicate joint names);
- a ``<mimic>`` joint among ``joints`` (the arm's movable joints base → end effector, when given):
  dcmik samples every joint of the path independently, so a mimic joint would be treated as free, a
  silently wrong dataset (mimic joints off the path, such as a gripper's fingers, do not matter);
- ``origin xyz/rpy``, ``axis xyz``, ``limit lower/upper``, ``mass value`` and ``inertia`` values that
  are not finite numbers, or vectors of the wrong length (NaN/inf origins give datasets full of NaN);
- a zero ``axis`` of a movable joint; limits with ``lower > upper`` or ``|limit| > MAX_LIMIT`` (infinite or ±1e300
  limits make uniform sampling produce NaN or meaningless values);
- more than ``MAX_JOINTS`` joints.

:func:`check_pybullet_limits` adds, for text handed to PyBullet (gen-data's poses, ``--plant
PATH.urdf``), what PyBullet 3.2.7 was measured to survive (each size bisected in its own
process, a serial chain of inertial links): at most ``PYBULLET_MAX_JOINTS`` = 122 joints of any type
(its poses agree with dcmik's and yourdfpy's to 1e-7 up to 122 joints, are silently wrong by 0.46 arm
lengths at 123 — likely its 128 degrees of freedom less the base's 6 —, 128 fail with "getLinkState
failed", 10,000 segfault) and names of joints and links of at most
``PYBULLET_MAX_NAME`` = 1,024 bytes (a 2,047-byte joint name or a 4,096-byte link name segfaults;
attributes and text elsewhere of 100 MB load).

Malformed XML is refused too (strict parse, no entity expansion beyond what expat allows).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Iterable

from dcmik_cli.errors import DcmikError
from dcmik_cli.limits import MAX_JOINTS, MAX_LIMIT

# element tag -> {attribute: number of values}
_VECTORS = {
    "origin": {"xyz": 3, "rpy": 3},
    "axis": {"xyz": 3},
    "mass": {"value": 1},
    "inertia": {a: 1 for a in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")},
    "limit": {"lower": 1, "upper": 1},
}


def _numbers(text: str, count: int, where: str) -> list[float]:
    parts = text.split()
    if len(parts) != count:
        raise DcmikError(f"{where} has {len(parts)} value(s), expected {count}")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise DcmikError(f"{where} is not a number: {text.strip()[:40]!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise DcmikError(f"{where} is not finite: {text.strip()[:40]!r}")
    return values


def _owner(elem: ET.Element, parents: dict[ET.Element, ET.Element]) -> str:
    """``joint 'x'`` / ``link 'y'`` for the element's nearest named joint or link."""
    cur: ET.Element | None = elem
    while cur is not None:
        if cur.tag in ("joint", "link") and cur.get("name") is not None:
            return f"{cur.tag} {cur.get('name')!r}"
        cur = parents.get(cur)
    return "the robot"


def check_urdf_text(text: str, source: str = "<text>", joints: Iterable[str] | None = None) -> None:
    """Refuse URDF text that PyBullet cannot load safely or that dcmik would sample wrongly;
    ``joints``: the names of the arm's path joints, checked for ``<mimic>`` (not checked if ``None``)."""
    try:
        root = ET.fromstring(text.encode("utf-8"))
    except ET.ParseError as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise DcmikError(f"cannot parse URDF {source}: {msg}") from None
    parents = {child: parent for parent in root.iter() for child in parent}
    joint_elems = [e for e in root.iter("joint") if parents.get(e) is root]
    links = [e for e in root.iter("link") if parents.get(e) is root]
    if len(joint_elems) > MAX_JOINTS:
        raise DcmikError(f"URDF {source} has {len(joint_elems):,} joints, more than the {MAX_JOINTS:,} dcmik accepts")
    for kind, elems in (("joint", joint_elems), ("link", links)):
        seen: set[str] = set()
        for e in elems:
            name = e.get("name")
            if name is None:
                raise DcmikError(f"URDF {source}: a {kind} has no name")
            if name in seen:
                raise DcmikError(f"URDF {source} has two {kind}s named {name!r}; {kind} names must be unique")
            seen.add(name)
    on_path = set(joints) if joints is not None else set()
    for joint in joint_elems:
        if joint.get("name") in on_path and joint.find("mimic") is not None:
            raise DcmikError(
                f"URDF {source}: joint {joint.get('name')!r} is a mimic joint, which dcmik does not support "
                "(it would be sampled as a free joint)"
            )
    for tag, attributes in _VECTORS.items():
        for elem in root.iter(tag):
            for attr, count in attributes.items():
                raw = elem.get(attr)
                if raw is None:
                    continue
                where = f"URDF {source}: {_owner(elem, parents)} <{tag} {attr}>"
                values = _numbers(raw, count, where)
                owner = parents.get(elem)
                movable = owner is not None and owner.get("type") in ("revolute", "continuous", "prismatic")
                if tag == "axis" and movable and not any(values):  # fixed joints often carry "0 0 0"
                    raise DcmikError(f"URDF {source}: {_owner(elem, parents)} has a zero axis")
                if tag == "limit" and abs(values[0]) > MAX_LIMIT:
                    raise DcmikError(f"{where} is {values[0]:g}, beyond ±{MAX_LIMIT:g}")
            if tag == "limit" and elem.get("lower") is not None and elem.get("upper") is not None:
                lo, hi = float(elem.get("lower", "0")), float(elem.get("upper", "0"))
                if lo > hi:
                    raise DcmikError(
                        f"URDF {source}: {_owner(elem, parents)} has lower limit above upper ({lo:g} > {hi:g})"
                    )


PYBULLET_MAX_JOINTS = 122  # 123 give silently wrong poses, 128 fail, 10,000 segfault (see above)
PYBULLET_MAX_NAME = 1024  # bytes of a joint or link name: 2,047 (joint) or 4,096 (link) segfault


def _short(text: str, limit: int = 60) -> str:
    return text if len(text) <= limit else text[: limit - 3] + "..."


def check_pybullet_limits(text: str, source: str = "<text>") -> None:
    """Refuse URDF text beyond what PyBullet survives (see the module docstring), before it sees it."""
    source = _short(source)
    try:
        root = ET.fromstring(text.encode("utf-8"))
    except ET.ParseError as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise DcmikError(f"cannot parse URDF {source}: {msg}") from None
    joints = [e for e in root if e.tag == "joint"]
    if len(joints) > PYBULLET_MAX_JOINTS:
        raise DcmikError(
            f"URDF {source} has {len(joints):,} joints; PyBullet, which computes its poses, handles at most "
            f"{PYBULLET_MAX_JOINTS} (beyond, it fails or crashes)"
        )
    for elem in root.iter():
        for attr in ("name", "link"):
            value = elem.get(attr)
            if value is not None and len(value.encode("utf-8")) > PYBULLET_MAX_NAME:
                raise DcmikError(
                    f"URDF {source}: a <{elem.tag} {attr}> of {len(value.encode('utf-8')):,} bytes "
                    f"({_short(value, 20)!r}); PyBullet crashes on names over {PYBULLET_MAX_NAME:,} bytes"
                )
