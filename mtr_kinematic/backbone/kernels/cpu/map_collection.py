"""The ``cpu`` form of the decoder's map collection union (:func:`...motion_decoder.sorted_union`): without a sort (a
CPU sort of short rows costs about 9 us a row): per row, the copies of each value are counted into a ``(P + 1)``
histogram, whose cumulative sum is where each value's first copy lands in the sorted row."""

from __future__ import annotations

import torch
from torch import Tensor

from .. import register_form

__all__ = ["sorted_union"]


@register_form("sorted_union", "cpu")
def sorted_union(indices: Tensor, num_points: int) -> Tensor:
    """``(..., L)`` integers in ``[-1, P)`` -> ``(..., L)``: sorted, the repeats and the -1s as -1."""
    lead, length = indices.shape[:-1], indices.shape[-1]
    shifted = indices.reshape(-1, length).long() + 1  # 0: a -1, 1 + p: the value p (int64: scatter indices)
    rows = shifted.shape[0]
    counts = torch.zeros(rows, num_points + 1, dtype=torch.int32, device=shifted.device)
    counts.scatter_add_(1, shifted, torch.ones(1, 1, dtype=torch.int32, device=shifted.device).expand(rows, length))
    # target[:, 1 + p]: where the first copy of p lands, after every -1 and every copy of the smaller values;
    # target[:, 0]: column L, where the -1s go (dropped). Every copy of p is written to the first one's place (the
    # same value), so the places of the repeats keep their -1.
    target = torch.empty(rows, num_points + 1, dtype=torch.int64, device=shifted.device)
    target[:, 0] = length
    torch.cumsum(counts[:, :num_points], dim=1, dtype=torch.int64, out=target[:, 1:])
    out = torch.full((rows, length + 1), -1, dtype=indices.dtype, device=shifted.device)
    out.scatter_(1, target.gather(1, shifted), (shifted - 1).to(indices.dtype))
    return out[:, :length].reshape(*lead, length)
