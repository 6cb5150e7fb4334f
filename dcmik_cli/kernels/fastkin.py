"""Serial-chain kinematics and the exact solver's loop, compiled once per machine (``fastkin.cpp``).

An arm that can describe itself as a serial chain (:meth:`~dcmik_cli.geometry.arms.base.Arm.serial_chain`:
the chain and URDF arms) gets its forward kinematics, its geometric Jacobian and the exact solve from
here where it can, and from its own pure-torch code otherwise: the same equations and the same results
to rounding (tests/test_fastkin.py, against the pure-torch code, PyBullet and finite differences).
Torch spends hundreds of dispatched operators on a row's few dozen flops; a compiled row costs
microseconds, so one target's whole exact solve costs about as much as its Python call.

Built like :mod:`dcmik_cli.kernels.fastcell` (``make setup`` builds both, torch's extension builder caches
them). Pure torch runs instead on CUDA tensors, on other dtypes than float64, where autograd needs
the graph, without a compiler, or with ``DCMIK_FASTKIN=0`` in the environment.

The same source is built a second time as a plain shared library, without torch's headers
(:func:`plain_library`: ``-DDCMIK_PLAIN``, the system C++ compiler, the extension's flags, cached under
``DCMIK_CACHE_DIR`` or ``~/.cache/dcmik`` by the hash of the flags and of every file it reads), with
``dcmik_model.cpp`` beside it: its ``extern "C"`` functions (``dcmik.h``: the exact and lm solves of
9-vectors and of poses in metres, the kinematics, the pose conversion, and the model files of ``dcmik
export``) on numpy buffers, through :mod:`ctypes`, so that an exact solve without a model or a plant never
imports torch ('s start-up; :func:`dcmik_cli.solving.solvers.fast_exact.plain_kernel`), and for C programs
(``examples/solve_one.c``). Where it cannot be built, or with ``DCMIK_FASTKIN_PLAIN=0`` (or
``DCMIK_FASTKIN=0``), everything takes the extension as before.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dcmik_cli.lazytorch import torch

if TYPE_CHECKING:
    from torch import Tensor

SOURCE = Path(__file__).with_name("fastkin.cpp")
# what fastkin.cpp includes from beside it: the gated cells' kernels (fastcell.cpp's too) and the C header
INCLUDES = (SOURCE.with_name("gated_kernels.h"), SOURCE.with_name("dcmik.h"))
MODEL_SOURCE = SOURCE.with_name("dcmik_model.cpp")  # dcmik.h's model files (the plain library only)
PLAIN_SOURCES = (SOURCE, MODEL_SOURCE)  # compiled into the plain library
# torch's extension builder compiles with -fPIC -std=c++20 and the flags it is given (extension_flags):
# the plain build takes the same, so that the code they share rounds alike (tests/test_fastkin.py reads
# the extension's build file to hold them equal)
PLAIN_FLAGS = ["-DDCMIK_PLAIN", "-fPIC", "-std=c++20"]
_state: dict[str, Any] = {}
SOLVE_FUNCTIONS = (
    "dcmik_exact_solve_nine",
    "dcmik_lm_solve_nine",
    "dcmik_lm_solve_metres",
    "dcmik_gradient_solve_nine",
)
MODEL_FUNCTIONS = ("dcmik_model_open", "dcmik_model_dof", "dcmik_model_solve", "dcmik_model_close")  # C's, dcmik.h
PLAIN_FUNCTIONS = (*SOLVE_FUNCTIONS, "dcmik_fk_jac", "dcmik_pose_to_xyzquat", *MODEL_FUNCTIONS)  # _load_plain binds

_P, _I = ctypes.c_void_p, ctypes.c_int64


class SolveArgs(ctypes.Structure):
    """``dcmik.h``'s ``DcmikSolveArgs``, field for field: the one argument (by reference) of the solves'
    C entry points (``dcmik_exact_solve_nine``, ``dcmik_exact_solve_metres``, ``dcmik_lm_solve_metres``,
    ``dcmik_lm_solve_nine``).
    Addresses are the arrays' ``.ctypes.data``: the caller keeps the arrays alive through the call."""

    _fields_ = [
        ("chain", _P), ("dof", _I), ("targets", _P), ("N", _I), ("W", _I), ("b", _P), ("R", _I),
        ("lo", _P), ("hi", _P), ("free", _P), ("weights", _P), ("gains", _P), ("f", _P), ("n", _P),
        ("turns", _P), ("c", _P), ("first", _I), ("threads", _I),
        ("fb", _P), ("nb", _P), ("tb", _P), ("tlen", _I), ("net", _P), ("dims", _P), ("keys", _P),
    ]  # fmt: skip


