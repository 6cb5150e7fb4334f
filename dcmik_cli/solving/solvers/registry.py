"""The solver registry (docs/design.md §6.1): method name → :class:`~dcmik_cli.solving.solvers.base.Solver` class.

Its own module, importing nothing of the package at run time but the generic
:class:`~dcmik_cli.registry.Registry` (ordered by each class's ``rank``), so that the config (which checks a
method's name) and the solver contract (which reads the config) both read it without importing each
other.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from dcmik_cli.registry import Registry

if TYPE_CHECKING:
    from dcmik_cli.solving.solvers.base import Solver

SOLVERS: Registry[Solver] = Registry("method", ranked=True)  # name -> Solver class, ordered by rank
register_solver = SOLVERS.register  # class decorator: the method cls.name of dcmik solve, eval and the bench
