"""The ``cpu`` forms of dropout: 1-byte masks from cheap random bits.

:func:`dropout` draws 31 random bits per element (two elements per 64-bit word: ``random_`` on int64 for small
masks; large ones in parts of :data:`PART_ELEMS` entries, each from its own NumPy ``PCG64`` stream seeded by torch's
default generator, spread over the threads) and keeps a 1-byte mask for backward (``F.dropout`` on CPU keeps a
4-byte float one). An element is dropped with probability ``floor(p * 2**31) / 2**31`` (within 5e-10 of ``p``) and
the kept ones are scaled by ``1 / (1 - p)``, as ``F.dropout`` does. The masks differ from ``F.dropout``'s for the
same seed (a different draw, the same distribution); runs stay reproducible under ``torch.manual_seed`` and do not
depend on the thread count. For ``p`` of 0 or 1, non-float tensors and outside training it is ``F.dropout``. Speed and memory: ``benchmarks/bench_dropout.py``.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from .. import register_form
from .masked_scale import masked_scale
from .threads import spread_blocks

__all__ = ["PART_ELEMS", "STREAM_MIN_ELEMS", "draw_drop_mask", "dropout", "relu_dropout_"]

_BITS = 31


#: Entries per independently seeded part of a large CPU mask (even; fixed, so that a mask depends on the seed
#: only, not on the thread count).
PART_ELEMS = 1 << 21

#: CPU masks above this many entries take the part streams (below it, one ``random_`` on the default generator).
STREAM_MIN_ELEMS = 1 << 16

#: Entries drawn at a time from a part's stream (even: one stream read in any such steps gives the same bits).
_DRAW_ELEMS = 1 << 18


def draw_drop_mask(shape: torch.Size | tuple[int, ...], p: float, device: torch.device | str = "cpu") -> torch.Tensor:
    """A bool tensor of ``shape``, each entry True (drop) with probability ``floor(p * 2**31) / 2**31``.

    On CPU a mask of more than :data:`STREAM_MIN_ELEMS` entries is drawn in parts of :data:`PART_ELEMS`
    entries, each from its own NumPy ``PCG64`` stream seeded by one draw of torch's default generator (so
    ``torch.manual_seed`` still fixes it), the parts spread over the intra-op threads and read in cache-sized
    steps (:data:`_DRAW_ELEMS`)."""
    n = 1
    for s in shape:
        n *= int(s)
    threshold = int(p * (1 << _BITS))
    if torch.device(device).type != "cpu" or n <= STREAM_MIN_ELEMS:
        words = torch.empty((n + 1) // 2, dtype=torch.int64, device=device).random_()  # 63 uniform bits each
        bits = words.view(torch.int32)[:n].bitwise_and_((1 << _BITS) - 1)  # the low 31 bits of each half
        return (bits < threshold).view(shape)
    parts = -(-n // PART_ELEMS)
    seeds = torch.randint(0, 1 << 62, (parts,), dtype=torch.int64).tolist()
    drop = torch.empty(n, dtype=torch.bool)
    # the bits stay in NumPy arrays (NumPy's ufuncs, which release the GIL, write into the mask's memory): a torch
    # tensor over NumPy-allocated memory would confuse torch.profiler's memory timeline
    drop_np = drop.numpy()

    def run(part):
        for k in part:
            stream = np.random.PCG64(seeds[k])
            for lo in range(k * PART_ELEMS, min(n, (k + 1) * PART_ELEMS), _DRAW_ELEMS):
                hi = min(n, (k + 1) * PART_ELEMS, lo + _DRAW_ELEMS)
                halves = stream.random_raw((hi - lo + 1) // 2).view(np.int32)[: hi - lo]  # two per 64-bit word
                np.less(np.bitwise_and(halves, (1 << _BITS) - 1, out=halves), threshold, out=drop_np[lo:hi])

    spread_blocks(run, range(parts))
    return drop.view(shape)


@register_form("dropout", "cpu")
def dropout(x: torch.Tensor, p: float, training: bool = True) -> torch.Tensor:
    """``F.dropout(x, p, training)`` with a 1-byte mask from :func:`draw_drop_mask`."""
    if not training or not 0.0 < p < 1.0 or not x.is_floating_point():
        return F.dropout(x, p=p, training=training)
    return _MaskedScale.apply(x, draw_drop_mask(x.shape, p, x.device), 1.0 / (1.0 - p))


@register_form("relu_dropout", "cpu")
def relu_dropout_(x: torch.Tensor, p: float, training: bool = True) -> torch.Tensor:
    """``dropout(relu(x), p, training)`` in ``x``'s own storage, keeping only its output for backward: an element
    passes gradient iff its output is positive (ReLU active and not dropped), so neither the ReLU output nor the
    mask is stored."""
    if not training or not 0.0 < p < 1.0 or not x.is_floating_point():
        return F.dropout(F.relu(x, inplace=True), p=p, training=training)
    return _ReluDropout.apply(x, draw_drop_mask(x.shape, p, x.device), 1.0 / (1.0 - p))


class _MaskedScale(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, drop, scale):
        ctx.save_for_backward(drop)
        ctx.scale = scale
        return masked_scale(x, drop, scale, torch.empty_like(x, memory_format=torch.contiguous_format))

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        (drop,) = ctx.saved_tensors
        return (
            masked_scale(grad, drop, ctx.scale, torch.empty_like(grad, memory_format=torch.contiguous_format)),
            None,
            None,
        )


class _ReluDropout(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, drop, scale):
        ctx.mark_dirty(x)
        out = masked_scale(x.clamp_min_(0.0), drop, scale, x)
        ctx.save_for_backward(out)
        ctx.scale = scale
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        (out,) = ctx.saved_tensors
        return torch.ops.aten.threshold_backward(grad, out, 0.0).mul_(ctx.scale), None, None
