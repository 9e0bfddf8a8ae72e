"""The ``cpu`` forms of the masked-row helpers: :func:`...layers.masked_rows.put_rows` as an autograd node that keeps
only the rows for backward (out-of-place ``index_copy`` would keep ``values`` too: its gradient formula reads their
shape), and :func:`...layers.mlp.apply_to_valid` gathering, mapping and scattering with it."""

from __future__ import annotations

import torch
import torch.nn as nn

from ...layers.mlp import gather_map_scatter
from .. import register_form

__all__ = ["apply_to_valid", "put_rows"]


@register_form("put_rows", "cpu")
def put_rows(values: torch.Tensor, rows: torch.Tensor, total: int) -> torch.Tensor:
    """``(total, *values.shape[1:])`` zeros with ``values`` at ``rows``."""
    return _PutRows.apply(values, rows, total)


@register_form("apply_to_valid", "cpu")
def apply_to_valid(module: nn.Module, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The valid rows gathered, mapped and scattered back with :func:`put_rows`."""
    return gather_map_scatter(module, x, mask, kernels="cpu")


class _PutRows(torch.autograd.Function):
    @staticmethod
    def forward(ctx, values: torch.Tensor, rows: torch.Tensor, total: int) -> torch.Tensor:
        ctx.save_for_backward(rows)
        return values.new_zeros(total, *values.shape[1:]).index_copy_(0, rows, values)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: torch.Tensor):
        (rows,) = ctx.saved_tensors
        return grad.index_select(0, rows), None, None