def bind_solve(function: Any) -> Any:
    """``function`` (a solve's C entry point) typed: ``int64 (const SolveArgs*)``."""
    function.restype = ctypes.c_int64
    function.argtypes = [ctypes.POINTER(SolveArgs)]
    return function


def enabled() -> bool:
    """Whether the environment allows the compiled kernels (``DCMIK_FASTKIN=0`` turns them off)."""
    return os.environ.get("DCMIK_FASTKIN", "1") != "0"


def ops() -> Any | None:
    """``torch.ops.dcmik_fastkin`` (``fk``, ``fk_jac``, ``exact_solve``), built on first use, or ``None``
    where they cannot be had (:func:`build_error` says why). Tried once per process."""
    if not enabled():
        return None
    if "ops" not in _state:
        _state["ops"] = None
        try:
            from dcmik_cli.kernels import fastcell

            _state["library"] = fastcell.load_extension("dcmik_fastkin", SOURCE, extension_flags(), INCLUDES)
            _state["ops"] = torch.ops.dcmik_fastkin
        except Exception as exc:  # no compiler, no headers, a failed build: pure torch remains
            text = str(exc).strip()
            _state["error"] = f"{type(exc).__name__}: {text.splitlines()[-1] if text else ''}"
    return _state["ops"]


def extension_flags() -> list[str]:
    """The flags the torch extension is built with beside torch's own: optimised, for this machine's CPU."""
    from dcmik_cli.kernels.fastcell import cpu_flags

    return ["-O3", *cpu_flags()]


def plain_flags() -> list[str]:
    """The plain library's compile flags: the extension's whole command line's (``PLAIN_FLAGS``), without torch."""
    return [*PLAIN_FLAGS, *extension_flags()]


def c_function(name: str) -> Any | None:
    """The library's plain C function ``name`` (``fastkin.cpp``'s ``extern "C"``), for :mod:`ctypes`:
    a call without torch's dispatcher and tensors, for the API's per-call path; ``None`` without the
    compiled kernels."""
    if ops() is None:
        return None
    if "cdll" not in _state:
        import ctypes

        _state["cdll"] = ctypes.CDLL(str(_state["library"]))
    return getattr(_state["cdll"], name)


def build_error() -> str | None:
    """Why :func:`ops` is ``None`` after it was tried (``None`` if it built or was not tried)."""
    return _state.get("error")


def plain_enabled() -> bool:
    """Whether the environment allows the plain library (``DCMIK_FASTKIN_PLAIN=0`` or ``DCMIK_FASTKIN=0``
    turn it off: the exact solve then loads torch and its extension, as before the library existed)."""
    return enabled() and os.environ.get("DCMIK_FASTKIN_PLAIN", "1") != "0"


def plain_folder() -> Path:
    """Where the plain library is built: ``DCMIK_CACHE_DIR``, else ``$XDG_CACHE_HOME/dcmik`` (``~/.cache/dcmik``)."""
    root = os.environ.get("DCMIK_CACHE_DIR")
    if not root:
        root = os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "dcmik")
    text = b"".join(path.read_bytes() for path in (*PLAIN_SOURCES, *INCLUDES))  # every file the build reads
    tag = hashlib.sha256(text + " ".join(plain_flags()).encode()).hexdigest()[:12]
    return Path(root) / f"dcmik_fastkin_plain_{tag}"


def plain_library() -> Any | None:
    """The plain library (:mod:`ctypes`), built on first use (``make setup`` builds it), or ``None`` where
    it cannot be had (:func:`plain_error` says why). Tried once per process."""
    if not plain_enabled():
        return None
    if "plain" not in _state:
        _state["plain"] = None
        try:
            _state["plain"] = _load_plain()
        except Exception as exc:  # no compiler, a failed build: the extension's path remains
            text = str(exc).strip()
            _state["plain_error"] = f"{type(exc).__name__}: {text.splitlines()[-1] if text else ''}"
    return _state["plain"]


