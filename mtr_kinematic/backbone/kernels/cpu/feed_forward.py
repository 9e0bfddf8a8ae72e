"""The ``cpu`` form of the transformer FFN ``linear2(dropout(relu(linear1(x))))``: its hidden layer recomputed.

Autograd keeps the FFN's hidden activation for ``linear2``'s weight gradient: an ``(M, 4 d)`` float tensor per
encoder layer. Here :func:`feed_forward` keeps instead the dropout mask it draws (one byte per
hidden entry, nothing at ``p = 0``) and recomputes ``linear1(x)`` in backward from the input ``x``, which the encoder
layer keeps anyway (``norm1``'s output, the residual): the same product on the same operands, so the gradients are
those of the plain path (tested against it), for one ``(M, d) x (d, 4 d)`` product more per layer and step. Forward
and backward run :data:`CHUNK_ROWS` rows at a time through reused hidden buffers instead of fresh ``(M, 4 d)``
tensors.
"""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn as nn

from ...ops._compat import compiling
from .. import register_form
from .dropout import draw_drop_mask, relu_dropout_
from .masked_scale import masked_scale

__all__ = ["CHUNK_ROWS", "feed_forward", "recompute_applies"]


def recompute_applies(x: torch.Tensor, p: float, training: bool) -> bool:
    """Whether :func:`feed_forward` recomputes: training with autograd on a CPU float32/float64
    ``(M, d)`` input, ``0 <= p < 1``, no autocast, not compiling (elsewhere the plain path)."""
    return (
        training
        and torch.is_grad_enabled()
        and x.device.type == "cpu"
        and x.dim() == 2
        and x.dtype in (torch.float32, torch.float64)
        and 0.0 <= p < 1.0
        and not torch.is_autocast_enabled("cpu")
        and not compiling()
    )


#: Rows per chunk where the FFN runs a chunk of rows at a time (the hidden chunk, 1024 x 4 d floats, is reused and
#: stays in cache instead of a fresh (M, 4 d) tensor).
CHUNK_ROWS = 1024


def _chunked_applies(x: torch.Tensor, linear1: nn.Linear, linear2: nn.Linear) -> bool:
    return (
        x.device.type == "cpu"
        and x.dim() == 2
        and x.dtype in (torch.float32, torch.float64)
        and linear1.bias is not None
        and linear2.bias is not None
        and x.dtype == linear1.weight.dtype
        and not torch.is_autocast_enabled("cpu")
        and not compiling()
    )


def _forward_rows(
    x: torch.Tensor,
    w1: torch.Tensor,
    b1: torch.Tensor,
    w2: torch.Tensor,
    b2: torch.Tensor,
    drop: Optional[torch.Tensor],
    scale: float,
) -> torch.Tensor:
    """``(M, d)`` -> ``(M, d)``: the FFN a chunk of :data:`CHUNK_ROWS` rows at a time through one reused hidden
    buffer. The same ops on every row; the products' rounding may differ from one whole-tensor product where
    the BLAS picks another kernel for the chunk's row count (a short last chunk)."""
    out = x.new_empty(x.shape[0], w2.shape[0])
    hidden = x.new_empty(min(CHUNK_ROWS, x.shape[0]), w1.shape[0])
    w2_t = w2.t()
    for r0 in range(0, x.shape[0], CHUNK_ROWS):
        r1 = min(x.shape[0], r0 + CHUNK_ROWS)
        h = _hidden(x[r0:r1], w1, b1, None if drop is None else drop[r0:r1], scale, out=hidden[: r1 - r0])
        torch.addmm(b2, h, w2_t, out=out[r0:r1])
    return out


