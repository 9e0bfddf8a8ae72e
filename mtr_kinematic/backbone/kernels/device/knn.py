"""The ``device`` form of the kNN: the reference's whole-batch distances and ``topk``, in blocks of whole samples
when the batch's ``(B, Nq, Nb)`` temporaries exceed the device's share (:func:`.blocks.sample_blocks`; one block at
MTR's per-GPU batch)."""

from __future__ import annotations

import torch

from ...ops.knn import knn_padded as reference
from .. import register_form
from .blocks import sample_blocks

__all__ = ["knn_padded"]


@register_form("knn", "device")
def knn_padded(query: torch.Tensor, base: torch.Tensor, base_mask: torch.Tensor, k: int) -> torch.Tensor:
    """:func:`..ops.knn.knn_padded` (same arguments and result), a block of whole samples at a time."""
    ranges = sample_blocks(query.shape[0], 3 * query.shape[1] * base.shape[1] * query.element_size(), query.device)
    if len(ranges) == 1:
        return reference(query, base, base_mask, k)
    return torch.cat([reference(query[s0:s1], base[s0:s1], base_mask[s0:s1], k) for s0, s1 in ranges], dim=0)
