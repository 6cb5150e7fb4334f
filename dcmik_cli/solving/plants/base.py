"""The plant contract: measured poses of joint rows, counted, in the arm's 9-vector.

A :class:`Plant` subclass implements :meth:`Plant.measure_metres`: float64 joints ``(B, dof)`` in the
arm's joint order → ``(B, 7)`` ``[x, y, z, qx, qy, qz, qw]`` (metres, base frame, quaternion x, y, z,
w) or ``(B, 4, 4)`` homogeneous matrices. Calling the plant (:meth:`Plant.__call__`, the loop's pose
source) counts the rows, asks :meth:`measure_metres` once for the whole batch and converts its answer
with :func:`to_pose9`: a wrong shape, a NaN, a quaternion off unit length by more than
:data:`~dcmik_cli.geometry.units.QUAT_TOL` (as in a measurement file) or a matrix that is no rotation is one
:class:`~dcmik_cli.errors.DcmikError` line naming the plant, never a silent wrong pose.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from dcmik_cli import lazytorch
from dcmik_cli.errors import DcmikError, ref
from dcmik_cli.geometry.units import QUAT_TOL, pose9_from_rotation, poses_from_metres
from dcmik_cli.lazytorch import torch
from dcmik_cli.registry import Registry
from dcmik_cli.settings import setting, validate, within

if TYPE_CHECKING:
    from torch import Tensor

# kind -> Plant class, ordered by rank: help texts list them, and plant_from_spec asks them, in this order
PLANT_KINDS: Registry[Plant] = Registry("plant kind", key="kind", ranked=True)
register_plant_kind = PLANT_KINDS.register  # class decorator: the plant kind cls.kind of --plant
DEFAULT_TIMEOUT_S = 60.0  # a real arm's move and measurement fit in it; a hung tracker costs a minute
ROTATION_TOL = 1e-5  # ‖RᵀR − I‖∞ of a returned matrix


def as_numbers(raw: Any, what: str) -> np.ndarray:
    """A plant's answer as a float64 array: a torch tensor is detached first (``requires_grad`` too);
    complex values, and anything that is not numbers, are a :class:`DcmikError` naming ``what``."""
    if isinstance(raw, np.ndarray) and raw.dtype == np.float64:
        return raw
    if lazytorch.loaded() and isinstance(raw, torch.Tensor):  # no torch loaded: no tensor either
        raw = raw.detach().cpu().resolve_conj().resolve_neg()
    try:
        arr = np.asarray(raw)
        if np.iscomplexobj(arr):
            raise DcmikError(f"{what} returned complex values; poses are real numbers")
        if arr.dtype.kind not in "biuf" and arr.dtype != object:
            raise TypeError(arr.dtype)
        return arr.astype(np.float64)
    except DcmikError:
        raise
    except (TypeError, ValueError, RuntimeError, OverflowError, AttributeError) as exc:
        why = str(exc).strip().splitlines()[0][:120] if str(exc).strip() else ""
        raise DcmikError(
            f"{what} returned {type(raw).__name__}, not an array of numbers" + (f" ({why})" if why else "")
        ) from None


def to_pose9(arm: Any, raw: Any, rows: int, name: str) -> np.ndarray:
    """The arm's 9-vectors ``(rows, 9)`` of a plant's answer ``(rows, 7)`` or ``(rows, 4, 4)`` in metres."""
    out = as_numbers(raw, f"plant {name}")
    expected = f"expected ({rows}, 7) [x, y, z, qx, qy, qz, qw] or ({rows}, 4, 4) for {rows} joint rows"
    if out.shape not in ((rows, 7), (rows, 4, 4)):
        raise DcmikError(f"plant {name} returned shape {out.shape}; {expected}")
    finite = np.isfinite(out.reshape(rows, -1)).all(axis=1)
    if not finite.all():
        i = int(np.argmax(~finite))
        raise DcmikError(f"plant {name} returned NaN or infinite values in row {i} ({int((~finite).sum())} rows)")
    what = f"plant {name}"
    if out.ndim == 2:
        with np.errstate(over="ignore"):  # (1e308, ...) has an infinite norm, refused below as not 1
            norm = np.linalg.norm(out[:, 3:], axis=1)
        bad = np.abs(norm - 1.0) > QUAT_TOL  # as a measurement file's: a wrong order or unit, not noise
        if bad.any():
            i = int(np.argmax(bad))
            raise DcmikError(
                f"plant {name} returned a quaternion of norm {norm[i]:.4g} in row {i} ({int(bad.sum())} rows); "
                f"qx, qy, qz, qw must be a unit quaternion (to {QUAT_TOL:g})"
            )
        pose, _ = poses_from_metres(arm, out[:, :3], out[:, 3:], what)
        return pose
    R = out[:, :3, :3]
    off = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2))
    bad = (off > ROTATION_TOL) | (np.linalg.det(R) <= 0) | (np.abs(out[:, 3] - [0, 0, 0, 1]).max(axis=1) > 1e-9)
    if bad.any():
        i = int(np.argmax(bad))
        raise DcmikError(f"plant {name} returned a matrix in row {i} that is not a homogeneous rigid transform")
    return pose9_from_rotation(arm, out[:, :3, 3], R, what)


MAX_TIMEOUT_S = 86_400.0  # a day: beyond it, a number typed in the wrong unit


@dataclass(frozen=True)
class PlantConfig:
    """How dcmik runs a plant (the options of every command that takes ``--plant``)."""

    plant_timeout: float = setting(
        DEFAULT_TIMEOUT_S,
        f"seconds a {ref('plant')} FILE.py:FUNCTION may take to import or answer one batch; then it is "
        "stopped and the command fails",
        check=within(0.0, MAX_TIMEOUT_S, low_open=True, high_open=False),
    )

    def __post_init__(self) -> None:
        validate(self)


class Plant(ABC):
    """A pose source that counts its rows (``queries``); use as a context manager or call :meth:`close`."""

    kind: ClassVar[str]
    form: ClassVar[str] = ""  # the --plant value it takes, for help and messages: ``PATH.urdf`` (else its kind)
    summary: ClassVar[str] = ""  # what it is, in a few words: ``simulated in PyBullet``
    rank: ClassVar[int] = 100  # position in help texts and messages

    def __init__(self, spec: str, arm: Any, ee_link: str | None = None, timeout: float | None = None) -> None:
        self.spec = spec
        self.arm = arm
        self.queries = 0  # joint rows passed to the plant so far

    @classmethod
    @abstractmethod
    def accepts(cls, spec: str) -> bool:
        """Whether ``spec`` (the ``--plant`` value) names a plant of this kind."""

    @classmethod
    def arm_of(cls, spec: str) -> Any:
        """The arm ``spec`` describes on its own (a soft arm's spec), or ``None`` (the model names it)."""
        return None

    @abstractmethod
    def measure_metres(self, q: np.ndarray) -> Any:
        """``q (B, dof)`` float64 → ``(B, 7)`` or ``(B, 4, 4)`` in metres (see the module docstring)."""

    def poses(self, q: np.ndarray) -> np.ndarray:
        """Measured 9-vectors ``(B, 9)`` of ``q (B, dof)``, counted."""
        q = np.array(q, dtype=np.float64, copy=True).reshape(-1, self.arm.dof)
        self.queries += len(q)
        return to_pose9(self.arm, self.measure_metres(q), len(q), self.spec)

    def __call__(self, q: Tensor) -> Tensor:
        """The loop's pose source: ``q (R, dof)`` → ``(R, 9)`` float64 on ``q``'s device."""
        pose = self.poses(q.detach().to("cpu", torch.float64).numpy())
        return torch.from_numpy(pose).to(q.device)

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release what the plant holds (a simulator)."""

    def __enter__(self) -> Plant:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
