"""A small URDF reader on the standard library (docs/design.md §1.2): what a URDF arm needs.

:func:`read_urdf` turns URDF text into a :class:`UrdfRobot`: the robot's name, its link names and its
joints (name, type, parent and child link, origin, axis, limit, whether it mimics another), with the
URDF defaults (an origin without ``xyz``/``rpy``, or none at all, is the identity; an axis without
``xyz``, or none, is ``(1, 0, 0)``; a limit's missing bounds are ``None``). It replaces yourdfpy, which
drags trimesh, scipy and networkx into every start-up, and reads what yourdfpy reads the
way yourdfpy reads it: ``<link>``, ``<joint>`` and ``<material>`` children of the root, in file order,
the origin as ``compose_matrix(translate=xyz, angles=rpy)`` (static x-y-z Euler angles, the same
products to the last bit). It refuses what yourdfpy's parser refuses, with the same words (a missing
``name`` of the robot, a joint without ``<parent>``, a ``<geometry>`` without a shape, a number that is
not one in a ``<limit>``, ``<mimic>``, ``<calibration>``, ``<safety_controller>``, ``<box>``,
``<cylinder>``, ``<sphere>``, ``<mesh scale>`` or ``<color>``); ``tests/test_urdf_reader.py`` holds the
two readers equal on every URDF the tests use and on hostile text. yourdfpy stays the tests'
independent reference.

Only the strict parse is used: yourdfpy's retry with a recovering parser never ran (the text is parsed
strictly before it; :func:`dcmik_cli.geometry.urdf_checks.check_urdf_text` refuses malformed XML first). One
difference is deliberate: a processing instruction (``<?x?>``) before a ``<geometry>``'s shape is skipped
as comments are, where yourdfpy took it for the shape ("Unknown tag: <cyfunction ...>").
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np

from dcmik_cli.errors import DcmikError


@dataclass(frozen=True, eq=False)
class UrdfLimit:
    """A joint's ``<limit>``: ``None`` where the attribute is missing."""

    lower: float | None
    upper: float | None
    effort: float | None
    velocity: float | None


@dataclass(frozen=True, eq=False)
class UrdfJoint:
    """One ``<joint>``: ``origin`` is ``(4, 4)`` (the identity without one), ``axis`` ``(3,)`` as written."""

    name: str
    type: str | None
    parent: str | None
    child: str | None
    origin: np.ndarray
    axis: np.ndarray
    limit: UrdfLimit | None
    mimic: bool


@dataclass(frozen=True, eq=False)
class UrdfRobot:
    name: str
    links: tuple[str, ...]
    joints: tuple[UrdfJoint, ...]


def _float(value: str | float | None) -> float | None:
    return None if value is None else float(value)


def _numbers(text: str) -> list[float]:
    return [float(v) for v in text.split()]


def origin_matrix(elem: ET.Element | None) -> np.ndarray:
    """The ``(4, 4)`` transform of an ``<origin>``: translate by ``xyz``, then rotate by ``rpy`` about the
    fixed x, y, z axes (``Rz(yaw) · Ry(pitch) · Rx(roll)``), the products of trimesh's ``compose_matrix``."""
    if elem is None:
        return np.eye(4)
    xyz = np.array(_numbers(elem.get("xyz", "0 0 0")))
    rpy = np.array(_numbers(elem.get("rpy", "0 0 0")))
    T = np.identity(4)
    T[:3, 3] = xyz[:3]
    roll, pitch, yaw = rpy[0], rpy[1], rpy[2]
    si, sj, sk = np.sin(roll), np.sin(pitch), np.sin(yaw)
    ci, cj, ck = np.cos(roll), np.cos(pitch), np.cos(yaw)
    cc, cs, sc, ss = ci * ck, ci * sk, si * ck, si * sk
    R = np.eye(4)
    R[0, 0], R[0, 1], R[0, 2] = cj * ck, sj * sc - cs, sj * cc + ss
    R[1, 0], R[1, 1], R[1, 2] = cj * sk, sj * ss + cc, sj * cs - sc
    R[2, 0], R[2, 1], R[2, 2] = -sj, cj * si, cj * ci
    M = np.dot(np.dot(np.identity(4), T), R)
    M /= M[3, 3]
    return M


