"""The ``device`` forms of the masked-row helpers: the scatter is autograd's ``index_copy`` (the reference's), and a
module without BatchNorm (whose rows are independent) runs on every row with the rows outside the mask set to 0 (no
gather, no scatter, no host sync; the same values and gradients)."""

from __future__ import annotations

import torch
import torch.nn as nn

from ...layers.masked_rows import index_copy_rows
from ...layers.mlp import gather_map_scatter, has_batch_norm
from .. import register_form

__all__ = ["apply_to_valid"]

register_form("put_rows", "device")(index_copy_rows)


@register_form("apply_to_valid", "device")
def apply_to_valid(module: nn.Module, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``module(x)`` with the rows outside ``mask`` zeroed; gathered as the reference where ``module`` has BatchNorm
    (its statistics must see the valid rows only)."""
    if has_batch_norm(module):
        return gather_map_scatter(module, x, mask, kernels="device")
    return module(x).masked_fill(~mask[..., None], 0.0)
