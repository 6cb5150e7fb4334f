"""One registry class for every concept with named kinds (docs/design.md §9.3): solvers, cells,
schedules, arm kinds and plant kinds (the pose sources of ``--plant``).

A :class:`Registry` is an ordered ``dict`` name → class, filled by its :meth:`Registry.register` class
decorator from the class attribute ``key`` (``name`` or ``kind``); a registry made with
``ranked=True`` keeps its entries ordered by each class's ``rank`` (ties keep registration order), the
order of help texts and tables. Adding an entry is one module with one decorated class: everything
that lists the kinds (help texts, ``unknown ... use one of`` messages, the bench) reads the registry.
Importing nothing of the package, it can sit under any layer.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

T = TypeVar("T")
C = TypeVar("C", bound=type)


class Registry(dict[str, type[T]]):
    """Name → class of one concept (see the module docstring); ``what`` names it in messages."""

    def __init__(self, what: str, *, key: str = "name", ranked: bool = False) -> None:
        super().__init__()
        self.what, self.key, self.ranked = what, key, ranked

    def register(self, cls: C) -> C:
        """Class decorator: make ``cls`` the entry ``cls.<key>`` (re-registering a name replaces it)."""
        self[getattr(cls, self.key)] = cls
        if self.ranked:
            ordered = sorted(self.items(), key=lambda item: item[1].rank)  # type: ignore[attr-defined]
            self.clear()
            self.update(ordered)
        return cls

    def names(self) -> list[str]:
        """The registered names, in order."""
        return list(self)

    def choices(
        self,
        describe: Callable[[type[T]], str | None] | None = None,
        sep: str = " | ",
        form: str = "{name} ({text})",
    ) -> str:
        """The names for a help text, ``dcm | lstm | rnn``; with ``describe(cls)``, each written in
        ``form`` with its description where it has one: ``default (Adam, cosine) | paper (SGD, stages)``."""

        def one(name: str, cls: type[T]) -> str:
            text = describe(cls) if describe is not None else None
            return form.format(name=name, text=text) if text else name

        return sep.join(one(name, cls) for name, cls in self.items())

    def unknown(self, value: Any) -> str:
        """The clause refusing ``value``: ``'x' is unknown; use one of a, b``."""
        return f"{value!r} is unknown; use one of {', '.join(self)}"
