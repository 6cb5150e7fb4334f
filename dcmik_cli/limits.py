"""Bounds on what a file or a flag may ask dcmik to allocate, and checks of joint limits.

Contract:

- :func:`check_size` refuses a count (a flag such as ``--restarts``, or a field read from a file such
  as a checkpoint's ``blocks``) that is not an integer in ``[minimum, maximum]``. The ``MAX_*``
  constants are sanity bounds far above any real arm or network (the paper's largest arm has 40
  joints, its network 24 blocks of 3 cells); they only stop absurd values before any allocation.
- :func:`check_memory` refuses work whose estimated size cannot fit in the memory available now
  (``MemAvailable`` of ``/proc/meminfo``, bounded by the cgroup's ``memory.max`` and by the address
  space left under ``ulimit -v``; on CUDA the free device memory). ``DCMIK_MEMORY_LIMIT`` (bytes,
  or with a ``K``/``M``/``G`` suffix) caps that figure further, for a shared machine or a test.
- :func:`check_arm_limits` refuses joint limits that are not finite, exceed ``MAX_LIMIT`` in size, or
  have ``lower > upper`` (:func:`dcmik_cli.geometry.arms.check_arm_json` checks a raw ``ARM`` object with them).

Every refusal is a :class:`DcmikError` whose message names the flag or field, so the CLI prints one
line and exits with status 2.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from dcmik_cli.errors import DcmikError, ref

MAX_JOINTS = 10_000  # joints of an arm (a chain's universal joints, a URDF's movable joints)
MAX_DOF = 3 * MAX_JOINTS
MAX_BLOCKS = 10_000  # blocks per hidden layer
MAX_CELLS = 1_000  # cells per block
MAX_WIDTH = 100_000  # units per layer of a feed-forward model
MAX_DEPTH = 100  # hidden layers of a feed-forward model
MAX_STEP_WIDTH = 3  # joint values per recurrent step: a universal joint's 3, the widest of any arm kind
MAX_LIMIT = 1e6  # |joint limit| in rad or m: a larger value is a corrupt file, not an arm
# |position| in metres (arm lengths for chains and inside the 9-vector): squared errors of 1e308 overflow,
# and no arm reaches a thousand kilometres
MAX_COORDINATE = 1e6
MAX_URDF_CHARS = 50_000_000  # URDF text stored in an artefact's metadata
MEMORY_ENV = "DCMIK_MEMORY_LIMIT"
SMALL_NEED = 16 * 2**20  # bytes: check_memory takes a need below this as granted


def check_size(name: str, value: Any, maximum: int, minimum: int = 1) -> int:
    """``value`` as an ``int`` in ``[minimum, maximum]``; ``name`` is the flag or field it came from.

    Booleans, floats with a fraction, strings and anything else that is not an integer are refused.
    """
    if isinstance(value, bool) or not isinstance(value, int):
        if isinstance(value, float) and math.isfinite(value) and value == int(value):
            value = int(value)
        else:
            raise DcmikError(f"{name} must be an integer, got {value!r}")
    if value < minimum:
        raise DcmikError(f"{name} must be at least {minimum:,}, got {value:,}")
    if value > maximum:
        raise DcmikError(f"{name} is {value:,}, more than the {maximum:,} dcmik accepts")
    return value


def _parse_bytes(text: str) -> int:
    units = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}
    s = text.strip().upper().removesuffix("B").removesuffix("I")
    factor = units.get(s[-1:], 1)
    number = s[:-1] if s[-1:] in units else s
    try:
        value = float(number) * factor
    except ValueError:
        raise DcmikError(f"{MEMORY_ENV}={text!r} is not a size in bytes (e.g. 4000000000 or 4G)") from None
    if not math.isfinite(value) or value <= 0:
        raise DcmikError(f"{MEMORY_ENV}={text!r} must be a positive size")
    return int(value)


def _cgroup_free() -> int | None:
    """Bytes left under the cgroup (v2, then v1) memory limit, or ``None`` where there is none."""
    for limit_file, usage_file in (
        ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
        ("/sys/fs/cgroup/memory/memory.limit_in_bytes", "/sys/fs/cgroup/memory/memory.usage_in_bytes"),
    ):
        try:
            limit = Path(limit_file).read_text().strip()
            usage = Path(usage_file).read_text().strip()
        except OSError:
            continue
        if limit == "max" or not limit.isdigit() or not usage.isdigit() or int(limit) >= 1 << 60:
            return None
        return max(0, int(limit) - int(usage))
    return None


def _address_space_free() -> int | None:
    """Bytes of address space left under ``ulimit -v`` (``RLIMIT_AS``: the soft limit less this
    process's ``VmSize``), or ``None`` where there is no limit. An allocation beyond it fails however
    much RAM is free (torch's allocator then raises its own traceback)."""
    try:
        import resource

        soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    except (ImportError, OSError, ValueError):
        return None
    if soft == resource.RLIM_INFINITY or soft < 0:
        return None
    used = 0
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmSize:"):
                used = int(line.split()[1]) * 1024
                break
    except (OSError, ValueError, IndexError):
        used = 0
    return max(0, int(soft) - used)


def available_memory(device: Any = None) -> int:
    """Bytes of memory free for new allocations now: host RAM, or the free memory of a CUDA device."""
    free: int | None = None
    if device is not None and str(getattr(device, "type", device)).startswith("cuda"):
        import torch

        free = int(torch.cuda.mem_get_info(device)[0])
    else:
        try:
            for line in Path("/proc/meminfo").read_text().splitlines():
                if line.startswith("MemAvailable:"):
                    free = int(line.split()[1]) * 1024
                    break
        except (OSError, ValueError, IndexError):
            free = None
        if free is None:
            try:
                free = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
            except (ValueError, OSError, AttributeError):
                free = 1 << 62  # no way to know: do not refuse
        cgroup = _cgroup_free()
        if cgroup is not None:
            free = min(free, cgroup)
        address_space = _address_space_free()
        if address_space is not None:
            free = min(free, address_space)
    cap = os.environ.get(MEMORY_ENV)
    if cap:
        free = min(free, _parse_bytes(cap))
    return free


def _human(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB", "PB"):
        if abs(n) < 1000 or unit == "PB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    raise AssertionError("unreachable")


def check_memory(bytes_needed: float, what: str, device: Any = None) -> None:
    """Refuse work that needs about ``bytes_needed`` bytes when less is available.

    ``what`` names the cause as the user wrote it, e.g. ``"--random 1000000000"`` or ``"the 20,000,000
    rows of targets.parquet"``; the message reads "<what> needs about X of memory, but only Y is free".
    """
    if not math.isfinite(bytes_needed) or bytes_needed < 0:
        raise DcmikError(f"{what} needs an unbounded amount of memory")
    if bytes_needed < SMALL_NEED and not os.environ.get(MEMORY_ENV):
        return  # not worth reading /proc and the cgroup for (a solve of one target calls this)
    free = available_memory(device)
    if bytes_needed > free:
        where = "on the GPU" if device is not None and "cuda" in str(device) else "in memory"
        raise DcmikError(f"{what} needs about {_human(bytes_needed)} {where}, but only {_human(free)} is free")


def check_arm_limits(lower: Sequence[Any], upper: Sequence[Any], what: str) -> None:
    """Refuse joint limits that are not numbers, not finite, larger than ``MAX_LIMIT`` or with
    ``lower > upper``; ``what`` names where they came from (a file, a URDF)."""
    if len(lower) != len(upper):
        raise DcmikError(f"{what}: {len(lower)} lower but {len(upper)} upper joint limits")
    for i, (lo, hi) in enumerate(zip(lower, upper, strict=True)):
        for side, v in (("lower", lo), ("upper", hi)):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise DcmikError(f"{what}: {side} limit of joint {i} is not a number ({v!r})")
            if not math.isfinite(v):
                raise DcmikError(f"{what}: {side} limit of joint {i} is {v}; limits must be finite")
            if abs(v) > MAX_LIMIT:
                raise DcmikError(f"{what}: {side} limit of joint {i} is {v:g}, beyond ±{MAX_LIMIT:g}")
        if lo > hi:
            raise DcmikError(f"{what}: joint {i} has lower limit {lo:g} above its upper limit {hi:g}")


def check_device(device: Any, what: str = "device") -> Any:
    """``device`` (a name such as ``"cpu"``/``"cuda:0"``, or a ``torch.device``) as a ``torch.device``
    dcmik can run on; anything else — ``"tpu"``, a CUDA device on a machine without one, a number — is
    a :class:`DcmikError` naming ``what``, not torch's own ``RuntimeError``. ``"cpu"`` stays the name where
    torch is not loaded (an exported model's solve needs none: its import alone costs seconds)."""
    from dcmik_cli.lazytorch import loaded

    if isinstance(device, str) and device == "cpu" and not loaded():
        return device
    import torch

    if not isinstance(device, (str, torch.device)):
        raise DcmikError(f"{what} must be 'cpu' or 'cuda[:N]', got {type(device).__name__}")
    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError):
        raise DcmikError(f"unknown {what} {str(device)!r}; use 'cpu' or 'cuda[:N]'") from None
    if dev.type not in ("cpu", "cuda"):
        raise DcmikError(f"unsupported {what} {str(device)!r}; use 'cpu' or 'cuda[:N]'")
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise DcmikError(f"{what} {str(device)!r} asked for, but no CUDA device is available")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise DcmikError(f"{what} {str(device)!r}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return dev


LIMIT_TOL = 0.05  # a measured joint value may pass the prior's limit by this share of its range (or 0.01)
REACH_TOL = 0.2  # a measured point may lie this share beyond the prior's reach (a calibration's drift)
UNIT_HINT = {"rad": "radians expected, not degrees", "m": "metres expected, not millimetres"}


def check_fits(cols: Any, limits: tuple, reach: float, pose: Any, scale: float, what: str) -> None:
    """The checks of :func:`check_data_fits_prior`: ``cols`` ``(N, dof)`` in the prior's joint order
    against ``limits`` (names, lower, upper, bounded, units), the measured points ``pose[:, :3]`` (times
    ``scale`` m) against ``reach`` m."""
    import numpy as np

    names, lo, hi, bounded, units = limits
    slack = np.maximum(LIMIT_TOL * (hi - lo), 0.01)
    outside = ((cols < (lo - slack)) | (cols > (hi + slack))) & bounded
    if outside.any():
        i, j = (int(v[0]) for v in np.nonzero(outside))
        hint = UNIT_HINT.get(units[j], f"{units[j]} expected")
        raise DcmikError(
            f"{what}: joint {names[j]} is {cols[i, j]:g} in row {i} ({int(outside.any(axis=1).sum())} "
            f"rows), outside {ref('prior')}'s limits [{lo[j]:g}, {hi[j]:g}] {units[j]}: {hint}"
        )
    farthest = float(np.linalg.norm(np.asarray(pose)[:, :3], axis=1).max()) * scale
    if farthest > reach * (1 + REACH_TOL):
        raise DcmikError(
            f"{what}: a measured point lies {farthest:.4g} m from the base, beyond {ref('prior')}'s reach of "
            f"{reach:.4g} m: positions must be metres (millimetres?), on the prior's arm"
        )