@register_form("feed_forward", "cpu")
def feed_forward(x: torch.Tensor, linear1: nn.Linear, linear2: nn.Linear, p: float, training: bool) -> torch.Tensor:
    """``linear2(dropout(relu(linear1(x)), p))`` with the mask drawn as :func:`.dropout.relu_dropout_` draws it (the
    same mask for the same generator state); where :func:`recompute_applies`, the hidden layer is recomputed in
    backward; in inference a chunk of rows at a time."""
    if not recompute_applies(x, p, training) or linear1.bias is None or linear2.bias is None:
        needs_grad = torch.is_grad_enabled() and any(
            t is not None and t.requires_grad for t in (x, linear1.weight, linear1.bias, linear2.weight, linear2.bias)
        )
        if not needs_grad and (not training or p == 0.0) and _chunked_applies(x, linear1, linear2):  # inference
            return _forward_rows(x, linear1.weight, linear1.bias, linear2.weight, linear2.bias, None, 1.0)
        return linear2(relu_dropout_(linear1(x), p, training))
    drop = draw_drop_mask((x.shape[0], linear1.out_features), p, x.device) if p > 0.0 else None  # p = 0: no draw
    return _RecomputedFeedForward.apply(
        x, linear1.weight, linear1.bias, linear2.weight, linear2.bias, drop, 1.0 / (1.0 - p)
    )


def _hidden(
    x: torch.Tensor,
    w1: torch.Tensor,
    b1: torch.Tensor,
    drop: Optional[torch.Tensor],
    scale: float,
    out: Optional[torch.Tensor] = None,
) -> torch.Tensor:
    """``where(drop, 0, relu(x w1^T + b1) * scale)`` (``relu(x w1^T + b1)`` without ``drop``), in the
    product's own storage (``out`` when given; as ``relu_dropout_``)."""
    h = torch.addmm(b1, x, w1.t(), out=out).clamp_min_(0.0)
    return h if drop is None else masked_scale(h, drop, scale, h)


class _RecomputedFeedForward(torch.autograd.Function):
    """Keeps ``x``, the weights and the dropout mask (bool, as drawn); backward recomputes the hidden layer."""

    @staticmethod
    def forward(ctx, x, w1, b1, w2, b2, drop, scale):
        out = _forward_rows(x.contiguous(), w1, b1, w2, b2, drop, scale)
        ctx.save_for_backward(x, w1, b1, w2, drop)
        ctx.scale = scale
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        x, w1, b1, w2, drop = ctx.saved_tensors
        grad = grad.contiguous()
        return _backward_rows(x.contiguous(), w1, b1, w2, drop, ctx.scale, grad, ctx.needs_input_grad[0])


def _backward_rows(
    x: torch.Tensor,
    w1: torch.Tensor,
    b1: torch.Tensor,
    w2: torch.Tensor,
    drop: Optional[torch.Tensor],
    scale: float,
    grad: torch.Tensor,
    want_x: bool,
):
    """The FFN's backward :data:`CHUNK_ROWS` rows at a time: per chunk the hidden layer is recomputed (the forward's
    ops on the forward's operands) into one reused buffer and its gradient formed in another, so no ``(M, 4 d)``
    tensor exists; the weight gradients add up chunk by chunk (``addmm`` into the sum), the same sums in another
    order than one whole-tensor product (a few ulps)."""
    rows = x.shape[0]
    grad_w1, grad_b1, grad_w2 = torch.zeros_like(w1), torch.zeros_like(b1), torch.zeros_like(w2)
    grad_x = torch.empty_like(x) if want_x else None
    chunk = max(1, min(CHUNK_ROWS, rows))
    hidden, grad_hidden = x.new_empty(chunk, w1.shape[0]), x.new_empty(chunk, w1.shape[0])
    for r0 in range(0, rows, chunk):
        r1 = min(rows, r0 + chunk)
        xc, gc = x[r0:r1], grad[r0:r1]
        h = _hidden(xc, w1, b1, None if drop is None else drop[r0:r1], scale, out=hidden[: r1 - r0])
        torch.addmm(grad_w2, gc.t(), h, out=grad_w2)  # addmm_'s kernel; torch's FLOP counter sees addmm
        gh = torch.mm(gc, w2, out=grad_hidden[: r1 - r0])
        # an entry passes gradient iff it is positive (ReLU active and not dropped), as in relu_dropout_
        torch.ops.aten.threshold_backward.grad_input(gh, h, 0.0, grad_input=gh)
        if drop is not None:
            gh.mul_(scale)
        torch.addmm(grad_w1, gh.t(), xc, out=grad_w1)
        grad_b1 += gh.sum(0)
        if grad_x is not None:
            torch.mm(gh, w1, out=grad_x[r0:r1])
    return grad_x, grad_w1, grad_b1, grad_w2, grad.sum(0), None, None
