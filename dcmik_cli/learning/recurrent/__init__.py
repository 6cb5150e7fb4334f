"""The recurrent cells of the forward model (docs/design.md §5): one small class per kind.

:data:`CELLS` maps a cell's name (``--cell``) to its :class:`Cell` class; every module of this
package is imported here, so adding a cell is adding one module with one class decorated by
:func:`register_cell`. The built-in cells, in the order the tables show them: ``dcm`` (the paper's),
``lstm`` and ``rnn``.
"""

from __future__ import annotations

import importlib
import pkgutil

from dcmik_cli.learning.recurrent.base import CELLS, POSE_DIM, Cell, register_cell

for _module in pkgutil.iter_modules(__path__):
    importlib.import_module(f"{__name__}.{_module.name}")

__all__ = ["CELLS", "POSE_DIM", "Cell", "register_cell"]
