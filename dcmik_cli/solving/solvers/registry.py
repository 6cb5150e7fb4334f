"""The solver registry (docs/design.md §6.1): method name → :class:`~dcmik_cli.solving.solvers.base.Solver` class.

Its own module, importing nothing of the package at run time but the generic
:class:`~dcmik_cli.registry.Registry` (ordered by each class's ``rank``), so that the config (which checks a
method's name) and the solver contract (which reads the config) both read it without importing each
other.
"""

from __future__ import annotations

from typing import Any

from dcmik_cli.registry import Registry

# name -> Solver class (solvers.base), ordered by rank; typed loosely, since naming the base class here
# would make the registry and the contract that registers into it import each other
SOLVERS: Registry[Any] = Registry("method", ranked=True)
register_solver = SOLVERS.register  # class decorator: the method cls.name of dcmik solve, eval and the bench
