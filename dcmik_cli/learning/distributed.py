"""Several processes under ``torchrun``: the one module that knows about ``torch.distributed``.

Contract:

- :func:`init_from_env` reads torchrun's ``RANK``, ``WORLD_SIZE`` and ``LOCAL_RANK``. Without them (or
  with ``WORLD_SIZE=1``) it does nothing and every helper here is the identity of one process, so a
  run without torchrun behaves exactly as before. Otherwise it joins the process group: gloo on CPU,
  NCCL on CUDA (``--device cuda`` becomes this process's ``cuda:LOCAL_RANK``).
- Every collective has a finite timeout (``DCMIK_DIST_TIMEOUT`` seconds, default
  :data:`DEFAULT_TIMEOUT_S`). A peer that dies or stops answering makes the others raise
  :class:`PeerFailure`, one :class:`DcmikError` line, instead of hanging; so does the SIGTERM by which
  torchrun stops the survivors of a failed process.
- Ranks split ``N`` rows contiguously (:func:`shard`: rank ``r`` holds rows ``[N·r/W, N·(r+1)/W)``), and
  :func:`gather_rows` concatenates the per-rank rows on rank 0 in rank order, so a shard-then-gather
  gives back the rows of one process in their order.
- Training (:mod:`dcmik_cli.learning.training`): :func:`data_parallel` wraps a model's ``core`` in
  ``DistributedDataParallel``; rank ``r`` trains on its contiguous part of every global batch
  (:func:`rank_part`, :func:`local_rows`).
- :func:`all_reduce_mean` is a weighted mean over ranks (the validation metric, the epoch's loss); a
  NaN on any rank makes the result NaN on every rank, so all ranks stop the same way.

NCCL: a timed-out collective is ended by NCCL's own watchdog (a C++ message, the process aborts)
rather than by :class:`PeerFailure`; gloo raises, and gets the one-line error.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import inspect
import os
import signal
import sys
from collections.abc import Iterator, Mapping
from types import FrameType
from typing import Any

import numpy as np

from dcmik_cli import lazytorch
from dcmik_cli.errors import DcmikError, ref
from dcmik_cli.lazytorch import torch

DEFAULT_TIMEOUT_S = 120.0
TIMEOUT_ENV = "DCMIK_DIST_TIMEOUT"

_state: dict[str, Any] = {"stopping": False, "old_sigterm": None, "timeout": DEFAULT_TIMEOUT_S}


class PeerFailure(DcmikError):  # noqa: N818 - reads better than ...Error
    """Another process of this torchrun job died or stopped answering; this one stops too."""


def _env_int(name: str) -> int | None:
    value = os.environ.get(name)
    if value is None or value == "":
        return None
    try:
        return int(value)
    except ValueError:
        raise DcmikError(f"torchrun's {name}={value!r} is not an integer") from None


def _timeout_s() -> float:
    raw = os.environ.get(TIMEOUT_ENV, "")
    if not raw:
        return DEFAULT_TIMEOUT_S
    try:
        value = float(raw)
    except ValueError:
        value = -1.0
    if not value > 0:
        raise DcmikError(f"{TIMEOUT_ENV}={raw!r} must be a positive number of seconds")
    return value


def _on_sigterm(signum: int, frame: FrameType | None) -> None:
    # torchrun stops the other processes with SIGTERM when one fails. Python's default would end this
    # one silently (or with a traceback); say once why it stops. A SIGTERM that arrives while this
    # process is already reporting a failure changes nothing.
    if _state["stopping"]:
        return
    _state["stopping"] = True
    raise PeerFailure(
        f"stopped by torchrun (SIGTERM): another process of this {world_size()}-process run failed; see its message"
    )


def init_from_env(device: str | torch.device = "cpu") -> torch.device:
    """Join torchrun's process group (if any) and return the device this process trains/solves on.

    One process (no ``WORLD_SIZE``, or ``WORLD_SIZE=1``): returns ``device`` as a ``torch.device`` (the name
    ``"cpu"`` as it is, so that a solve without a model need not import torch), starts nothing.
    Several: gloo for ``cpu``, NCCL for ``cuda`` (a bare ``cuda`` becomes ``cuda:LOCAL_RANK``, made the
    current device). Calling it again returns the same device without re-joining.
    """
    world = _env_int("WORLD_SIZE")
    if world is None or world <= 1:
        return device if device == "cpu" else torch.device(device)  # "cpu" stays a name: no torch for it
    device = torch.device(device)
    rank_, local = _env_int("RANK"), _env_int("LOCAL_RANK")
    if rank_ is None or not (0 <= rank_ < world):
        raise DcmikError(f"torchrun's RANK={os.environ.get('RANK')!r} does not fit WORLD_SIZE={world}")
    local = rank_ if local is None else local
    if device.type == "cuda":
        if device.index is None:
            count = torch.cuda.device_count()
            if local >= count:
                raise DcmikError(
                    f"{ref('device')} cuda: process {rank_} has LOCAL_RANK {local}, but only {count} CUDA device(s) "
                    "are visible; start at most that many processes per node"
                )
            device = torch.device("cuda", local)
        torch.cuda.set_device(device)
    elif device.type != "cpu":
        raise DcmikError(f"several processes run on cpu or cuda, not {device.type}")
    if torch.distributed.is_initialized():
        return device
    timeout = _timeout_s()
    _state.update(timeout=timeout, stopping=False)
    backend = "nccl" if device.type == "cuda" else "gloo"
    try:
        torch.distributed.init_process_group(
            backend=backend,
            rank=rank_,
            world_size=world,
            timeout=dt.timedelta(seconds=timeout),
        )
    except (RuntimeError, ValueError) as exc:
        raise PeerFailure(
            f"could not join the {world}-process group ({backend}) within {timeout:g} s: {_first_line(exc)}"
        ) from None
    _state["old_sigterm"] = signal.signal(signal.SIGTERM, _on_sigterm)
    _state["joined"] = True
    return device


def leave_process(code: int) -> None:
    """End this process now with ``code`` if it joined a process group (else return): stdout and stderr
    flushed, Python's finalisation skipped.

    Why: with gloo, a process that has left its group still aborts now and then while the interpreter
    shuts down ("terminate called without an active exception", SIGABRT, no Python frame; measured on
    the 2-core machine: 1 of 6-10 two-process `dcmik train` runs, with and without dcmik's compiled
    kernels), after its work is done; torchrun then reports the whole run as failed. Nothing of dcmik
    is left to run by then: its files are written and closed, the group is left (:func:`shutdown`)."""
    if not _state.get("joined"):
        return
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(code)


def _initialized() -> bool:
    """Whether a process group is joined; never without torch loaded (no group then: nothing imports it)."""
    return lazytorch.loaded() and torch.distributed.is_available() and torch.distributed.is_initialized()


def is_distributed() -> bool:
    """Whether this process is one of several (a joined process group of more than one)."""
    return _initialized() and world_size() > 1


def rank() -> int:
    """This process's rank (0 in one process)."""
    if _initialized():
        return torch.distributed.get_rank()
    return 0


