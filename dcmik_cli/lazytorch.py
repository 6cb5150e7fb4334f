"""torch, imported where it is first used (start-up): ``from dcmik_cli.lazytorch import torch``.

A one-target exact solve needs numpy and the plain compiled library (:mod:`dcmik_cli.kernels.fastkin`), not
torch, whose import alone costs seconds; yet the modules it passes through (the arms, the solvers'
registry, the application layer) run torch wherever a model, a plant or the loop is involved. They
import :data:`torch` from here: a module object that imports the real torch on its first attribute
access (``torch.float64``, ``torch.from_numpy``) and then keeps each attribute it handed out in its
own namespace, so that later accesses cost what an attribute of the real module costs. Type hints
read ``Tensor`` under ``TYPE_CHECKING`` (every module has ``from __future__ import annotations``).
Nothing at a module's top level may touch it: tests/test_startup.py holds a one-target solve to an
interpreter without ``torch`` in ``sys.modules``.

:func:`set_num_threads` is torch's thread count, set now if torch is loaded and else when it loads
through here; :func:`num_threads` what the plain library's solve runs on meanwhile.
"""

from __future__ import annotations

import importlib
import sys
import types
from typing import TYPE_CHECKING, Any

_pending: dict[str, int] = {}


class _Lazy(types.ModuleType):
    """A stand-in for the module ``name``: its first attribute lookup imports it."""

    def __getattr__(self, attr: str) -> Any:
        if attr.startswith("__") and attr.endswith("__") and self.__name__ not in sys.modules:
            raise AttributeError(attr)  # copy, pickle, inspect probe these: no reason to import torch
        module = importlib.import_module(self.__name__)
        if "threads" in _pending:
            module.set_num_threads(_pending.pop("threads"))
        value = getattr(module, attr)
        setattr(self, attr, value)  # found in the namespace from now on: __getattr__ is not asked again
        return value


if TYPE_CHECKING:
    import torch
else:
    torch = _Lazy("torch")


def loaded() -> bool:
    """Whether torch is imported in this process (by anyone; a ``None`` entry blocks its import instead)."""
    return sys.modules.get("torch") is not None


def set_num_threads(threads: int) -> None:
    """torch's CPU threads: now where torch is loaded, else when it is first used through :data:`torch`."""
    if loaded():
        _pending.pop("threads", None)
        sys.modules["torch"].set_num_threads(threads)
    else:
        _pending["threads"] = threads


def num_threads() -> int:
    """The CPU threads of a compiled solve: torch's where it is loaded, else the count set for it (1)."""
    if loaded():
        if "threads" in _pending:  # set before torch was imported by someone else
            sys.modules["torch"].set_num_threads(_pending.pop("threads"))
        return int(sys.modules["torch"].get_num_threads())
    return _pending.get("threads", 1)
