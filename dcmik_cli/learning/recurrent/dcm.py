"""``--cell dcm``: the Dynamic Cortex Memory, an LSTM block whose gates also read each other (the paper's)."""

from __future__ import annotations

from dcmik_cli.learning.recurrent.base import register_cell
from dcmik_cli.learning.recurrent.gated import GatedCell


@register_cell
class DCM(GatedCell):
    """Peephole-LSTM blocks plus nine gate-to-gate weights ``v`` per block (:mod:`.gated`)."""

    name = "dcm"
    rank = 0
    gate_links = True
