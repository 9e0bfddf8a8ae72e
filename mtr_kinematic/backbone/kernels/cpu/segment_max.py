"""The ``cpu`` kernels' per-polyline max-pooling of non-negative point features in the compact (valid points only)
layout.

The polyline encoders pool ReLU outputs (``>= 0``) of the points of each polyline. Upstream pools a
zero-filled dense layout, so a polyline's maximum is at least 0 and a polyline without points pools to 0;
:func:`segment_max` gives the same values from the compact rows.

Gradient: each output entry's gradient goes to the first row (in row order) of its segment that attains
the maximum, as a dense ``max(dim)`` on CPU routes it to the first maximal slot. An entry whose maximum
is 0 passes no gradient: every row of that segment holds 0 there, i.e. sits at a ReLU's zero, where the
ReLU's own backward would zero it anyway.
"""

from __future__ import annotations

from typing import Optional

import torch

__all__ = ["segment_max", "segment_max_backward"]


def segment_max(x: torch.Tensor, segment_of: torch.Tensor, num_segments: int) -> torch.Tensor:
    """Maximum of the rows of each segment, at least 0.

    Args:
        x: ``(M, H)`` non-negative features (ReLU outputs); rows of one segment need not be contiguous.
        segment_of: ``(M,)`` int64, the segment of each row, in ``[0, num_segments)``.
        num_segments: ``G``.

    Returns:
        ``(G, H)``: ``max(0, max of the segment's rows)``; 0 for a segment without rows.
    """
    if x.dim() != 2 or segment_of.shape != x.shape[:1]:
        raise ValueError(
            f"segment_max: need x (M, H) and segment_of (M,), got {tuple(x.shape)} and {tuple(segment_of.shape)}"
        )
    return _SegmentMax.apply(x, segment_of, int(num_segments))


def _forward(x: torch.Tensor, segment_of: torch.Tensor, num_segments: int) -> torch.Tensor:
    out = x.new_zeros(num_segments, x.shape[1])
    if x.shape[0]:
        out.scatter_reduce_(0, segment_of[:, None].expand(x.shape), x, "amax", include_self=True)
    return out


def segment_max_backward(
    grad_out: torch.Tensor,
    x: torch.Tensor,
    out: torch.Tensor,
    segment_of: torch.Tensor,
    buffer: Optional[torch.Tensor] = None,
    scratch: Optional[torch.Tensor] = None,
) -> torch.Tensor:
    """Gradient of :func:`segment_max` with respect to ``x``.

    Args:
        grad_out: ``(G, H)`` gradient of the pooled features.
        x: ``(M, H)`` the rows that were pooled, or their values before the ReLU that made them (the rows
            attaining a positive maximum are the same).
        out: ``(G, H)`` the pooled values (``segment_max(x, segment_of, G)``).
        segment_of: ``(M,)`` int64.
        buffer: optional ``(M, H)`` tensor of ``x``'s dtype to write the result into (no fresh allocation).
        scratch: optional contiguous tensor of ``x``'s dtype with at least ``min(M, 8192) * H`` elements, for
            the gathered pooled gradient (a caller running this chunk after chunk passes the same one: no fresh
            MiB-sized tensor, and its page faults, per call).

    Returns:
        ``(M, H)`` (``buffer`` when given): ``grad_out[g, h]`` at the first row of segment ``g`` with
        ``x[row, h] == out[g, h] > 0``, 0 elsewhere.
    """
    if buffer is None:
        buffer = torch.empty_like(x)
    # each row's segment maximum; a maximum of 0 is marked NaN so that no row matches it
    torch.index_select(out.masked_fill(out <= 0, float("nan")), 0, segment_of, out=buffer)
    buffer.eq_(x)  # 1 where the row attains its segment's positive maximum, else 0 (in x's dtype)
    if _matches(buffer) != _matches(out > 0):  # a positive maximum attained by two rows of a segment
        _keep_first_hits_(buffer, segment_of, out.shape[0])
    width = grad_out.shape[1]
    usable = (
        scratch is not None
        and scratch.is_contiguous()
        and scratch.dtype == grad_out.dtype
        and scratch.numel() >= min(x.shape[0], _CHUNK_ROWS) * width
    )
    flat = scratch.view(-1) if usable else grad_out.new_empty(min(x.shape[0], _CHUNK_ROWS) * width)
    for start in range(0, x.shape[0], _CHUNK_ROWS):  # times the pooled gradient, a cache-sized chunk at a time
        rows = segment_of[start : start + _CHUNK_ROWS]
        picked = torch.index_select(grad_out, 0, rows, out=flat[: rows.shape[0] * width].view(rows.shape[0], width))
        buffer[start : start + rows.shape[0]].mul_(picked)
    return buffer


def _matches(hit: torch.Tensor) -> list[int]:
    """Per channel, the number of non-zeros of ``hit (R, H)`` (0/1 floats or bools)."""
    if hit.dtype in (torch.float32, torch.float64) and hit.shape[0] < 2**24:
        return hit.sum(0).tolist()  # sums of 0/1 below 2**24: exact, and 3x faster than counting
    return torch.count_nonzero(hit, dim=0).tolist()


#: Rows per chunk of :func:`segment_max_backward`'s last pass (8192 x 64 float32 = 2 MiB).
_CHUNK_ROWS = 8192


def _keep_first_hits_(hit: torch.Tensor, segment_of: torch.Tensor, num_segments: int) -> None:
    """In place on the 0/1 ``hit (M, H)``: per (segment, channel), keep only the first row that holds a 1.
    Work beyond one counting pass is proportional to the rows of the segments that hold a tie."""
    wide = hit if hit.dtype in (torch.float32, torch.float64) else hit.float()  # counts exact up to 2**24
    counts = wide.new_zeros(num_segments, hit.shape[1]).index_add_(0, segment_of, wide)
    tied_segment = (counts > 1).any(dim=1)  # (G,)
    rows = tied_segment.index_select(0, segment_of).nonzero().squeeze(1)  # rows of segments with a tie
    sub = hit.index_select(0, rows) > 0  # (R, H)
    sub_rows = torch.arange(rows.shape[0], device=hit.device)[:, None].expand(sub.shape)
    cand = torch.where(sub, sub_rows, rows.shape[0])
    first = torch.full((num_segments, hit.shape[1]), rows.shape[0], dtype=cand.dtype, device=hit.device)
    seg = segment_of.index_select(0, rows)[:, None].expand(sub.shape)
    first.scatter_reduce_(0, seg, cand, "amin", include_self=True)
    hit.index_copy_(0, rows, (sub & (sub_rows == first.gather(0, seg))).to(hit.dtype))


class _SegmentMax(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, segment_of, num_segments):
        out = _forward(x, segment_of, num_segments)
        ctx.save_for_backward(x, out, segment_of)
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        x, out, segment_of = ctx.saved_tensors
        grad_x = segment_max_backward(grad_out, x, out, segment_of) if ctx.needs_input_grad[0] else None
        return grad_x, None, None
