"""A tool frame fixed to the end link, without editing the URDF: ``--tool X,Y,Z[,QX,QY,QZ,QW]``.

The tool is the transform ``T_tool`` from the end-effector link's frame to the tool frame: a position in
metres in the end link's frame (arm lengths for chains) and a quaternion (x, y, z, w; default the
identity). With a tool every target, answer and error is the tool frame's pose,
``T_base_tool = T_base_ee · T_tool``, and every pose the solve meets is mapped so:

- the arm's kinematics: :func:`with_tool` folds ``T_tool`` into a URDF arm's fixed tail (its forward
  kinematics and Jacobian are then the tool's; the arm length, the 9-vector's unit, is kept);
- a learned model, which predicts the end link: :class:`ToolModel` maps its output;
- a plant, which measures the end link: :class:`ToolSource` maps its answers (rows still counted).

:func:`tool_pose` is the map on 9-vectors, batched and differentiable. Pure torch and numpy; no IO.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from dcmik_cli.errors import DcmikError, ref
from dcmik_cli.geometry.kinematics import pose_to_rotation
from dcmik_cli.geometry.units import normalise_quaternions, parse_pose, quat_to_matrix
from dcmik_cli.lazytorch import torch
from dcmik_cli.solving.solvers.ops import jacobian as solver_jacobian

if TYPE_CHECKING:
    from torch import Tensor

TOOL_FLAG = ref("tool")  # the field: --tool on the command line, tool= in the API
TOOL_HELP = "tool frame on the end link: X,Y,Z[,QX,QY,QZ,QW] metres in the end link's frame, quaternion x,y,z,w"


@dataclass(frozen=True)
class Tool:
    """``xyz (3,)`` metres (arm lengths for chains) in the end link's frame and ``quat (4,)`` (x, y, z, w)."""

    xyz: tuple[float, float, float]
    quat: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)

    @property
    def rotation(self) -> np.ndarray:
        """``(3, 3)``: the tool's axes in the end link's frame."""
        return quat_to_matrix(np.array(self.quat))[0]

    @property
    def matrix(self) -> np.ndarray:
        """The homogeneous ``T_tool (4, 4)``, float64."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.rotation, self.xyz
        return T

    def to_json(self) -> dict[str, list[float]]:
        return {"xyz": list(self.xyz), "quat": list(self.quat)}


def parse_tool(text: str | None, flag: str = TOOL_FLAG) -> Tool | None:
    """``--tool X,Y,Z[,QX,QY,QZ,QW]`` as a :class:`Tool` (the quaternion normalised), ``None`` for none."""
    if text is None:
        return None
    v = parse_pose(text, flag)
    quat = normalise_quaternions(v[3:], flag)[0] if len(v) == 7 else np.array([0.0, 0.0, 0.0, 1.0])
    return Tool(xyz=(float(v[0]), float(v[1]), float(v[2])), quat=tuple(float(c) for c in quat))  # type: ignore[arg-type]


def as_tool(tool: Any) -> Tool | None:
    """A :class:`Tool` from a Tool, ``None``, or 3 or 7 numbers (x, y, z[, qx, qy, qz, qw])."""
    if tool is None or isinstance(tool, Tool):
        return tool
    v = np.asarray(tool, dtype=np.float64).reshape(-1)
    if len(v) not in (3, 7) or not np.isfinite(v).all():
        raise DcmikError(f"tool must be 3 or 7 finite numbers x, y, z[, qx, qy, qz, qw], got {np.shape(tool)}")
    return parse_tool(",".join(repr(float(c)) for c in v), "tool")


def tool_pose(pose: Tensor, tool: Tool, scale: float) -> Tensor:
    """The tool frame's 9-vectors ``(..., 9)`` of end-link 9-vectors ``pose (..., 9)`` (position in arm
    lengths of ``scale`` metres): ``p + R t / scale``, ``R R_t e_z``, ``R R_t e_x``. Differentiable; the
    end link's axes are orthonormalised first (a model's estimate is not exactly a rotation)."""
    R = pose_to_rotation(pose)  # (..., 3, 3) columns x, y, z
    t = torch.tensor(tool.xyz, dtype=pose.dtype, device=pose.device) / scale
    Rt = torch.tensor(tool.rotation, dtype=pose.dtype, device=pose.device)
    p = pose[..., :3] + (R @ t[:, None])[..., 0]
    z = (R @ Rt[:, 2, None])[..., 0]
    x = (R @ Rt[:, 0, None])[..., 0]
    return torch.cat([p, z, x], dim=-1)


def with_tool(arm: Any, tool: Tool | None) -> Any:
    """``arm`` whose end effector is the tool frame: a URDF arm with ``T_tool`` folded into its fixed
    tail (the arm length kept). ``None`` gives the arm itself; other arm kinds are bad input."""
    if tool is None:
        return arm
    if getattr(arm, "kind", None) != "urdf" or getattr(arm, "T_last_ee", None) is None:
        raise DcmikError(f"{TOOL_FLAG} applies to URDF arms; {arm.name} is a {arm.kind} arm")
    tail = np.asarray(arm.T_last_ee, dtype=np.float64) @ tool.matrix
    return dataclasses.replace(arm, T_last_ee=tuple(tuple(float(v) for v in row) for row in tail), tool=tool)


def _tool_model() -> type:
    """:class:`ToolModel`, a ``torch.nn.Module``: made when first asked for (this module imports no torch)."""

    class ToolModel(torch.nn.Module):
        """A forward model of the end link as one of the tool frame: ``q (B, dof) -> tool_pose(model(q))``."""

        def __init__(self, model: Any, tool: Tool, scale: float) -> None:
            super().__init__()
            self.model, self.tool, self.scale = model, tool, float(scale)

        def forward(self, q: Tensor) -> Tensor:
            return tool_pose(self.model(q), self.tool, self.scale)

        def jacobian(self, q: Tensor) -> tuple[Tensor, Tensor]:
            """``(y (B, 9), J (B, 9, dof))`` by the chain rule through the model's own one-pass Jacobian:
            ``J = ∂tool_pose/∂pose (B, 9, 9) · J_model``, the 9 × 9 factor by forward-mode autodiff."""
            y, J = solver_jacobian(self.model, q, q.dtype)
            G = torch.func.vmap(torch.func.jacfwd(lambda p: tool_pose(p, self.tool, self.scale)))(y)
            return tool_pose(y, self.tool, self.scale), G @ J

    ToolModel.__module__ = __name__
    ToolModel.__qualname__ = "ToolModel"
    return ToolModel


def __getattr__(name: str) -> Any:  # PEP 562: ToolModel, made on first use
    if name == "ToolModel":
        globals()["ToolModel"] = cls = _tool_model()
        return cls
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class ToolSource:
    """A pose source (a plant) of the end link as one of the tool frame; ``queries`` is the plant's."""

    def __init__(self, source: Any, tool: Tool, scale: float) -> None:
        self.source, self.tool, self.scale = source, tool, float(scale)

    @property
    def queries(self) -> int:
        return int(getattr(self.source, "queries", 0))

    def __call__(self, q: Tensor) -> Tensor:
        return tool_pose(self.source(q), self.tool, self.scale)

    def poses(self, q: np.ndarray) -> np.ndarray:
        return self(torch.from_numpy(np.asarray(q, dtype=np.float64))).numpy()

    def __getattr__(self, name: str) -> Any:  # spec, close, ... of the plant
        return getattr(self.source, name)


def end_link_of(R: np.ndarray, p: np.ndarray, tool: Tool) -> tuple[np.ndarray, np.ndarray]:
    """The end link's measured frames ``(R (N, 3, 3), p (N, 3))`` of measured tool frames (metres):
    ``T_base_ee = T_base_tool · T_tool⁻¹``, i.e. ``R_ee = R Rₜᵀ`` and ``p_ee = p − R_ee t``."""
    R_ee = np.asarray(R, dtype=np.float64) @ tool.rotation.T
    return R_ee, np.asarray(p, dtype=np.float64) - R_ee @ np.asarray(tool.xyz)
