"""The ``device`` form of the decoder's map collection union is its reference: upstream's sort, the repeats masked
(one sort kernel for the whole batch)."""

from __future__ import annotations

from ...motion_decoder import sort_and_mask_repeats
from .. import register_form

__all__: list[str] = []

register_form("sorted_union", "device")(sort_and_mask_repeats)
