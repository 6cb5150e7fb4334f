"""URDF arms (docs/design.md §1.2): the path base link → end-effector link of any URDF.

Revolute, continuous and prismatic joints move (fixed joints and side branches are fine); the arm's
unit is the metre and ``scale``, its arm length, is the sum of the joint origins' norms on the path.
The URDF text travels inside the ``ARM`` object, so an artefact rebuilds the arm without the file.
Datasets take their poses from PyBullet (an independent implementation); dcmik's own batched
kinematics here agree with PyBullet and yourdfpy to better than 1e-6 (tests/test_urdf.py).
"""

from __future__ import annotations

import functools
import hashlib
import math
import os
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dcmik_cli.errors import DcmikError, ref
from dcmik_cli.geometry.arms.base import Arm, geometric_jacobian, register_arm_kind
from dcmik_cli.geometry.arms.urdf_reader import read_urdf
from dcmik_cli.geometry.urdf_checks import check_urdf_text
from dcmik_cli.geometry.walk import FoldedChain, folded_chain, walk_chain
from dcmik_cli.kernels import fastkin
from dcmik_cli.lazytorch import torch
from dcmik_cli.limits import MAX_JOINTS, MAX_URDF_CHARS, check_size

if TYPE_CHECKING:
    from torch import Tensor

MOVABLE_TYPES = ("revolute", "continuous", "prismatic")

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


