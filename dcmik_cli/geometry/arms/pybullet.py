"""Poses of URDF arms computed by PyBullet (DIRECT mode): the reference for URDF datasets (docs/design.md §1.2).

PyBullet reports a base's pose at its *inertial* frame, so the base link's URDF frame is recovered by
removing the inertial offset (``getDynamicsInfo(..., -1)``); link frames come from ``getLinkState``
items 4 and 5. PyBullet has no batched API, so poses are computed one sample at a time.

The URDF text is checked (:func:`dcmik_cli.geometry.urdf_checks.check_urdf_text`) before PyBullet sees it:
PyBullet segfaults on some files (two joints of the same name) instead of reporting an error.
"""

from __future__ import annotations

import contextlib
import os
import re
import sys
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple

import numpy as np

from dcmik_cli.errors import DcmikError
from dcmik_cli.geometry.arms.base import Arm
from dcmik_cli.geometry.urdf_checks import check_pybullet_limits, check_urdf_text


@contextlib.contextmanager
def _quiet(capture: list[str] | None = None) -> Iterator[None]:
    """PyBullet prints its build time and URDF warnings from C straight to fds 1 and 2; keep the CLI's
    output to what it says itself (an error stays one line on stderr). With ``capture``, what PyBullet
    printed is appended to it as one string instead of being thrown away."""
    sys.stdout.flush()
    sys.stderr.flush()
    with contextlib.ExitStack() as stack:
        sink = stack.enter_context(tempfile.TemporaryFile()) if capture is not None else None
        saved = [os.dup(1), os.dup(2)]
        target = os.open(os.devnull, os.O_WRONLY) if sink is None else os.dup(sink.fileno())
        try:
            os.dup2(target, 1)
            os.dup2(target, 2)
            yield
        finally:
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in (*saved, target):
                os.close(fd)
            if sink is not None and capture is not None:
                sink.seek(0)
                capture.append(sink.read().decode("utf-8", errors="replace"))


def _pybullet_errors(log: str) -> str:
    """The ``b3Error`` messages in PyBullet's output, as one line."""
    parts = re.split(r"b3(Error|Warning)\[[^\]]*\]:", log)
    pairs = zip(parts[1::2], parts[2::2], strict=True)
    errors = [" ".join(msg.split()) for kind, msg in pairs if kind == "Error"]
    line = "; ".join(e for e in errors if e)
    return line if len(line) <= 300 else line[:297] + "..."


with _quiet():
    import pybullet as pb


def strip_geometry(urdf_text: str) -> str:
    """The URDF without visual and collision elements: kinematics need no meshes, and the text
    stored in a dataset no longer sits beside the meshes it names."""
    root = ET.fromstring(urdf_text.encode("utf-8"))
    for link in root.iter("link"):
        for tag in ("visual", "collision"):
            for elem in link.findall(tag):
                link.remove(elem)
    return ET.tostring(root, encoding="unicode")


def _quat_to_matrix(quat: tuple[float, float, float, float]) -> np.ndarray:
    return np.asarray(pb.getMatrixFromQuaternion(quat), dtype=np.float64).reshape(3, 3)


class BulletIds(NamedTuple):
    """PyBullet's ids of a loaded arm, for calling PyBullet directly (its IK, say)."""

    client: int  # the physics client
    body: int  # the arm's body
    joints: tuple[int, ...]  # PyBullet's joint index of each of dcmik's joint values, in q's order
    base: int  # link index of the arm's base link (-1: the URDF's root)
    ee: int  # link index of the end-effector link (-1: the URDF's root)