def world_size() -> int:
    """The number of processes (1 without torchrun)."""
    if _initialized():
        return torch.distributed.get_world_size()
    return 1


def is_main() -> bool:
    """Rank 0: the one process that writes files, progress bars and summaries."""
    return rank() == 0


def reports_error(exc: BaseException) -> bool:
    """Whether this process should print ``exc``: rank 0 (torchrun's ``RANK`` before joining), or any
    rank for a :class:`PeerFailure`, which only the rank that saw it knows about. Errors of bad input
    reach every rank alike, so the others exit quietly (status 2) instead of repeating the line."""
    if isinstance(exc, PeerFailure):
        return True
    if _initialized():
        return is_main()
    try:
        return int(os.environ.get("RANK", "0") or 0) == 0
    except ValueError:
        return True


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0][:200] if text else type(exc).__name__


def _reason(exc: BaseException) -> str:
    """A few words for a failed collective, instead of gloo's paragraph."""
    text = str(exc).lower()
    if "timed out" in text or "timeout" in text:
        return f"no answer within {_state['timeout']:g} s; {TIMEOUT_ENV} sets the limit"
    for phrase in ("connection reset by peer", "connection closed by peer", "broken pipe"):
        if phrase in text:
            return f"it stopped: {phrase}"
    return _first_line(exc)[:120]