@register_arm_kind
@dataclass(frozen=True, kw_only=True)
class UrdfArm(Arm):
    """The path base → end effector of a URDF; one joint value per movable joint."""

    kind = "urdf"

    base_link: str | None = None
    ee_link: str | None = None
    urdf: str | None = field(default=None, repr=False)
    # derived from `urdf`: the movable joints and the fixed tail to the end-effector frame
    joint_specs: tuple[JointSpec, ...] = field(default=(), repr=False, compare=False)
    robot: str | None = field(default=None, compare=False)  # the URDF's <robot name>
    T_last_ee: Matrix4 | None = field(default=None, repr=False, compare=False)
    # a tool frame folded into T_last_ee (dcmik_cli.solving.tool.with_tool); compared, so that an arm with a
    # tool is never mistaken for the bare one (the cached walk constants are keyed by the arm)
    tool: Any = field(default=None, repr=False)

    @property
    def name(self) -> str:
        return f"{self.robot or 'urdf'}-{self.ee_link}" + ("+tool" if self.tool is not None else "")

    @property
    def joint_units(self) -> tuple[str, ...]:
        return tuple("m" if s.type == "prismatic" else "rad" for s in self.joint_specs)

    def _constants(self, dtype: torch.dtype, device: torch.device) -> tuple[Tensor, Tensor, Tensor]:
        T_prev = torch.tensor([s.T_prev_joint for s in self.joint_specs], dtype=dtype, device=device)
        axes = torch.tensor([s.axis for s in self.joint_specs], dtype=dtype, device=device)
        T_tail = torch.tensor(self.T_last_ee, dtype=dtype, device=device)
        return T_prev, axes, T_tail

    def frames(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """``(R (..., dof + 1, 3, 3), p (..., dof + 1, 3))`` in metres: after every movable joint,
        then the end-effector link frame."""
        rotations, positions = self._walk(q, keep=True)
        return torch.stack(rotations, dim=-3), torch.stack(positions, dim=-2)

    def end_effector(self, q: Tensor) -> tuple[Tensor, Tensor]:
        # the last frame only: no stack of all the others (the solvers measure every candidate)
        self.check_q(q)
        rotations, positions = self._walk(q, keep=False)
        return rotations[-1], positions[-1] / self.scale

    def _walk(self, q: Tensor, keep: bool) -> tuple[list[Tensor], list[Tensor]]:
        """The frames after every movable joint and the end effector's (only the last with ``keep``
        false): :func:`dcmik_cli.geometry.walk.walk_chain` on the constants folded once per arm, dtype
        and device (a revolute joint's origin rotation folded into Rodrigues' formula)."""
        # a tracer's tensor (torch.export's fake ones) must not fill the cache that real calls read
        constants = _walk_constants if type(q) is torch.Tensor else _walk_constants.__wrapped__
        return walk_chain(constants(self, q.dtype, q.device), q, keep)

    def serial_chain(self) -> np.ndarray:
        return fastkin.chain_from_transforms(
            np.array([s.T_prev_joint for s in self.joint_specs]),
            np.array([s.axis for s in self.joint_specs]),
            np.array([s.type == "prismatic" for s in self.joint_specs]),
            np.array(self.T_last_ee),
            self.scale,
        )

    def jacobian(self, q: Tensor) -> tuple[Tensor, Tensor]:
        q = q.to(torch.float64)
        fast = fastkin.fk_jac(self, q)  # compiled where it can (fastkin.py), the same to rounding
        if fast is not None:
            return fast
        Rf, pf = self.frames(q)  # (B, dof + 1, ...): after every movable joint, then the ee
        axes = torch.tensor([s.axis for s in self.joint_specs], dtype=q.dtype, device=q.device)
        omega = (Rf[:, :-1] @ axes[None, :, :, None])[..., 0]  # (B, dof, 3) world axes
        prismatic = torch.tensor([s.type == "prismatic" for s in self.joint_specs], device=q.device)
        return geometric_jacobian(omega, pf[:, :-1], prismatic, Rf[:, -1], pf[:, -1], self.scale)

    def dataset_poses(self) -> tuple[Callable[[np.ndarray], np.ndarray], Callable[[], None], str]:
        from dcmik_cli.geometry.arms.pybullet import PyBulletArm

        sim = PyBulletArm(self)
        return sim.poses, sim.close, "pybullet"

    @property
    def joint_types(self) -> tuple[str, ...]:
        return tuple(spec.type for spec in self.joint_specs)

    def describe(self) -> list[tuple[str, Any]]:
        rows: list[tuple[str, Any]] = [("robot", self.robot or "?"), ("dof", self.dof)]
        rows += [("arm length", f"{self.scale!r} m"), ("base link", self.base_link or "?")]
        rows.append(("end-effector link", self.ee_link or "?"))
        if self.urdf is not None:
            rows.append((f"end links ({ref('ee_link')})", ", ".join(leaf_links(self.urdf, self.base_link))))
        return rows

    def json_fields(self) -> dict[str, Any]:
        d = {"base_link": self.base_link, "ee_link": self.ee_link, "urdf": self.urdf}
        return d if self.urdf is None else {**d, "urdf_sha256": urdf_digest(self.urdf)}

    @classmethod
    def from_json_fields(cls, d: dict[str, Any]) -> Arm:
        return urdf_arm_from_text(d["urdf"], ee_link=d["ee_link"], base_link=d["base_link"])

    @classmethod
    def check_json_fields(cls, d: dict[str, Any], dof: int, what: str) -> None:
        check_size(f"{what}: arm field 'dof'", dof, MAX_JOINTS)
        text = d.get("urdf")
        if not isinstance(text, str):
            raise DcmikError(f"{what}: the arm description holds no URDF text")
        check_size(f"{what}: length of the stored URDF", len(text), MAX_URDF_CHARS)
        check_urdf_digest(d, what, "the stored URDF")


def urdf_digest(text: str) -> str:
    """The sha256 of a URDF's text, stored beside it in every artefact (``urdf_sha256``)."""
    return hashlib.sha256(text.encode("utf-8", "surrogatepass")).hexdigest()


def check_urdf_digest(d: Mapping[str, Any], what: str, name: str) -> None:
    """Refuse a stored URDF (``d["urdf"]``) that is not the text its ``urdf_sha256`` was made of: edited
    by hand after the file was written, its model no longer its arm's. A file written before the digest
    was stored has none, and is not checked."""
    digest = d.get("urdf_sha256")
    if digest is None:
        return
    if not isinstance(digest, str) or digest != urdf_digest(d["urdf"]):
        raise DcmikError(
            f"{what}: {name} is not the text it was written with (its sha256 differs from urdf_sha256: "
            "edited after the file was written?); write the file again from the URDF"
        )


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


def leaf_links(urdf_text: str, base: str | None = None) -> list[str]:
    """The candidate end effectors below ``base`` (default the root link), in file order: leaf links
    that a movable joint moves (:func:`end_links`; a side frame on fixed joints only, such as a UR5's
    ``base``, is none)."""
    root = ET.fromstring(urdf_text.encode("utf-8"))
    links = [str(link.get("name")) for link in root.iter("link")]
    joints = []
    for j in root.iter("joint"):
        parent, child = j.find("parent"), j.find("child")
        if parent is not None and child is not None:
            joints.append((str(j.get("type")), str(parent.get("link")), str(child.get("link"))))
    if base is None:
        children = {child for _, _, child in joints}
        base = next((name for name in links if name not in children), links[0] if links else "")
    return end_links(links, joints, base)


def urdf_arm(path: str | os.PathLike[str], ee_link: str | None = None, base_link: str | None = None) -> UrdfArm:
    """Parse a URDF file (or a PyBullet data path) into a :class:`UrdfArm` (``dcmik_cli.geometry.arms.urdf_arm``
    also reads a calibrated arm's ``.json``)."""
    resolved = resolve_urdf_path(path)
    try:
        text = resolved.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DcmikError(f"cannot read URDF {path}: {exc}") from None
    return urdf_arm_from_text(text, ee_link=ee_link, base_link=base_link, source=str(path))


def end_links(links: Iterable[str], joints: Iterable[tuple[str, str, str]], base: str) -> list[str]:
    """The candidate end effectors below ``base``, in file order: leaf links (no joint's parent) with
    at least one movable joint on their path from ``base``.

    ``joints`` are ``(type, parent, child)``. A leaf that only fixed joints join to the base never
    moves, so it cannot be an end effector: a UR5's ``base`` (ROS-Industrial's side frame of
    ``base_link``) is no candidate, and a URDF whose only other leaf is the hand needs no ``--ee-link``.
    """
    joints = list(joints)
    children: dict[str, list[tuple[str, str]]] = {}
    for kind, parent, child in joints:
        children.setdefault(parent, []).append((kind, child))
    moved = {base: False}
    stack = [base]
    while stack:
        cur = stack.pop()
        for kind, child in children.get(cur, []):
            if child not in moved:
                moved[child] = moved[cur] or kind != "fixed"
                stack.append(child)
    return [name for name in links if moved.get(name) and name not in children]


def _tree(robot: Any, source: str) -> tuple[list[str], dict[str, Any], dict[str, list[str]], str]:
    """``(links, joint_by_child, children, root)`` of a parsed URDF, refusing what is not a tree."""
    links = list(robot.links)
    known = set(links)
    for j in robot.joints:
        for role, name in (("parent", j.parent), ("child", j.child)):
            if name not in known:
                raise DcmikError(f"cannot parse URDF {source}: joint {j.name!r} names an unknown {role} link {name!r}")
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
    return links, joint_by_child, children, roots[0]


def _below(children: dict[str, list[str]], link: str) -> set[str]:
    """``link`` and every link below it."""
    found, stack = {link}, [link]
    while stack:
        for child in children.get(stack.pop(), []):
            found.add(child)
            stack.append(child)
    return found


def _end_link(
    robot: Any, links: list[str], children: dict[str, list[str]], base: str, ee_link: str | None, source: str
) -> str:
    """The end effector: ``ee_link``, or the only leaf below the base; checked to lie below it."""
    if ee_link is None:
        # the only leaf below the base; several leaves (a hand with two fingers) are a choice the user
        # makes: guessing one would solve for the wrong link without a word
        leaves = end_links(links, [(j.type, j.parent, j.child) for j in robot.joints], base)
        if not leaves:
            raise DcmikError(
                f"no movable joint below the base link {base!r} in {source}: no link could be an end effector"
            )
        if len(leaves) > 1:
            raise DcmikError(
                f"{source} has several end links below {base!r}; choose one with {ref('ee_link')}: {', '.join(leaves)}"
            )
        ee = leaves[0]
    else:
        ee = ee_link
    if ee not in links:
        raise DcmikError(f"unknown {ref('ee_link')} {ee!r} in {source}; links: {', '.join(links)}")
    if ee not in _below(children, base):
        raise DcmikError(f"{ref('ee_link')} {ee!r} is not below the base link {base!r} in {source}")
    return ee


def _joint_axis_and_limits(joint: Any, source: str) -> tuple[np.ndarray, float, float]:
    """A movable joint's axis (unit for rotations) and its limits, refusing what PyBullet would not load."""
    if joint.type not in MOVABLE_TYPES:
        raise DcmikError(f"joint {joint.name!r} in {source} has unsupported type {joint.type!r}")
    axis = joint.axis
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
    return axis, lo, hi


def urdf_arm_from_text(
    text: str, ee_link: str | None = None, base_link: str | None = None, source: str = "<text>"
) -> UrdfArm:
    """Parse URDF text into a :class:`UrdfArm` (docs/design.md §1.2): the path base → end effector."""
    check_urdf_text(text, source)  # refuse what PyBullet or trimesh would crash or warn on
    robot = read_urdf(text, source)  # the standard library's parser, not yourdfpy's mesh stack
    links, joint_by_child, children, root = _tree(robot, source)
    base = base_link or root
    if base not in links:
        raise DcmikError(f"unknown base link {base!r} in {source}; links: {', '.join(links)}")
    ee = _end_link(robot, links, children, base, ee_link, source)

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
    for joint in path:  # fixed joints fold into the next movable joint's origin
        origin = joint.origin
        scale += float(np.linalg.norm(origin[:3, 3]))
        pending = pending @ origin
        if joint.type == "fixed":
            continue
        axis, lo, hi = _joint_axis_and_limits(joint, source)
        specs.append(JointSpec(joint.name, joint.type, (axis[0], axis[1], axis[2]), _as_matrix4(pending)))
        lower.append(lo)
        upper.append(hi)
        pending = np.eye(4)
    if not specs:
        raise DcmikError(f"no movable joint on the path {base} -> {ee} in {source}")
    if scale <= 0.0:
        raise DcmikError(f"the path {base} -> {ee} in {source} has zero length")
    return UrdfArm(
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
        robot=robot.name or None,
    )


@functools.lru_cache(maxsize=64)
def _walk_constants(arm: Any, dtype: torch.dtype, device: torch.device) -> FoldedChain:
    """The :class:`~dcmik_cli.geometry.walk.FoldedChain` of :meth:`UrdfArm._walk`, made once per arm,
    dtype and device (arms are frozen and hashable)."""
    T_prev, axes, T_tail = arm._constants(dtype, device)
    prismatic = [s.type == "prismatic" for s in arm.joint_specs]
    return folded_chain(T_prev[:, :3, :3], T_prev[:, :3, 3], axes, prismatic, T_tail[:3, :3], T_tail[:3, 3])
