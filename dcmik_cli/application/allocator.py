"""Keep freed memory for reuse instead of handing it back to the kernel (glibc only; a no-op elsewhere).

Why: a training step or a solver iteration allocates the recurrent step buffers afresh (megabytes,
e.g. 13 MB for batch 128 at 20 joints), and glibc serves allocations that large with ``mmap`` and
returns them with ``munmap`` when freed. Every step then faults its pages in again and the kernel
zeroes them: measured on the 2-core machine, 157–1,285 page faults and up to 3.4 ms of system time per
20-joint training step of 28 ms, varying from run to run. With the thresholds below the freed buffers
stay in the heap and the next step reuses them (6–11 faults per step, no system time).

:func:`keep_freed_memory` is called by the command line (``dcmik``) and by the benchmarks, never at
import: a library should not change its host process's allocator. Memory the process has freed stays
reserved for it up to ``TRIM_THRESHOLD``; the peak use is unchanged.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

# glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3

MMAP_THRESHOLD = 256 << 20  # blocks below this come from the heap, not from their own mmap
TRIM_THRESHOLD = 1 << 30  # the heap keeps up to this much freed memory before returning it

_done: bool | None = None


def keep_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds once per process; ``True`` where that took effect."""
    global _done
    if _done is not None:
        return _done
    _done = False
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    _done = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    return _done