def _is_comm_error(exc: BaseException) -> bool:
    if isinstance(exc, getattr(torch.distributed, "DistError", ())):
        return True
    text = str(exc).lower()
    return any(s in text for s in ("gloo", "connection closed", "connection reset", "timed out", "nccl", "broken pipe"))


@contextlib.contextmanager
def peer_guard() -> Iterator[None]:
    """Turn a failed collective inside the block (a dead or silent peer) into one :class:`PeerFailure`.

    Wrap any code that talks to the other processes, including DDP's backward pass. In one process it
    does nothing.
    """
    try:
        yield
    except RuntimeError as exc:
        if not is_distributed() or not _is_comm_error(exc):
            raise
        if _state["stopping"]:  # already reporting (e.g. torchrun's SIGTERM came first)
            raise PeerFailure("stopping: another process of this run failed") from None
        _state["stopping"] = True
        raise PeerFailure(
            f"lost contact with another process of this {world_size()}-process run ({_reason(exc)}); "
            f"process {rank()} stops too"
        ) from None


@contextlib.contextmanager
def ranks() -> Iterator[None]:
    """What every command does around its work: a failed collective becomes one :class:`PeerFailure`
    (:func:`peer_guard`); bad input, which every rank meets alike, is printed by rank 0 while the other
    ranks exit quietly with status 2 (:func:`reports_error`); the process group is left at the end."""
    try:
        with peer_guard():
            yield
    except DcmikError as exc:
        if not reports_error(exc):
            raise SystemExit(2) from None
        raise
    finally:
        shutdown()


def barrier() -> None:
    """Wait until every process gets here (no-op in one process)."""
    if is_distributed():
        with peer_guard():
            torch.distributed.barrier()


