"""``where(drop, 0, x * scale)`` with a byte mask, vectorised on CPU: the apply step of dropout.

Shared by the dropout layers (:mod:`mtr_kinematic.backbone.layers.dropout`) and the kernels that apply a
dropout mask inside their own forward and backward (:mod:`.local_attention`'s masked dense attention).
"""

from __future__ import annotations

import torch

__all__ = ["CHUNK_ELEMS", "masked_scale"]

#: Elements per cache-sized chunk when a byte mask is applied (1 MiB of float32).
CHUNK_ELEMS = 1 << 18


def masked_scale(x: torch.Tensor, drop: torch.Tensor, scale: float, out: torch.Tensor) -> torch.Tensor:
    """``out = where(drop, 0, x * scale)`` for a bool ``drop`` of ``x``'s shape (``out`` may be ``x``).

    A bool mask costs ATen a non-vectorised loop (``masked_fill_``, and a bool -> float copy: about 1 ns
    per element); here each chunk of the mask, read as ``uint8`` (the same 0/1 bytes; that copy is
    vectorised, 6x faster), is first turned into a float factor (0 or ``scale``) in a cache-sized buffer,
    then multiplied in (vectorised). Same values: ``x * scale`` or 0 (-0.0 for a dropped negative element).
    Non-contiguous or 16-bit operands take the plain ``mul`` + ``masked_fill_`` (a 16-bit factor would
    round the scale)."""
    if (
        not (x.is_contiguous() and drop.is_contiguous() and out.is_contiguous())
        or x.dtype != out.dtype
        or x.dtype not in (torch.float32, torch.float64)
    ):
        return torch.mul(x, scale, out=out).masked_fill_(drop, 0.0)
    xs, ds, outs = x.view(-1), drop.view(-1), out.view(-1)
    if ds.dtype == torch.bool:
        ds = ds.view(torch.uint8)
    factor = x.new_empty(min(xs.numel(), CHUNK_ELEMS))
    for start in range(0, xs.numel(), CHUNK_ELEMS):
        d = ds[start : start + CHUNK_ELEMS]
        f = factor[: d.numel()].copy_(d).mul_(-scale).add_(scale)  # 0 where dropped, scale elsewhere
        torch.mul(xs[start : start + CHUNK_ELEMS], f, out=outs[start : start + CHUNK_ELEMS])
    return out