def _load_plain() -> Any:
    """Open the cached plain library where it is the one built there (:func:`dcmik_cli.kernels.cache.trusted`:
    the marker's sha256, checked before ``dlopen``, which dies of SIGBUS on a truncated file and of SIGSEGV
    on damaged code), else build it again and open the new build."""
    import ctypes

    from dcmik_cli.kernels import cache as kernelcache
    from dcmik_cli.kernels.fastcell import build_lock

    folder = plain_folder()
    library, done = folder / "libdcmik_fastkin.so", folder / kernelcache.MARKER
    lib = None
    if kernelcache.trusted(library, done):
        try:
            lib = ctypes.CDLL(str(library))
            if not all(hasattr(lib, name) for name in PLAIN_FUNCTIONS):
                raise OSError(f"{library} lacks the plain library's functions")
        except OSError:  # deleted since: built again below
            lib = None
    if lib is None:
        with build_lock(folder):
            if not kernelcache.trusted(library, done):  # not built meanwhile
                done.unlink(missing_ok=True)
                compiler = os.environ.get("CXX") or shutil.which("c++") or "c++"  # as torch's builder
                partial = folder / "libdcmik_fastkin.so.partial"
                command = [
                    compiler,
                    *plain_flags(),
                    "-shared",
                    "-pthread",
                    *map(str, PLAIN_SOURCES),
                    "-o",
                    str(partial),
                ]
                run = subprocess.run(command, capture_output=True, text=True, timeout=600)
                if run.returncode != 0:
                    raise RuntimeError((run.stderr or run.stdout or f"{compiler} failed").strip()[-500:])
                # loaded by the new name: a bad library dlopened at `library` would be handed back again
                lib = ctypes.CDLL(str(partial))
                if not all(hasattr(lib, name) for name in PLAIN_FUNCTIONS):
                    raise RuntimeError(f"{compiler} built a library without the plain library's functions")
                partial.replace(library)  # whole or not at all: a killed build leaves only the partial file
                kernelcache.write_marker(done, folder.name, library)  # what a later load checks it against
        if lib is None:  # built meanwhile by another process
            lib = ctypes.CDLL(str(library))
    i64, ptr, f64 = ctypes.c_int64, ctypes.c_void_p, ctypes.c_double
    for name in SOLVE_FUNCTIONS:
        bind_solve(getattr(lib, name))
    lib.dcmik_fk_jac.restype = None
    lib.dcmik_fk_jac.argtypes = [ptr, i64, ptr, i64, ptr, ptr]
    lib.dcmik_pose_to_xyzquat.restype = None
    lib.dcmik_pose_to_xyzquat.argtypes = [ptr, i64, f64, f64, ptr]
    lib.dcmik_model_open.restype = ptr
    lib.dcmik_model_open.argtypes = [ctypes.c_char_p, ctypes.c_char_p, ctypes.c_size_t]
    lib.dcmik_model_dof.restype = i64
    lib.dcmik_model_dof.argtypes = [ptr]
    lib.dcmik_model_solve.restype = i64
    lib.dcmik_model_solve.argtypes = [ptr, ptr, ptr, ptr, ptr, ptr, ptr]
    lib.dcmik_model_close.restype = None
    lib.dcmik_model_close.argtypes = [ptr]
    return lib


def plain_error() -> str | None:
    """Why :func:`plain_library` is ``None`` after it was tried (``None`` if it loaded or was not tried)."""
    return _state.get("plain_error")


@functools.lru_cache(maxsize=64)
def chain_array(arm: Any) -> np.ndarray | None:
    """The arm's serial chain as a C-contiguous float64 array (:func:`chain_tensor`'s numbers), or ``None``."""
    chain = arm.serial_chain()
    return None if chain is None else np.ascontiguousarray(chain, dtype=np.float64)


