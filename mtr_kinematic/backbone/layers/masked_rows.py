"""The rows of a tensor where a bool mask holds, and back, as ``index_select`` / ``index_copy`` on flat rows.

``x[mask]`` and ``out[mask] = rows`` give the same values (the rows in row-major order of the mask's True
entries), but on CPU their backward passes are an accumulating ``index_put_`` and an advanced-indexing gather,
elementwise loops on one thread; the gradients of ``index_select`` and ``index_copy`` are an ``index_add_``
and an ``index_select`` of whole rows. One :func:`masked_rows` call serves several gathers and scatters with the
same mask. :func:`put_rows` is autograd's ``index_copy`` (``reference``, ``device``); its ``cpu`` form
(:mod:`..kernels.cpu.rows`) keeps only the rows for backward (an ``index_copy_`` node of its own).
"""

from __future__ import annotations

import torch

from ..kernels import form, register_form, resolve_path

__all__ = ["masked_rows", "put_rows", "take_rows"]


def masked_rows(mask: torch.Tensor) -> torch.Tensor:
    """``(R,)`` int64: the flat indices of ``mask``'s True entries, in row-major order (as ``x[mask]`` orders them)."""
    if mask.dtype != torch.bool:
        raise TypeError(f"masked_rows: mask must be bool, got {mask.dtype}")
    return mask.reshape(-1).nonzero().squeeze(1)


def take_rows(x: torch.Tensor, rows: torch.Tensor, lead_dims: int) -> torch.Tensor:
    """``x[mask]`` for ``rows = masked_rows(mask)`` with ``mask`` of ``x``'s first ``lead_dims`` dims:
    ``(R, *x.shape[lead_dims:])``."""
    return x.reshape(-1, *x.shape[lead_dims:]).index_select(0, rows)


def put_rows(
    values: torch.Tensor, rows: torch.Tensor, lead_shape: torch.Size | tuple[int, ...], kernels: str = "auto"
) -> torch.Tensor:
    """The tensor ``out`` of shape ``(*lead_shape, *values.shape[1:])``, zeros but ``out[mask] = values`` (``rows =
    masked_rows(mask)``, ``mask`` of shape ``lead_shape``); ``values``' dtype and device. ``kernels``: the requested
    kernel path (one of :data:`..kernels.KERNELS`)."""
    total = 1
    for s in lead_shape:
        total *= int(s)
    flat = form("put_rows", resolve_path(kernels, values))(values, rows, total)
    return flat.view(*lead_shape, *values.shape[1:])


@register_form("put_rows", "reference")
def index_copy_rows(values: torch.Tensor, rows: torch.Tensor, total: int) -> torch.Tensor:
    """``(total, *values.shape[1:])`` zeros with ``values`` at ``rows``: autograd's ``index_copy`` (its backward an
    ``index_select``)."""
    return values.new_zeros(total, *values.shape[1:]).index_copy(0, rows, values)
