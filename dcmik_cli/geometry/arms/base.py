"""The arm contract (docs/design.md §1): what every kind of arm carries, and the registry of kinds.

An :class:`Arm` is a frozen, hashable description of a serial chain base → end effector with ``dof``
joint values. Each kind is one subclass in one module of this package, registered with
:func:`register_arm_kind`; it carries its own frames, forward kinematics, Jacobian, name and JSON round
trip, so the rest of dcmik asks the arm and never branches on its kind. The ``ARM`` JSON object stored
in every dataset, checkpoint and solution (docs/design.md §2.1) rebuilds the arm through
:meth:`Arm.from_json`, which dispatches on ``kind``.

All kinematics are batched torch on ``q (..., dof)`` in any float dtype and device; positions are in the
arm's own unit (metres for URDF arms) unless a function says "arm lengths" (divided by ``scale``).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from dcmik_cli.errors import DcmikError, FieldError
from dcmik_cli.geometry.kinematics import encode_pose
from dcmik_cli.kernels import fastkin
from dcmik_cli.lazytorch import torch
from dcmik_cli.limits import MAX_DOF, check_arm_limits, check_memory, check_size
from dcmik_cli.registry import Registry

if TYPE_CHECKING:
    from torch import Tensor

ARM_KINDS: Registry[Arm] = Registry("arm kind", key="kind")  # kind -> Arm class
register_arm_kind = ARM_KINDS.register  # class decorator: the arm of cls.kind in artefacts and on the command line
ADDED_KEYS = ("urdf_sha256",)  # ARM keys that a file written by an older dcmik lacks (Arm.same_json)


def check_arm_json(d: Any, what: str) -> None:
    """Check the sizes and limits of a raw ``ARM`` object before an :class:`Arm` is built from it,
    so that a tampered ``joints`` or ``dof`` never allocates."""
    if not isinstance(d, Mapping):
        raise DcmikError(f"{what}: malformed arm description")
    kind = d.get("kind")
    dof = check_size(f"{what}: arm field 'dof'", d.get("dof"), MAX_DOF)
    cls = ARM_KINDS.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise DcmikError(f"{what}: unknown arm kind {kind!r}")
    cls.check_json_fields(d, dof, what)
    lower, upper = d.get("lower"), d.get("upper")
    if not isinstance(lower, list) or not isinstance(upper, list):
        raise DcmikError(f"{what}: the arm description has no joint limits")
    if len(lower) != dof or len(upper) != dof:
        raise DcmikError(f"{what}: the arm has {dof} joint values but {len(lower)} / {len(upper)} limits")
    check_arm_limits(lower, upper, what)
    angle_scale = d.get("angle_scale", 1.0)
    if isinstance(angle_scale, bool) or not isinstance(angle_scale, (int, float)) or not 0 < angle_scale <= 1:
        raise DcmikError(f"{what}: arm field 'angle_scale' must lie in (0, 1], got {angle_scale!r}")


@dataclass(frozen=True, kw_only=True)
class Arm(ABC):
    """A serial chain base → end effector with ``dof`` joint values (docs/design.md §1)."""

    kind: ClassVar[str]
    step_width: ClassVar[int] = 1  # joint values per recurrent step of the forward model
    has_kinematics: ClassVar[bool] = True  # False: known only by measurement, no FK or Jacobian
    stands_on_floor: ClassVar[bool] = True  # figures: the arm works above its base plane
    unit: ClassVar[str] = "m"  # the unit of positions where users meet the arm (figures, reports, summaries)

    dof: int
    joint_names: tuple[str, ...]
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    scale: float  # the arm length: positions in the 9-vector pose are divided by it
    angle_scale: float = 1.0

    # --- what each kind provides -----------------------------------------------------------------
    @property
    @abstractmethod
    def name(self) -> str:
        """A short human-readable name (``chain5``, ``panda-panda_hand``)."""

    @abstractmethod
    def frames(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """Frames after every joint and at the end effector: ``(R (..., K, 3, 3), p (..., K, 3))``
        in the base frame and the arm's own unit; the last entry is the end-effector frame."""

    @abstractmethod
    def jacobian(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """The true pose ``(B, 9)`` and its analytic Jacobian ``(B, 9, dof)`` at ``q (B, dof)``, float64."""

    @abstractmethod
    def json_fields(self) -> dict[str, Any]:
        """The kind's own fields of the ``ARM`` object (beside the common ones)."""

    @classmethod
    @abstractmethod
    def from_json_fields(cls, d: dict[str, Any]) -> Arm:
        """The arm of an ``ARM`` object of this kind, before its limits are applied."""

    @classmethod
    def check_json_fields(cls, d: dict[str, Any], dof: int, what: str) -> None:
        """Refuse a tampered ``ARM`` object of this kind before anything is built from it (sizes that
        would allocate without bound); the common fields are checked by the caller."""
        return None

    def dataset_poses(self) -> tuple[Callable[[np.ndarray], np.ndarray], Callable[[], None], str]:
        """``(poses, close, source)``: the true-pose function ``q (N, dof) -> pose (N, 9)`` that
        datasets are made from, its cleanup, and its name in the dataset's provenance. By default the
        arm's own kinematics; URDF arms use PyBullet, an independent implementation."""

        def poses(q: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                return self.forward_kinematics(torch.from_numpy(q)).numpy()

        return poses, lambda: None, "analytic"

    @property
    def joint_units(self) -> tuple[str, ...]:
        """Each joint value's unit: ``"rad"``, or ``"m"`` for a prismatic joint."""
        return ("rad",) * self.dof

    @property
    def joint_types(self) -> tuple[str, ...]:
        """What each joint value is, for ``dcmik info``'s joint table (``?`` where the kind does not know:
        a measured arm is known by its joint names only)."""
        return ("?",) * self.dof

    def describe(self) -> list[tuple[str, Any]]:
        """``dcmik info``'s rows about this arm after its name and kind: ``(label, value)`` (the arm
        length in full: two arms compare equal to 1e-9)."""
        rows: list[tuple[str, Any]] = [("robot", "?"), ("dof", self.dof), ("arm length", f"{self.scale!r} m")]
        return [*rows, ("base link", "?"), ("end-effector link", "?")]

    # --- derived from the frames -----------------------------------------------------------------
    @property
    def steps(self) -> int:
        """Recurrent steps (joints) of the forward model."""
        return self.dof // self.step_width

    def check_q(self, q: Tensor) -> None:
        if q.shape[-1] != self.dof:
            raise DcmikError(f"joint vectors have width {q.shape[-1]}, the arm has {self.dof} values")

    def serial_chain(self) -> np.ndarray | None:
        """The arm as a chain of revolute and prismatic joints for the compiled kinematics
        (:func:`dcmik_cli.kernels.fastkin.chain_from_transforms`), or ``None`` (pure torch only)."""
        return None

    def end_effector(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """``(R_base_ee (..., 3, 3), p_base_ee (..., 3))``, the position in arm lengths."""
        self.check_q(q)
        R, p = self.frames(q)
        return R[..., -1, :, :], p[..., -1, :] / self.scale

    def forward_kinematics(self, q: Tensor) -> Tensor:
        """The true pose of ``q (..., dof)`` as the 9-vector of docs/design.md §1.3, ``(..., 9)``."""
        self.check_q(q)
        pose = fastkin.fk(self, q) if self.has_kinematics else None  # compiled where it can (fastkin.py)
        if pose is not None:
            return pose
        R, p = self.end_effector(q)
        return encode_pose(R, p)

    def joint_positions(self, q: Tensor) -> Tensor:
        """Positions of the base and of every frame in arm lengths, ``(..., K + 1, 3)`` (figures)."""
        self.check_q(q)
        _, p = self.frames(q)
        return torch.cat([torch.zeros_like(p[..., :1, :]), p], dim=-2) / self.scale

    # --- limits ----------------------------------------------------------------------------------
    def limits(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lower, upper)`` as float64 arrays of shape ``(dof,)``."""
        return np.asarray(self.lower, dtype=np.float64), np.asarray(self.upper, dtype=np.float64)

    def middle(self) -> np.ndarray:
        """The middle of the joint limits, shape ``(dof,)``: the default solver start."""
        lo, hi = self.limits()
        return 0.5 * (lo + hi)

    def sample_joints(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` joint vectors drawn uniformly within the limits, float64 ``(n, dof)``.

        Consecutive calls on one generator draw the same stream as one large call, so chunked dataset
        generation gives the same bytes whatever the chunk size.
        """
        lo, hi = self.limits()
        return lo + rng.random((n, self.dof)) * (hi - lo)

    def random_targets(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """``(q (n, dof), pose (n, 9))``: uniform random joints and their true poses, the reachable
        targets of ``dcmik solve --random``, ``dcmik eval`` and the bench."""
        check_memory(8.0 * n * (3 * self.dof + 4 * 9), f"{n:,} random targets")  # q, poses and the FK's temporaries
        q = self.sample_joints(n, rng)
        pose = fastkin.plain_fk(self, q) if self.has_kinematics and len(q) else None  # fk.s rows, without torch
        if pose is not None:
            return q, pose
        with torch.no_grad():
            return q, self.forward_kinematics(torch.from_numpy(q)).numpy()

    def with_angle_scale(self, angle_scale: float) -> Arm:
        """The same arm with every joint range shrunk to ``angle_scale`` times its width, centred."""
        if not (0.0 < angle_scale <= 1.0) or not math.isfinite(angle_scale):
            raise FieldError("angle_scale", f"must lie in (0, 1], got {angle_scale}")
        lo, hi = self.limits()
        mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo) * angle_scale
        return replace(
            self,
            lower=tuple(float(v) for v in mid - half),
            upper=tuple(float(v) for v in mid + half),
            angle_scale=self.angle_scale * angle_scale,
        )

    # --- JSON ------------------------------------------------------------------------------------
    def to_json(self) -> dict[str, Any]:
        """The ``ARM`` object of docs/design.md §2.1."""
        d: dict[str, Any] = {
            "kind": self.kind,
            "dof": self.dof,
            "joint_names": list(self.joint_names),
            "lower": list(self.lower),
            "upper": list(self.upper),
            "scale": self.scale,
            "angle_scale": self.angle_scale,
        }
        d.update(self.json_fields())
        return d

    def same_json(self, d: Mapping[str, Any]) -> bool:
        """Whether ``d`` is this arm's :meth:`to_json`, or was, as written before a key was added to it
        (an older file's, without a stored URDF's ``urdf_sha256``)."""
        mine = self.to_json()
        return dict(d) == {k: v for k, v in mine.items() if k in d or k not in ADDED_KEYS}

    @staticmethod
    def from_json(d: dict[str, Any]) -> Arm:
        """Rebuild an arm from its ``ARM`` object; raises :class:`DcmikError` when it is malformed."""
        try:
            kind = d["kind"]
            cls = ARM_KINDS.get(kind) if isinstance(kind, str) else None
            if cls is None:
                raise DcmikError(f"unknown arm kind {kind!r}")
            arm = replace(
                cls.from_json_fields(d),
                lower=tuple(float(v) for v in d["lower"]),
                upper=tuple(float(v) for v in d["upper"]),
                angle_scale=float(d.get("angle_scale", 1.0)),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise DcmikError(f"malformed arm description: {exc!r}") from None
        if arm.dof != int(d["dof"]) or len(arm.lower) != arm.dof or len(arm.upper) != arm.dof:
            raise DcmikError("malformed arm description: dof does not match its joints and limits")
        return arm


def geometric_jacobian(
    omega: Tensor, origin: Tensor, prismatic: Tensor, R_ee: Tensor, p_ee: Tensor, scale: float
) -> tuple[Tensor, Tensor]:
    """The 9-vector pose and its Jacobian from the joints' world axes (docs/design.md §6.4).

    ``omega (B, dof, 3)`` world axes, ``origin (B, dof, 3)`` points on them, ``prismatic (dof,)`` bool,
    ``R_ee (B, 3, 3)``, ``p_ee (B, 3)`` in the arm's unit. A rotation by ``θ`` about ``ω`` through ``o``
    moves the end effector by ``ω × (p − o)`` and turns each encoded axis ``a`` by ``ω × a``; a prismatic
    joint moves it along its axis. Returns ``(pose (B, 9), J (B, 9, dof))``.
    """
    z_ee, x_ee = R_ee[:, :, 2], R_ee[:, :, 0]
    dp = torch.linalg.cross(omega, (p_ee[:, None, :] - origin)) / scale
    dz = torch.linalg.cross(omega, z_ee[:, None, :].expand_as(omega))
    dx = torch.linalg.cross(omega, x_ee[:, None, :].expand_as(omega))
    if bool(prismatic.any()):
        dp = torch.where(prismatic[None, :, None], omega / scale, dp)
        dz = torch.where(prismatic[None, :, None], torch.zeros_like(dz), dz)
        dx = torch.where(prismatic[None, :, None], torch.zeros_like(dx), dx)
    J = torch.cat([dp, dz, dx], dim=-1).transpose(1, 2)  # (B, 9, dof)
    pose = torch.cat([p_ee / scale, z_ee, x_ee], dim=-1)
    return pose, J