def plain_fk_jac(arm: Any, q: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """:func:`fk_jac` of ``q (B, dof)`` on numpy arrays through the plain library, or ``None`` without it
    (or for an arm without a serial chain)."""
    lib, chain = plain_library(), chain_array(arm)
    if lib is None or chain is None:
        return None
    q = np.ascontiguousarray(q, dtype=np.float64)
    B, dof = q.shape
    pose, J = np.empty((B, 9)), np.empty((B, 9, dof))
    lib.dcmik_fk_jac(chain.ctypes.data, dof, q.ctypes.data, B, pose.ctypes.data, J.ctypes.data)
    return pose, J


def plain_fk(arm: Any, q: np.ndarray) -> np.ndarray | None:
    """:func:`fk` of ``q (B, dof)`` (the pose alone) on numpy arrays through the plain library, or ``None``
    without it (or for an arm without a serial chain): the same rows as the extension's ``fk``."""
    lib, chain = plain_library(), chain_array(arm)
    if lib is None or chain is None:
        return None
    q = np.ascontiguousarray(q, dtype=np.float64)
    pose = np.empty((len(q), 9))
    lib.dcmik_fk_jac(chain.ctypes.data, q.shape[1], q.ctypes.data, len(q), pose.ctypes.data, None)
    return pose


@functools.lru_cache(maxsize=64)
def chain_tensor(arm: Any) -> Tensor | None:
    """The arm's serial chain as the kernels take it, ``(dof + 1, 16)`` float64 (``fastkin.cpp``), made
    once per arm (arms are frozen and hashable); ``None`` for an arm without one."""
    chain = chain_array(arm)
    return None if chain is None else torch.from_numpy(chain)


def usable(arm: Any, q: Tensor) -> Tensor | None:
    """The chain tensor where the compiled kernels may compute ``q``'s kinematics, else ``None``: CPU
    float64 without a graph to build."""
    if q.dtype != torch.float64 or q.device.type != "cpu" or (q.requires_grad and torch.is_grad_enabled()):
        return None
    if q.shape[-1] == 0 or ops() is None:
        return None
    return chain_tensor(arm)


def fk(arm: Any, q: Tensor) -> Tensor | None:
    """The 9-vector pose ``(..., 9)`` of ``q (..., dof)``, or ``None`` where pure torch must do it."""
    chain = usable(arm, q)
    return None if chain is None else ops().fk(q, chain)


def fk_jac(arm: Any, q: Tensor) -> tuple[Tensor, Tensor] | None:
    """``(pose (B, 9), J (B, 9, dof))`` of ``q (B, dof)``, or ``None`` where pure torch must do it."""
    chain = usable(arm, q) if q.ndim == 2 else None
    return None if chain is None else ops().fk_jac(q, chain)


def pose_to_xyzquat(pose: np.ndarray, scale: float, half_turn_w: float) -> np.ndarray | None:
    """``(N, 7)`` metres and x, y, z, w quaternions of 9-vectors (:func:`dcmik_cli.geometry.units.pose9_to_metres`),
    or ``None`` without the compiled kernels (the plain library's where it loads, no torch needed)."""
    lib = plain_library()
    if lib is not None:
        a = np.ascontiguousarray(pose, dtype=np.float64)
        out = np.empty((len(a), 7))
        lib.dcmik_pose_to_xyzquat(a.ctypes.data, len(a), float(scale), float(half_turn_w), out.ctypes.data)
        return out
    kernels = ops()
    if kernels is None:
        return None
    return kernels.pose_to_xyzquat(
        torch.from_numpy(np.ascontiguousarray(pose)), float(scale), float(half_turn_w)
    ).numpy()


def chain_from_transforms(
    T_prev: np.ndarray, axes: np.ndarray, prismatic: np.ndarray, T_tail: np.ndarray, scale: float
) -> np.ndarray:
    """Pack a serial chain: ``T_prev (dof, 4, 4)`` each movable joint's constant transform from the
    previous joint's moving frame, ``axes (dof, 3)`` in the joint's frame, ``prismatic (dof,)`` bool,
    ``T_tail (4, 4)`` the last joint's frame to the end effector, ``scale`` the arm length."""
    dof = len(axes)
    out = np.zeros((dof + 1, 16))
    out[:dof, :9] = np.asarray(T_prev)[:, :3, :3].reshape(dof, 9)
    out[:dof, 9:12] = np.asarray(T_prev)[:, :3, 3]
    out[:dof, 12:15] = axes
    out[:dof, 15] = np.asarray(prismatic, dtype=np.float64)
    out[dof, :9] = np.asarray(T_tail)[:3, :3].reshape(9)
    out[dof, 9:12] = np.asarray(T_tail)[:3, 3]
    out[dof, 12] = scale
    return out


if __name__ == "__main__":  # `python -m dcmik_cli.kernels.fastkin`: build both now (make setup), say what happened
    print("dcmik fastkin:", "built" if ops() is not None else f"unavailable ({build_error() or 'DCMIK_FASTKIN=0'})")
    plain = plain_library() is not None
    print("dcmik fastkin plain:", "built" if plain else f"unavailable ({plain_error() or 'DCMIK_FASTKIN_PLAIN=0'})")
