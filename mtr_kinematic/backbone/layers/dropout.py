"""Dropout with a cheaper mask on CPU.

``F.dropout`` on CPU draws a float Bernoulli tensor (``bernoulli_``, about 9 ns per element on the 2-core
box) and keeps it, 4 bytes per element, for backward. :func:`dropout` draws 31 random bits per element
(``random_`` on int64, two elements per draw; large masks in parts of :data:`PART_ELEMS` entries, each from
its own generator seeded by the default one, spread over the threads) and keeps a 1-byte mask:
about 60 % of the time (mask and apply: 90 ms vs 152 ms for 28672 x 512 on the AVX2 box) and a quarter of the
memory. An element is dropped with probability
``floor(p * 2**31) / 2**31`` (within 5e-10 of ``p``) and the kept ones are scaled by ``1 / (1 - p)``,
as ``F.dropout`` does. The masks differ from ``F.dropout``'s for the same seed (a different draw);
runs stay reproducible under ``torch.manual_seed``. On other devices, for ``p`` of 0 or 1 and outside
training it is ``F.dropout``.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..ops._threads import spread_blocks
from ..ops.masked_scale import masked_scale

__all__ = ["Dropout", "dropout", "draw_drop_mask", "relu_dropout_"]

_BITS = 31


#: Entries per independently seeded part of a large CPU mask (even; fixed, so that a mask depends on the seed
#: only, not on the thread count).
PART_ELEMS = 1 << 21


def draw_drop_mask(shape: torch.Size | tuple[int, ...], p: float, device: torch.device | str = "cpu") -> torch.Tensor:
    """A bool tensor of ``shape``, each entry True (drop) with probability ``floor(p * 2**31) / 2**31``.

    On CPU a mask of more than :data:`PART_ELEMS` entries is drawn in parts of that size, each from its own
    generator seeded by one draw of the default generator, the parts spread over the intra-op threads (the
    default generator's ``random_`` runs on one core: 60 % of a large dropout's time with 2 threads)."""
    n = 1
    for s in shape:
        n *= int(s)
    threshold = int(p * (1 << _BITS))
    if torch.device(device).type != "cpu" or n <= PART_ELEMS:
        words = torch.empty((n + 1) // 2, dtype=torch.int64, device=device).random_()  # 63 uniform bits each
        bits = words.view(torch.int32)[:n].bitwise_and_((1 << _BITS) - 1)  # the low 31 bits of each half
        return (bits < threshold).view(shape)
    parts = -(-n // PART_ELEMS)
    seeds = torch.randint(0, 1 << 62, (parts,), dtype=torch.int64).tolist()
    drop = torch.empty(n, dtype=torch.bool)

    def run(part):
        words = torch.empty(PART_ELEMS // 2, dtype=torch.int64)
        gen = torch.Generator()
        for k in part:
            lo, hi = k * PART_ELEMS, min(n, (k + 1) * PART_ELEMS)
            w = words[:(hi - lo + 1) // 2].random_(generator=gen.manual_seed(seeds[k]))
            bits = w.view(torch.int32)[:hi - lo].bitwise_and_((1 << _BITS) - 1)
            torch.lt(bits, threshold, out=drop[lo:hi])

    spread_blocks(run, range(parts))
    return drop.view(shape)


def dropout(x: torch.Tensor, p: float, training: bool = True) -> torch.Tensor:
    """``F.dropout(x, p, training)``, with the 1-byte-mask CPU path described in the module docstring."""
    if not training or x.device.type != "cpu" or not 0.0 < p < 1.0 or not x.is_floating_point():
        return F.dropout(x, p=p, training=training)
    return _MaskedScale.apply(x, draw_drop_mask(x.shape, p, x.device), 1.0 / (1.0 - p))


def relu_dropout_(x: torch.Tensor, p: float, training: bool = True) -> torch.Tensor:
    """``dropout(relu(x), p, training)`` computed in ``x``'s own storage (``x`` must not be needed elsewhere,
    e.g. a fresh Linear output). Keeps only its output for backward: an element passes gradient iff its
    output is positive (ReLU active and not dropped), so neither the ReLU output nor the mask is stored."""
    if not training or x.device.type != "cpu" or not 0.0 < p < 1.0 or not x.is_floating_point():
        return dropout(F.relu(x, inplace=True), p, training)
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
        return masked_scale(grad, drop, ctx.scale, torch.empty_like(grad, memory_format=torch.contiguous_format)), None, None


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


class Dropout(nn.Dropout):
    """``nn.Dropout`` (same attributes and state dict, i.e. none) running :func:`dropout`."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.inplace:
            return super().forward(x)
        return dropout(x, self.p, self.training)