def _check_geometry(elem: ET.Element | None) -> None:
    if elem is None:
        raise TypeError("'NoneType' object is not subscriptable")
    if len(elem) == 0:
        raise IndexError("list index out of range")
    shape = elem[0]
    if shape.tag == "box":
        np.array(shape.attrib["size"].replace(",", " ").split(), dtype=np.float64)
    elif shape.tag == "cylinder":
        float(shape.attrib["radius"]), float(shape.attrib["length"])
    elif shape.tag == "sphere":
        float(shape.attrib["radius"])
    elif shape.tag == "mesh":
        scale = shape.get("scale")
        if scale is not None:
            _numbers(scale.replace(",", " "))
    else:
        raise ValueError(f"Unknown tag: {shape.tag}")


def _check_material(elem: ET.Element | None) -> None:
    color = None if elem is None else elem.find("color")
    if color is not None:
        _numbers(color.get("rgba", "1 1 1 1"))


def _check_link(link: ET.Element) -> str:
    """The link's name, after reading its contents as yourdfpy does (only to refuse what it refuses)."""
    name = link.attrib["name"]
    inertial = link.find("inertial")
    if inertial is not None:
        origin_matrix(inertial.find("origin"))
        inertia = inertial.find("inertia")
        if inertia is not None:
            np.array([inertia.get(a, "0") for a in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")], dtype=np.float64)
        mass = inertial.find("mass")
        if mass is not None:
            _float(mass.get("value", "0"))
    for visual in link.findall("visual"):
        _check_geometry(visual.find("geometry"))
        origin_matrix(visual.find("origin"))
        _check_material(visual.find("material"))
    for collision in link.findall("collision"):
        _check_geometry(collision.find("geometry"))
        origin_matrix(collision.find("origin"))
    return name


def _link_of(elem: ET.Element | None) -> str | None:
    if elem is None:  # yourdfpy's words for it
        raise AttributeError("'NoneType' object has no attribute 'get'")
    return elem.get("link")


def _read_joint(joint: ET.Element) -> UrdfJoint:
    name = joint.attrib["name"]
    kind = joint.get("type")
    parent, child = (_link_of(joint.find(role)) for role in ("parent", "child"))
    origin = origin_matrix(joint.find("origin"))
    axis_elem = joint.find("axis")
    axis = np.array([1.0, 0, 0]) if axis_elem is None else np.array(_numbers(axis_elem.get("xyz", "1 0 0")))
    limit_elem = joint.find("limit")
    limit = None
    if limit_elem is not None:
        effort, velocity = _float(limit_elem.get("effort")), _float(limit_elem.get("velocity"))
        limit = UrdfLimit(_float(limit_elem.get("lower")), _float(limit_elem.get("upper")), effort, velocity)
    mimic = joint.find("mimic")
    if mimic is not None:
        _float(mimic.get("multiplier", "1")), _float(mimic.get("offset", "0"))
    for tag, attributes in (
        ("calibration", ("rising", "falling")),
        ("safety_controller", ("soft_lower_limit", "soft_upper_limit", "k_position", "k_velocity")),
    ):
        elem = joint.find(tag)
        if elem is not None:
            for attribute in attributes:
                _float(elem.get(attribute))
    return UrdfJoint(name, kind, parent, child, origin, axis, limit, mimic is not None)


def read_urdf(text: str, source: str = "<text>") -> UrdfRobot:
    """The robot of URDF ``text``; any problem is a :class:`DcmikError` ``cannot parse URDF SOURCE: why``."""
    try:
        root = ET.fromstring(text.encode("utf-8"))
        name = root.attrib["name"]
        links = tuple(_check_link(link) for link in root.findall("link"))
        joints = tuple(_read_joint(joint) for joint in root.findall("joint"))
        for material in root.findall("material"):
            _check_material(material)
    except Exception as exc:  # ParseError, KeyError, ValueError, AttributeError...: one line, as yourdfpy's were
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise DcmikError(f"cannot parse URDF {source}: {msg}") from None
    if not links:
        raise DcmikError(f"cannot parse URDF {source}: no links")
    return UrdfRobot(name, links, joints)
