"""The solver registry (docs/design.md §6.1): method name → :class:`~dcmik_cli.solvers.base.Solver` class.

Its own module, importing nothing of the package at run time, so that the config (which checks a
method's name) and the solver contract (which reads the config) both read it without importing each
other. :func:`register_solver` keeps the registry ordered by each class's ``rank``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, TypeVar

if TYPE_CHECKING:
    from dcmik_cli.solvers.base import Solver

SOLVERS: dict[str, type[Solver]] = {}
S = TypeVar("S", bound="type[Solver]")


def register_solver(cls: S) -> S:
    """Class decorator: make ``cls`` the method ``cls.name`` of ``dcmik solve``, ``eval`` and the bench."""
    SOLVERS[cls.name] = cls
    ordered = sorted(SOLVERS.items(), key=lambda item: item[1].rank)  # stable: ties keep registry order
    SOLVERS.clear()
    SOLVERS.update(ordered)
    return cls