class PyBulletArm:
    """One URDF arm loaded into its own PyBullet DIRECT client; use as a context manager."""

    def __init__(self, arm: Arm) -> None:
        if getattr(arm, "urdf", None) is None:
            raise DcmikError("PyBullet poses need a URDF arm")
        check_urdf_text(arm.urdf, arm.name, arm.joint_names)  # before PyBullet: it crashes on some bad files
        check_pybullet_limits(arm.urdf, arm.name)  # and on long chains and long names
        self.arm = arm
        with _quiet():
            self._client = pb.connect(pb.DIRECT)
        log: list[str] = []
        try:
            with tempfile.TemporaryDirectory(prefix="dcmik-urdf-") as tmp:
                path = Path(tmp) / "arm.urdf"
                path.write_text(strip_geometry(arm.urdf))
                with _quiet(capture=log):
                    self._body = pb.loadURDF(
                        str(path),
                        useFixedBase=True,
                        flags=pb.URDF_USE_INERTIA_FROM_FILE,
                        physicsClientId=self._client,
                    )
        except pb.error as exc:
            self.close()
            reason = _pybullet_errors("".join(log))
            raise DcmikError(f"PyBullet cannot load the URDF: {reason or exc}") from None
        joint_index: dict[str, int] = {}
        link_index: dict[str, int] = {}
        for i in range(pb.getNumJoints(self._body, physicsClientId=self._client)):
            info = pb.getJointInfo(self._body, i, physicsClientId=self._client)
            joint_index[info[1].decode()] = i
            link_index[info[12].decode()] = i
        root = pb.getBodyInfo(self._body, physicsClientId=self._client)[0].decode()
        link_index[root] = -1
        self._joints = [joint_index[name] for name in arm.joint_names]
        self._base = link_index[arm.base_link or root]
        self._ee = link_index[arm.ee_link or root]

    def close(self) -> None:
        if self._client is not None and self._client >= 0:
            pb.disconnect(physicsClientId=self._client)
            self._client = -1

    def __enter__(self) -> PyBulletArm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _link_frame(self, link: int) -> tuple[np.ndarray, np.ndarray]:
        """``(R_world_link, p_world_link)`` of a link's URDF frame."""
        c = self._client
        if link >= 0:
            state = pb.getLinkState(self._body, link, computeForwardKinematics=True, physicsClientId=c)
            return _quat_to_matrix(state[5]), np.asarray(state[4], dtype=np.float64)
        p_world_inertial, q_world_inertial = pb.getBasePositionAndOrientation(self._body, physicsClientId=c)
        p_link_inertial, q_link_inertial = pb.getDynamicsInfo(self._body, -1, physicsClientId=c)[3:5]
        p_inertial_link, q_inertial_link = pb.invertTransform(p_link_inertial, q_link_inertial)
        p, q = pb.multiplyTransforms(p_world_inertial, q_world_inertial, p_inertial_link, q_inertial_link)
        return _quat_to_matrix(q), np.asarray(p, dtype=np.float64)

    @property
    def ids(self) -> BulletIds:
        """The PyBullet ids of this arm (its client, body, joints and links)."""
        return BulletIds(self._client, self._body, tuple(self._joints), self._base, self._ee)

    def link_frame(self, link: int) -> tuple[np.ndarray, np.ndarray]:
        """``(R_world_link (3, 3), p_world_link (3,))`` of a link's URDF frame (-1: the root) at the
        current joint state; the root's comes back from PyBullet's inertial frame as in :meth:`poses`."""
        return self._link_frame(link)

    def poses(self, q: np.ndarray) -> np.ndarray:
        """Poses ``(N, 9)`` (docs/design.md §1.3, in the base link frame, arm lengths) of ``q (N, dof)``."""
        q = np.asarray(q, dtype=np.float64)
        out = np.empty((len(q), 9), dtype=np.float64)
        c = self._client
        for n, values in enumerate(q):
            for joint, value in zip(self._joints, values, strict=True):
                pb.resetJointState(self._body, joint, float(value), physicsClientId=c)
            R_world_base, p_world_base = self._link_frame(self._base)
            R_world_ee, p_world_ee = self._link_frame(self._ee)
            R_base_ee = R_world_base.T @ R_world_ee
            p_base_ee = R_world_base.T @ (p_world_ee - p_world_base)
            out[n, :3] = p_base_ee / self.arm.scale
            out[n, 3:6] = R_base_ee[:, 2]
            out[n, 6:9] = R_base_ee[:, 0]
        return out
