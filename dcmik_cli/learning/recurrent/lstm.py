"""``--cell lstm``: the DCM's block without the gate-to-gate weights (a peephole LSTM)."""

from __future__ import annotations

from dcmik_cli.learning.recurrent.base import register_cell
from dcmik_cli.learning.recurrent.gated import GatedCell


@register_cell
class LSTM(GatedCell):
    """Peephole-LSTM blocks with shared gates (:mod:`.gated`); ``v = 0``, with no parameter."""

    name = "lstm"
    rank = 1
    gate_links = False
