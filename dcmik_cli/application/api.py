"""A Python API for code that calls inverse kinematics in a loop: load once, solve often.

::

    from dcmik_cli.application.api import IK

    ik = IK.from_urdf("franka_panda/panda.urdf", ee_link="panda_hand")   # exact kinematics
    # ik = IK.from_model("model.pt")                                     # a learned forward model
    sol = ik.solve([0.5, 0.1, 0.4, 1, 0, 0, 0], pos_tol_m=1e-4)          # x, y, z (m), qx, qy, qz, qw
    sol.q[0], sol.converged[0], sol.pos_err_m[0]

The units are the command line's: poses are ``(N, 3)`` positions or ``(N, 7)`` positions and
quaternions, in metres for URDF arms (arm lengths for the analytic chains, whose unit is the arm
length), quaternions in x, y, z, w order (ROS / scipy) and normalised; joints in radians (metres for
prismatic joints), in the arm's ``joint_names`` order. A ``(3,)`` or ``(7,)`` list is one pose. The
solver is :func:`dcmik_cli.solving.solvers.solve` on the internal 9-vector (:mod:`dcmik_cli.geometry.units`), all poses
and restarts in one batch; an :class:`IK` holds the arm (and model) so a loop pays no start-up. Bad
input raises :class:`~dcmik_cli.errors.DcmikError`: a start outside the limits, a pose ten reaches
away (a unit slip); a pose beyond the reach warns (:class:`ReachWarning`). ``tool=`` (x, y, z[, qx, qy,
qz, qw], :mod:`dcmik_cli.solving.tool`) makes every pose the tool frame's; :meth:`IK.jacobian` is the batched
geometric Jacobian ``(N, 6, dof)``, linear (metres) then angular (radians) rows.

A call pays for its own work only: for the compiled exact (or lm, with a gated model) solve of up to
:data:`FAST_ROWS` poses, the settings' fixed work is done once per :class:`IK`
(:func:`~dcmik_cli.application.percall.fast_solver`) and a call is one compiled call that also runs every
check of the application layer's path, which takes over where a check would speak (docs/design.md
§6.0); ``IKSolution.meta`` is built when asked.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from dcmik_cli.application.percall import fast_solver
from dcmik_cli.application.service import (
    ReachWarning,
    Rig,
    SolveRequest,
    run_solve,
    solution_metadata,
    with_tool_rig,
)
from dcmik_cli.data.targets import Targets
from dcmik_cli.errors import DcmikError
from dcmik_cli.geometry.arms import Arm, chain_arm, urdf_arm
from dcmik_cli.geometry.units import joint_rows, pose9_to_metres, poses_from_metres
from dcmik_cli.lazytorch import set_num_threads, torch
from dcmik_cli.learning import distributed
from dcmik_cli.learning.loading import load_model, torch_model
from dcmik_cli.limits import check_device
from dcmik_cli.solving.plants.base import Plant
from dcmik_cli.solving.solvers import SolveConfig, SolveResult
from dcmik_cli.solving.solvers.config import USER_LAZY_RESTARTS, USER_RESTARTS
from dcmik_cli.solving.solvers.model_first import ModelPoses
from dcmik_cli.solving.starts import velocity_jacobian

__all__ = ["IK", "IKSolution", "ReachWarning"]

DEFAULT_THREADS = 1  # torch's CPU threads an IK sets (the command line's --threads default)
MAX_THREADS = 1024  # the bound of the command line's --threads
FAST_ROWS = 64  # poses per call that take the per-call path (more: the batch path, whose overhead is theirs to share)
_PLANS = 32  # settings kept per IK: a control loop uses one or two


_IS_INITIALIZED: list[Callable[[], bool]] = []  # torch.distributed.is_initialized, found once torch is loaded


def _joined() -> bool:
    """Whether a process group is joined (distributed.world_size() per call costs a microsecond); never
    without torch loaded, and asking imports nothing (an exported model's calls run without torch). The
    question is found once (``is_available`` is the build's), and asked per call."""
    if not _IS_INITIALIZED:
        t = sys.modules.get("torch")
        if t is None:
            return False
        _IS_INITIALIZED.append(t.distributed.is_initialized if t.distributed.is_available() else lambda: False)
    return _IS_INITIALIZED[0]()


@dataclass(frozen=True)
class IKSolution:
    """The answers of one :meth:`IK.solve` call, one row per pose (the best start of each).

    ``q (N, dof)`` joints (radians; metres for prismatic), ``converged (N,)``, ``pos_err_m (N,)``
    (metres; arm lengths for chains), ``rot_err (N,)`` radians (ignored by success when
    ``position_only``), the achieved ``xyz (N, 3)`` and ``quat (N, 4)`` (x, y, z, w; ``w > 0``, or a
    half turn's largest component positive) from the true kinematics, ``iterations (N,)``, the
    ``joint_names`` and the raw ``result``; :attr:`meta` what a solution file would say of it.
    """

    q: np.ndarray
    converged: np.ndarray
    pos_err_m: np.ndarray
    rot_err: np.ndarray
    xyz: np.ndarray
    quat: np.ndarray
    iterations: np.ndarray
    joint_names: tuple[str, ...]
    position_only: bool
    result: SolveResult = dataclasses.field(repr=False)
    _meta: Callable[[], dict[str, Any]] | None = dataclasses.field(default=None, repr=False, compare=False)

    def __len__(self) -> int:
        return len(self.q)

    @classmethod
    def _of(cls, values: dict[str, Any]) -> IKSolution:
        """The solution of every field's value (``values``: each field by name), made without the frozen
        ``__init__``'s ``object.__setattr__`` per field (2 µs of a 20 µs call near a seed)."""
        solution = object.__new__(cls)
        solution.__dict__.update(values)
        return solution

    @classmethod
    def _later(cls, q: np.ndarray, values: Callable[[], dict[str, Any]]) -> IKSolution:
        """The solution of ``q`` whose other fields ``values()`` makes when one is first read (the per-call
        path: a control loop that reads ``q`` alone does not pay for the others' views, 3 µs of a call)."""
        solution = object.__new__(cls)
        solution.__dict__.update(q=q, _values=values)
        return solution

    def _made(self) -> None:
        """Make a :meth:`_later` solution's fields (once)."""
        values = self.__dict__.pop("_values", None)
        if values is not None:
            self.__dict__.update({k: v for k, v in values().items() if k != "q"})  # q: the view already handed out

    def __getattr__(self, name: str) -> Any:
        """A field of a :meth:`_later` solution, read for the first time: every field made now."""
        if name not in _FIELDS or "_values" not in self.__dict__:
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        self._made()
        return getattr(self, name)

    def __getstate__(self) -> dict[str, Any]:
        """Every field (a :meth:`_later` solution's made first): what pickling and copying take."""
        self._made()
        return dict(self.__dict__)

    @property
    def meta(self) -> dict[str, Any]:
        """The solve's self-description, as a solution file's ``dcmik`` metadata
        (:func:`~dcmik_cli.application.service.solution_metadata`: the arm, the finished settings, the units);
        built when asked, so that a control loop does not pay for it."""
        self._made()
        return {} if self._meta is None else self._meta()


class CallablePlant(Plant):
    """A plant of the API: a Python callable of joint rows (``IK.solve(plant=...)``), run as user code."""

    kind = "callable"

    @classmethod
    def accepts(cls, spec: str) -> bool:
        return False  # given as an object, never as a spec

    def __init__(self, function: Callable[[np.ndarray], Any], name: str, arm: Arm) -> None:
        super().__init__(f"python:{name}", arm)
        self.function = function

    def measure_metres(self, q: np.ndarray) -> Any:
        from dcmik_cli.solving.plants.base import as_numbers
        from dcmik_cli.solving.plants.child import user_code  # in this process: a callable cannot go to a child

        with user_code(f"plant {self.spec}"):
            return as_numbers(self.function(q), f"plant {self.spec}")


_FIELDS = frozenset(f.name for f in dataclasses.fields(IKSolution))  # what IKSolution.__getattr__ makes


def _poses(poses: Any) -> np.ndarray:
    try:
        a = np.asarray(poses, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise DcmikError(f"poses must be numbers, got {type(poses).__name__}") from None
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] not in (3, 7):
        raise DcmikError(
            f"poses must be (N, 3) x, y, z or (N, 7) x, y, z, qx, qy, qz, qw (one pose may be a list), "
            f"got shape {np.shape(poses)}"
        )
    return a


class IK:
    """An arm (and optionally its learned forward model), ready to solve poses in people's units."""

    def __init__(
        self,
        arm: Arm,
        model: torch.nn.Module | None = None,
        device: str | torch.device = "cpu",
        tool: Any = None,
        history: list[dict[str, Any]] | None = None,
        threads: int | None = DEFAULT_THREADS,
    ) -> None:
        """``tool``: a tool frame fixed to the end link (:mod:`dcmik_cli.solving.tool`: x, y, z metres in the end
        link's frame[, qx, qy, qz, qw]); poses, :meth:`fk` and :meth:`jacobian` are then the tool frame's.
        ``history``: the model's training record (its validation error, for the solve's guidance).
        ``threads``: torch's CPU thread count for this process, set here (default 1, as ``dcmik solve
        --threads``: the networks' matrices are small, and one thread is usually fastest,
        :func:`dcmik_cli.cli.common.set_threads`); ``None`` leaves torch's as it is."""
        if threads is not None:
            if not 1 <= int(threads) <= MAX_THREADS:
                raise DcmikError(f"threads must be 1 to {MAX_THREADS}, got {threads}")
            set_num_threads(int(threads))
        rig = with_tool_rig(Rig(arm, model, history=list(history or [])), tool)
        self._rig = rig
        self.arm, self.tool = rig.arm, rig.tool
        self.device = check_device(device)  # "tpu": one DcmikError naming the argument
        self._plans: dict[Any, Any] = {}  # settings -> fast_solver's fixed work (or None: the reference path)

    @classmethod
    def from_model(cls, path: str | os.PathLike[str], device: str | torch.device = "cpu", tool: Any = None) -> IK:
        """The arm and model of a checkpoint (read with ``weights_only=True``); solves with ``gradient``
        by default, ``lm`` and ``exact`` on request."""
        arm, model, history = load_model(path, device=check_device(device))  # an exported one without torch
        return cls(arm, model, device, tool, history)

    @property
    def model(self) -> torch.nn.Module | None:
        """The learned forward model (a torch module; an exported file's is loaded when first asked)."""
        return torch_model(self._rig.model)

    @classmethod
    def from_urdf(
        cls,
        path: str | os.PathLike[str],
        ee_link: str | None = None,
        base_link: str | None = None,
        device: str | torch.device = "cpu",
        tool: Any = None,
    ) -> IK:
        """A URDF arm (a file, or a path in PyBullet's data folder) for the ``exact`` and ``fd`` solvers."""
        return cls(urdf_arm(path, ee_link=ee_link, base_link=base_link), None, device, tool)

    @classmethod
    def from_chain(cls, joints: int, device: str | torch.device = "cpu") -> IK:
        """The paper's universal-joint chain with ``joints`` joints (unit: the arm length)."""
        return cls(chain_arm(joints), None, device)

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.arm.joint_names

    @property
    def dof(self) -> int:
        return self.arm.dof

    def fk(self, q: Any) -> tuple[np.ndarray, np.ndarray]:
        """``(xyz (N, 3) metres, quat (N, 4) x, y, z, w)`` of joints ``q (N, dof)`` by the true kinematics;
        of an arm known only by measurement (a measured or residual model's), the model's own pose (a
        residual's prior and its correction), as its solves without a plant see it."""
        qt = torch.from_numpy(joint_rows(q, self.arm.dof, "q"))  # NaN, None, wrong rank: DcmikError
        if not self.arm.has_kinematics and self.model is not None:
            return pose9_to_metres(self.arm, ModelPoses(self.model)(qt).numpy())
        with torch.no_grad():
            return pose9_to_metres(self.arm, self.arm.forward_kinematics(qt).numpy())

    def jacobian(self, q: Any) -> np.ndarray:
        """The geometric Jacobian ``(N, 6, dof)`` of the end effector (the tool frame, with a tool) at
        joints ``q (N, dof)`` (or ``(dof,)``): rows 0-2 the linear velocity (metres per radian, or per
        metre of a prismatic joint; arm lengths for chains), rows 3-5 the angular velocity (radians per
        joint unit), both in the base frame, from the arm's true kinematics
        (:func:`~dcmik_cli.solving.starts.velocity_jacobian` in metres). An arm known only by measurement has none.
        """
        if not self.arm.has_kinematics:
            raise DcmikError(f"{self.arm.name} is known only by measurement: it has no Jacobian")
        qt = torch.as_tensor(np.asarray(q, dtype=np.float64))
        if qt.ndim == 1:
            qt = qt[None]
        if qt.ndim != 2 or qt.shape[1] != self.dof:
            raise DcmikError(f"q must be (N, {self.dof}) joint values, got shape {tuple(qt.shape)}")
        with torch.no_grad():
            J = velocity_jacobian(self.arm, qt)
        J[:, :3] *= self.arm.scale
        return J.numpy()

    def solve(
        self,
        poses: Any,
        *,
        method: str | None = None,
        position_only: bool | None = None,
        restarts: int = USER_RESTARTS,
        iterations: int | None = None,
        seed: int = 0,
        start: Any = None,
        pos_tol_m: float | None = None,
        plant: Callable[[np.ndarray], Any] | None = None,
        **options: Any,
    ) -> IKSolution:
        """Solve ``poses`` (``(N, 3)`` or ``(N, 7)``, see the module docstring) in one batch.

        ``plant``: the real arm, a callable of the ``--plant FILE.py:FUNCTION`` kind — joints ``(B, dof)``
        float64 → ``(B, 7)`` x, y, z (metres), qx, qy, qz, qw or ``(B, 4, 4)`` — called batched; success is
        judged on its poses, the answers' ``xyz``/``quat`` are its measurements, and ``plant_policy``
        (default ``"model-first"``: search on the model, move the plant only to its answers, at most
        ``max_moves`` times; docs/design.md §6.6) and ``max_moves`` are options like the others.
        ``result.plant_queries`` counts its rows per pose, ``result.out_of_moves`` the poses still off.

        ``method``: any registered solver, ``gradient`` | ``lm`` | ``exact`` | ``fd`` (default ``gradient``
        with a model, else ``exact``; a method without a model, ``fd`` say, measures the arm's own
        kinematics). The settings are resolved as the command line resolves them
        (:mod:`dcmik_cli.application.service`). ``position_only`` defaults to ``True`` for 3-wide poses (a
        7-wide pose's quaternion is then ignored). ``start``: joints ``(dof,)`` or ``(N, dof)``, or a
        solution file of any format, within the limits (default :func:`~dcmik_cli.solving.starts.default_start`).
        A target beyond the reach warns (:class:`ReachWarning`); one ten reaches away raises.
        ``pos_tol_m``: the success tolerance in metres (arm lengths for chains; default 1 mm, or
        ``pos_tol`` in arm lengths).
        ``restarts``: 3 by default, lazy (``lazy_restarts=False`` runs them from the first iteration).
        Other keywords are :class:`~dcmik_cli.solving.solvers.SolveConfig` fields (``eta``, ``lock``,
        ``rot_tol``...).
        """
        if plant is None:
            fast = self._fast_solve(poses, method, position_only, restarts, iterations, seed, start, pos_tol_m, options)
            if fast is not None:
                return fast
        return self._reference_solve(
            poses,
            plant=plant,
            method=method,
            position_only=position_only,
            restarts=restarts,
            iterations=iterations,
            seed=seed,
            start=start,
            pos_tol_m=pos_tol_m,
            **options,
        )

    def _with_plant(self, plant: Callable[[np.ndarray], Any]) -> Rig:
        """This IK's rig with ``plant`` (a callable, see :meth:`solve`) as the arm that measures poses."""
        if not callable(plant):
            raise DcmikError(f"plant must be a callable of joints (B, {self.dof}) -> poses (B, 7), got {plant!r}")
        from dcmik_cli.solving import tool as tools

        name = getattr(plant, "__qualname__", None) or type(plant).__name__
        source: Any = CallablePlant(plant, name, self._rig.arm)
        if self.tool is not None:  # the callable measures the end link: its poses become the tool's
            source = tools.ToolSource(source, self.tool, self.arm.scale)
        return dataclasses.replace(self._rig, plant=source, plant_spec=f"python:{name}")

    def _settings(
        self, method: str | None, restarts: int, iterations: int | None, seed: int, options: dict[str, Any]
    ) -> dict[str, Any]:
        if method is None:
            method = "exact" if self._rig.model is None else "gradient"
        settings: dict[str, Any] = {
            "method": method,
            "restarts": restarts,
            "lazy_restarts": USER_LAZY_RESTARTS,
            "seed": seed,
            **options,
        }
        if iterations is not None:
            settings["iterations"] = iterations
        return settings

    def _fast_solve(
        self,
        poses: Any,
        method: str | None,
        position_only: bool | None,
        restarts: int,
        iterations: int | None,
        seed: int,
        start: Any,
        pos_tol_m: float | None,
        options: dict[str, Any],
    ) -> IKSolution | None:
        """The per-call path: the settings' fixed work done once per :class:`IK`
        (:func:`~dcmik_cli.application.percall.fast_solver`), then one compiled call that also runs every check
        of the reference path; ``None`` where that path must run (another method, many poses, a start
        file, anything a check would refuse or warn about: the reference path then says it)."""
        try:
            p = np.asarray(poses, dtype=np.float64)
            # an array first: os.PathLike's isinstance (an ABC's) costs a microsecond a call
            named = type(start) is not np.ndarray and isinstance(start, (str, os.PathLike))
            q0 = None if start is None or named else np.asarray(start, dtype=np.float64)
        except (TypeError, ValueError, OverflowError):
            return None
        shape = (1, *p.shape) if p.ndim == 1 else p.shape  # one pose stays 1-D: the call copies it in as a row
        if len(shape) != 2 or shape[1] not in (3, 7) or not 0 < shape[0] <= FAST_ROWS:
            return None
        only = shape[1] == 3 if position_only is None else bool(position_only)
        if start is not None and (q0 is None or not 1 <= q0.ndim <= 2 or q0.shape[-1] != self.arm.dof):
            return None
        if q0 is not None and q0.ndim == 2 and len(q0) not in (1, shape[0]):  # the reference path refuses it
            return None
        if (not only and shape[1] == 3) or (_joined() and distributed.world_size() > 1):
            return None
        # with the values' types: 1 and 1.0 (or True) hash alike, and SolveConfig refuses a float seed; the
        # options in the order given (another order: another entry for the same settings)
        values = (method, restarts, iterations, seed, pos_tol_m, *options.values())
        key = (only, tuple(options), values, tuple(map(type, values)))
        try:
            plan = self._plans[key]
        except TypeError:  # an unhashable option (a list of locked joints): the reference path
            return None
        except KeyError:
            plan = self._plan(key, method, only, restarts, iterations, seed, pos_tol_m, options)
        if plan is None:
            return None
        run = getattr(plan, "run", None)  # a MetresSolve's: its answer made when a field is first read
        if run is None:
            done = plan(p, q0)  # copied into the call's buffer: any strides
            return None if done is None else self._solution(done, only, plan.config)
        ran = run(p, q0)
        if ran is None:
            return None
        lay, v, t0 = ran
        t1 = time.perf_counter()
        return IKSolution._later(lay.q(v), lambda: self._solution(lay.answer(v, t0, t1), only, plan.config).__dict__)

    def _solution(
        self, done: tuple[SolveResult, np.ndarray, np.ndarray], only: bool, config: SolveConfig
    ) -> IKSolution:
        """The solution of a per-call answer ``(result, xyzquat, targets)`` of ``config``."""
        result, xyzquat, pose9 = done
        rig, device = self._rig, self.device

        def meta() -> dict[str, Any]:
            goal = Targets(pose=pose9, position_only=np.full(len(pose9), only), source="poses")
            extra = {"device": str(device), "processes": 1, "sequential": False, "plant_target_queries": 0}
            return solution_metadata(rig, config, result, goal, "kinematics", extra)

        return IKSolution._of(
            {
                "q": result.q,
                "converged": result.converged,
                "pos_err_m": result.pos_err * self.arm.scale,
                "rot_err": result.rot_err,
                "xyz": xyzquat[:, :3],
                "quat": xyzquat[:, 3:],
                "iterations": result.iterations,
                "joint_names": self.arm.joint_names,
                "position_only": only,
                "result": result,
                "_meta": meta,
            }
        )

    def _plan(
        self,
        key: Any,
        method: str | None,
        only: bool,
        restarts: int,
        iterations: int | None,
        seed: int,
        pos_tol_m: float | None,
        options: dict[str, Any],
    ) -> Any:
        settings = self._settings(method, restarts, iterations, seed, options)
        lock, pos_tol = settings.pop("lock", None), settings.pop("pos_tol", None)  # resolved as the request does
        try:
            config = SolveConfig(**settings)
        except (TypeError, DcmikError):  # the reference path says what is wrong
            plan = None
        else:
            plan = fast_solver(self._rig, config, only, lock, (pos_tol, pos_tol_m), self.device, FAST_ROWS)
        if len(self._plans) >= _PLANS:
            self._plans.pop(next(iter(self._plans)))
        self._plans[key] = plan
        return plan

    def _reference_solve(
        self,
        poses: Any,
        *,
        method: str | None = None,
        position_only: bool | None = None,
        restarts: int = USER_RESTARTS,
        iterations: int | None = None,
        seed: int = 0,
        start: Any = None,
        pos_tol_m: float | None = None,
        plant: Callable[[np.ndarray], Any] | None = None,
        **options: Any,
    ) -> IKSolution:
        """:meth:`solve` through the application layer (:func:`~dcmik_cli.application.service.run_solve`), as
        the command line solves: every method, any number of poses, start files, torchrun."""
        p = _poses(poses)
        if position_only is None:
            position_only = p.shape[1] == 3
        if not position_only and p.shape[1] == 3:
            raise DcmikError("poses of 3 numbers have no orientation; give x, y, z, qx, qy, qz, qw or position_only")
        pose9, _ = poses_from_metres(self.arm, p[:, :3], None if p.shape[1] == 3 else p[:, 3:], "poses")
        settings = self._settings(method, restarts, iterations, seed, options)
        lock, pos_tol = settings.pop("lock", None), settings.pop("pos_tol", None)  # resolved by the request
        try:
            config = SolveConfig(**settings)
        except TypeError as exc:
            raise DcmikError(f"unknown solve option: {exc}") from None
        targets = Targets(pose=pose9, position_only=np.full(len(pose9), bool(position_only)), source="poses")
        request = SolveRequest(config, targets, start=start, lock=lock, pos_tol_m=pos_tol_m, pos_tol=pos_tol)
        rig = self._rig if plant is None else self._with_plant(plant)
        outcome = run_solve(rig, request, self.device)
        assert outcome is not None  # one process
        result = outcome.result
        xyz, quat = pose9_to_metres(self.arm, result.pose)
        return IKSolution(
            q=result.q,
            converged=result.converged,
            pos_err_m=result.pos_err * self.arm.scale,
            rot_err=result.rot_err,
            xyz=xyz,
            quat=quat,
            iterations=result.iterations,
            joint_names=self.arm.joint_names,
            position_only=bool(position_only),
            result=result,
            _meta=lambda: outcome.meta,
        )
