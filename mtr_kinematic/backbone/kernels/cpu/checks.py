"""The ``cpu`` form of the encoder's input check is its reference: the ``ValueError`` naming the rows (on the CPU
the host sync costs nothing)."""

from __future__ import annotations

from ...context_encoder import rows_have_tokens_or_raise
from .. import register_form

__all__: list[str] = []

register_form("check_rows_have_tokens", "cpu")(rows_have_tokens_or_raise)
