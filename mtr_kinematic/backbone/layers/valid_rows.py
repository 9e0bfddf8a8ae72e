"""The valid rows of a masked layout, taken and put back by index instead of by boolean mask.

``x[mask]`` and ``out[mask] = rows`` give the same values, but on CPU the backward pass of a boolean
gather is an accumulating ``index_put_`` (a serial, element-by-element loop); ``index_select`` and
``index_copy`` have ``index_add_`` / ``index_select`` as backward, which move whole rows.
"""
from __future__ import annotations

import torch

__all__ = ["valid_index", "take_valid", "put_valid"]


def valid_index(mask: torch.Tensor) -> torch.Tensor:
    """``(V,)`` int64 flat positions of the True entries of ``mask`` (row-major order, as ``x[mask]``)."""
    return mask.reshape(-1).nonzero().squeeze(1)


def take_valid(x: torch.Tensor, mask: torch.Tensor, index: torch.Tensor | None = None) -> torch.Tensor:
    """``x[mask]``: ``x (*mask.shape, *rest)`` -> ``(V, *rest)``. ``index``: :func:`valid_index` of ``mask``."""
    if x.shape[:mask.dim()] != mask.shape:
        raise ValueError(f"take_valid: x {tuple(x.shape)} does not start with the mask's shape {tuple(mask.shape)}")
    index = valid_index(mask) if index is None else index
    return x.reshape(-1, *x.shape[mask.dim():]).index_select(0, index)


def put_valid(rows: torch.Tensor, mask: torch.Tensor, index: torch.Tensor | None = None) -> torch.Tensor:
    """The inverse of :func:`take_valid`: ``(V, *rest)`` -> ``(*mask.shape, *rest)``, zeros outside ``mask``
    (``rows``' dtype)."""
    index = valid_index(mask) if index is None else index
    if rows.shape[0] != index.shape[0]:
        raise ValueError(f"put_valid: {rows.shape[0]} rows for {index.shape[0]} valid entries")
    out = rows.new_zeros(mask.numel(), *rows.shape[1:]).index_copy(0, index, rows)
    return out.view(*mask.shape, *rows.shape[1:])