def shard(n: int) -> slice:
    """This rank's rows of a contiguous split of ``n`` rows: ``slice(n·r // W, n·(r+1) // W)``.

    Sizes differ by at most one; with ``n < W`` some ranks get an empty slice. One process: ``slice(0, n)``.
    """
    if n < 0:
        raise DcmikError(f"cannot shard {n} rows")
    r, w = rank(), world_size()
    return slice(n * r // w, n * (r + 1) // w)


def _core(model: torch.nn.Module) -> torch.nn.Module:
    """``model.core`` as a module's ``forward``, which is what DistributedDataParallel wraps."""

    class _Core(torch.nn.Module):
        def __init__(self, model: torch.nn.Module) -> None:
            super().__init__()
            self.model = model

        def forward(self, u: torch.Tensor) -> torch.Tensor:
            return self.model.core(u)

    return _Core(model)


def _no_buffer_sync() -> dict[str, bool]:
    """DDP's keyword to skip the per-step buffer broadcast: the normalisation buffers are equal on
    every rank. Newer torch renamed ``broadcast_buffers`` (a FutureWarning) to ``forward_sync_buffers``."""
    params = inspect.signature(torch.nn.parallel.DistributedDataParallel.__init__).parameters
    return {"forward_sync_buffers": False} if "forward_sync_buffers" in params else {"broadcast_buffers": False}


def data_parallel(model: torch.nn.Module, device: torch.device) -> torch.nn.Module:
    """``model.core`` (normalised step inputs to normalised poses) wrapped in DistributedDataParallel:
    a collective (rank 0's weights are broadcast), so call it on every rank."""
    with peer_guard():
        return torch.nn.parallel.DistributedDataParallel(
            _core(model),
            device_ids=[device.index] if device.type == "cuda" else None,
            **_no_buffer_sync(),
        )


def rank_part(rows: int) -> tuple[int, int]:
    """This rank's contiguous ``[lo, hi)`` of a global batch of ``rows`` rows."""
    r, w = rank(), world_size()
    return rows * r // w, rows * (r + 1) // w


def local_rows(n: int, global_batch: int) -> int:
    """How many of ``n`` training rows this rank trains on per epoch, in global batches of ``global_batch``."""
    full, last = divmod(n, global_batch)
    lo, hi = rank_part(global_batch)
    lo_last, hi_last = rank_part(last)
    return full * (hi - lo) + (hi_last - lo_last)


def gather_rows(arrays: Mapping[str, np.ndarray]) -> dict[str, np.ndarray] | None:
    """Concatenate every rank's rows (axis 0) in rank order on rank 0; other ranks get ``None``.

    ``arrays``: the same keys on every rank, each ``(n_r, ...)`` with this rank's ``n_r`` rows (any
    ``n_r``, also 0). One process: the arrays themselves, as a dict. The arrays travel pickled between
    the processes of one job (trusted peers).
    """
    local = {k: np.asarray(v) for k, v in arrays.items()}
    if not is_distributed():
        return local
    gathered: list[Any] | None = [None] * world_size() if is_main() else None
    with peer_guard():  # under NCCL this uses the current CUDA device, set by init_from_env
        torch.distributed.gather_object(local, gathered, dst=0)
    if gathered is None:
        return None
    keys = list(local)
    for r, part in enumerate(gathered):
        if list(part) != keys:
            raise DcmikError(f"gather_rows: rank {r} sent keys {sorted(part)}, rank 0 has {sorted(keys)}")
    return {k: np.concatenate([part[k] for part in gathered], axis=0) for k in keys}


def _backend() -> str | None:
    return torch.distributed.get_backend() if is_distributed() else None


def all_reduce_mean(value: float, weight: float = 1.0) -> float:
    """The weighted mean ``Σ value_r·weight_r / Σ weight_r`` over ranks, on every rank (float64).

    Give each rank's metric with its row count as weight to get the metric of all rows. One process:
    ``value`` itself. A NaN or inf on any rank gives NaN/inf everywhere; all weights 0 give NaN.
    """
    if not is_distributed():
        return float(value)
    device = torch.device("cuda", torch.cuda.current_device()) if _backend() == "nccl" else torch.device("cpu")
    # value·weight with weight 0 would hide a NaN value: carry a NaN flag of its own.
    bad = 0.0 if np.isfinite(value) else 1.0
    t = torch.tensor([float(value) * weight if weight else 0.0, float(weight), bad], dtype=torch.float64, device=device)
    with peer_guard():
        torch.distributed.all_reduce(t)
    total, weights, bad_count = (float(x) for x in t.cpu())
    if bad_count:
        return float("nan")
    return total / weights if weights else float("nan")


def shutdown() -> None:
    """Leave the process group (if joined) and restore the SIGTERM handler. Safe to call twice."""
    if _initialized():
        with contextlib.suppress(Exception):  # a broken group cannot be left politely; exit anyway
            torch.distributed.destroy_process_group()
    old = _state.pop("old_sigterm", None)
    _state["old_sigterm"] = None
    # While stopping after a failure, torchrun's SIGTERM is still on its way: keep ignoring it, so
    # this process ends with its own exit status after its one line.
    if old is not None and not _state["stopping"]:
        signal.signal(signal.SIGTERM, old)


def gather_objects(obj: Any) -> list[Any] | None:
    """Every rank's ``obj`` in rank order on rank 0, ``None`` on the other ranks; ``[obj]`` in one
    process. The objects travel pickled between the processes of one job (trusted peers)."""
    if not is_distributed():
        return [obj]
    gathered: list[Any] | None = [None] * world_size() if is_main() else None
    with peer_guard():  # under NCCL this uses the current CUDA device, set by init_from_env
        torch.distributed.gather_object(obj, gathered, dst=0)
    return gathered


def gather_result(result: Any) -> Any:
    """A :class:`~dcmik_cli.solving.solvers.SolveResult` of this rank's targets → the whole call's on rank 0
    (targets in rank order, joined by :meth:`~dcmik_cli.solving.solvers.SolveResult.concat`: every field as its
    metadata says; the seconds the slowest rank's); ``None`` on the other ranks. One process: ``result``
    itself."""
    if not is_distributed():
        return result
    parts = gather_objects(result)
    return None if parts is None else type(result).concat(parts)
