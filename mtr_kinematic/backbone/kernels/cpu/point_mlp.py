"""The ``cpu`` kernels' point stages of a polyline encoder (stack, max-pool, stack, max-pool), streamed in chunks.

The polyline encoders run ``[Linear(bias=False), BatchNorm1d, ReLU]`` stacks over every valid point, ``(M, H)``
tensors with little arithmetic per byte (``H x H`` products). Here the rows are cut into chunks of whole polylines
(about :data:`CHUNK_ROWS` rows, a ``(rows, H)`` tile in cache) and every pass over the rows does all it can on a chunk
before moving on:

- **eval** (:func:`streamed_point_stages`): each BatchNorm is folded into its Linear and a chunk goes
  through both stacks and both poolings in cache; only the input points are read from memory.
- **training** (:func:`fused_point_path`, one autograd node): BatchNorm's batch statistics are needed
  before the next layer, so there is one pass per layer. It keeps only each Linear's output ``y`` (as
  in-place activated BatchNorm keeps one tensor per block) and recomputes ``relu(a * y + b)`` (BatchNorm
  as a per-channel affine map) per chunk for the next Linear; per-chunk means and squared deviations are
  combined exactly (Chan et al.). Two blocks keep nothing: the first block's ``y`` is recomputed from the
  few input channels where needed, and the last block's is pooled as it is computed: ``relu(a * y + b)``
  is monotone in ``y`` per channel (its float evaluation too), so a polyline's maximum comes from the
  per-polyline maximum (``a > 0``) or minimum (``a < 0``) of ``y``. Backward is one pass per layer too: per
  chunk the BatchNorm input gradient ``dy = a g' + B y + C`` (per-channel ``B, C`` from two column sums), the
  weight gradient ``h^T dy`` with ``h`` recomputed, the next gradient ``dy W`` and, for the layer below, its
  ReLU mask and its two column sums. The last block's pass recomputes its ``y`` per chunk from the block
  below (one ``(M, H) x (H, H)`` product a step) and routes the pooled gradient to a row that attains the
  recomputed maximum; its two column sums come before that pass from per-polyline values alone (``g'`` is
  the pooled gradient at one row per polyline and channel, ``y`` there the extreme the forward kept), so
  neither that ``y`` nor its gradient is ever an ``(M, H)`` tensor.

Max-pooling needs no care at chunk edges: a chunk holds whole polylines. The chunks of a pass are spread
over the intra-op threads (:func:`.threads.spread_blocks`); per-chunk partial sums (statistics,
weight gradients) are reduced in chunk order, so results do not depend on the thread count. Results equal the
``reference`` point stages up to float rounding (tested in float64, and against upstream). Maxima and their gradient follow :mod:`.segment_max`
(ties: the first row). The training path applies where it is exact to do so (:func:`fused_path_applies`):
training with autograd, no autocast, not under ``torch.compile``, blocks of exactly that form.
"""

from __future__ import annotations

from typing import Optional, Sequence

import torch
import torch.nn as nn

from ...ops._compat import compiling, stable_argsort
from .segment_max import segment_max_backward  # no graph inside forward
from .threads import spread_blocks

__all__ = [
    "CHUNK_ROWS",
    "folded_linear_bn",
    "fused_path_applies",
    "fused_point_path",
    "streamed_eval_applies",
    "streamed_point_stages",
]

#: Rows per chunk, rounded to whole polylines (4096 x 64 float32 = 1 MiB).
CHUNK_ROWS = 4096


def _blocks(mlp: nn.Sequential) -> list[tuple[nn.Linear, nn.BatchNorm1d]] | None:
    layers = list(mlp)
    if not layers or len(layers) % 3:
        return None
    blocks = []
    for i in range(0, len(layers), 3):
        lin, bn, act = layers[i : i + 3]
        if not (
            isinstance(lin, nn.Linear)
            and isinstance(bn, nn.BatchNorm1d)
            and bn.affine
            and bn.track_running_stats
            and isinstance(act, nn.ReLU)
        ):
            return None
        blocks.append((lin, bn))
    return blocks


def fused_path_applies(pre_mlps: nn.Sequential, mlps: nn.Sequential, points: torch.Tensor) -> bool:
    """Whether :func:`fused_point_path` can run: both stacks in training mode and made only of
    ``[Linear(bias=False), BatchNorm1d (affine, tracking), ReLU]`` blocks of one width (as the encoder builds
    them), autograd on, no autocast, not compiling, a floating ``points (M, C)`` with at least 2 rows."""
    if not (pre_mlps.training and mlps.training and torch.is_grad_enabled()):
        return False
    if points.dim() != 2 or points.shape[0] < 2 or not points.is_floating_point():
        return False
    if torch.is_autocast_enabled(points.device.type) or compiling():
        return False
    blocks = [_blocks(pre_mlps), _blocks(mlps)]
    if any(stack is None or any(lin.bias is not None for lin, _ in stack) for stack in blocks):
        return False
    widths = {lin.out_features for stack in blocks for lin, _ in stack}  # one (M, H) gradient buffer for all
    return len(widths) == 1 and _halves_match(blocks[0], blocks[1])


def streamed_eval_applies(pre_mlps: nn.Sequential, mlps: nn.Sequential, points: torch.Tensor) -> bool:
    """Whether :func:`streamed_point_stages` can run: both stacks in eval mode and made only of
    ``[Linear, BatchNorm1d (affine, running statistics), ReLU]`` blocks, autograd off, no autocast, not
    compiling, a floating ``points (M, C)`` with at least 1 row."""
    if pre_mlps.training or mlps.training or torch.is_grad_enabled():
        return False
    if points.dim() != 2 or points.shape[0] < 1 or not points.is_floating_point():
        return False
    if torch.is_autocast_enabled(points.device.type) or compiling():
        return False
    pre, post = _blocks(pre_mlps), _blocks(mlps)
    return pre is not None and post is not None and _halves_match(pre, post)


def _halves_match(pre, post) -> bool:
    """``mlps``' first Linear reads ``[point | pooled]``: twice the width of ``pre_mlps``' output."""
    return post[0][0].in_features == 2 * pre[-1][0].out_features


class _Chunks:
    """Row ranges of whole polylines in the compact layout (``point_of`` non-decreasing).

    ``ranges[j] = (r0, r1, g0, g1)``: rows ``[r0, r1)`` are all the points of polylines ``[g0, g1)``
    (polylines without points included); ``local (M,)`` is each row's polyline minus its chunk's ``g0``.
    """

    def __init__(self, point_of: torch.Tensor, num_polylines: int, rows_per_chunk: int) -> None:
        rows = point_of.shape[0]
        if point_of.device.type != "cpu":
            rows_per_chunk = max(rows, 1)
        targets = torch.arange(rows_per_chunk, max(rows, rows_per_chunk), rows_per_chunk, device=point_of.device)
        # the first row of the polyline that holds each target row
        starts = torch.searchsorted(point_of, point_of.index_select(0, targets)) if targets.numel() else targets
        bounds = sorted({0, rows, *starts.tolist()})
        inner = torch.tensor(bounds[1:-1], dtype=torch.long, device=point_of.device)
        firsts = point_of.index_select(0, inner).tolist()
        g_bounds = [0, *firsts, int(num_polylines)]
        self.ranges = [(bounds[j], bounds[j + 1], g_bounds[j], g_bounds[j + 1]) for j in range(len(bounds) - 1)]
        lengths = torch.tensor([r1 - r0 for r0, r1, _, _ in self.ranges], device=point_of.device)
        g0 = torch.tensor(g_bounds[:-1], device=point_of.device, dtype=point_of.dtype)
        self.local = point_of - torch.repeat_interleave(g0, lengths, output_size=rows)
        self.lengths = lengths
        self.parallel = point_of.device.type == "cpu"

    def run(self, fn) -> list:
        """``fn(part)`` over contiguous parts of ``list(enumerate(ranges))``, one per intra-op thread (CPU)."""
        return spread_blocks(fn, list(enumerate(self.ranges)), enabled=self.parallel)


def _chunk_tensors(chunks: "_Chunks", width: int, like: torch.Tensor) -> list[torch.Tensor]:
    """One ``(rows of chunk j, width)`` tensor per chunk, where an ``(M, width)`` tensor would do: a few hundred KiB
    each, they come from the allocator's free lists (memory the step's other tensors freed) instead of a fresh
    ``mmap`` of ~100 MiB whose pages are faulted in anew every step and add to the peak resident set."""
    return [like.new_empty(r1 - r0, width) for r0, r1, _, _ in chunks.ranges]


def _max_rows(part: Sequence[tuple[int, tuple[int, int, int, int]]]) -> int:
    return max(r1 - r0 for _, (r0, r1, _, _) in part)


def _pool_(out: torch.Tensor, x: torch.Tensor, local: torch.Tensor) -> torch.Tensor:
    """``out[local[r]] = max(out[local[r]], x[r])`` row-wise (``out`` starts at 0: a maximum of at least 0)."""
    return out.scatter_reduce_(0, local[:, None].expand(x.shape), x, "amax", include_self=True)


def _affine_relu(y: torch.Tensor, scale: torch.Tensor, shift: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """``relu(y * scale + shift)`` written into ``out`` (``y (n, H)``, ``scale, shift (H,)``)."""
    return torch.addcmul(shift, y, scale, out=out).clamp_min_(0.0)


def _linear_rows(
    x: torch.Tensor,
    weight_t: torch.Tensor,
    out: torch.Tensor,
    pool: Optional[torch.Tensor] = None,
    local: Optional[torch.Tensor] = None,
    scratch: Optional[torch.Tensor] = None,
) -> torch.Tensor:
    """A block's Linear output for one chunk, written into ``out (n, H)``: ``x @ W^T``, or for the block after the
    first pooling ``[x | pool[local]] @ W^T`` with the pooled half as one ``(g, H)`` product per polyline, spread
    to the rows through ``scratch`` (an ``(n, H)`` tensor the caller reuses chunk after chunk: a fresh one per
    chunk costs page faults)."""
    if pool is None:
        return torch.mm(x, weight_t, out=out)
    w_point, w_pool = weight_t.split([x.shape[1], pool.shape[1]], dim=0)
    torch.mm(x, w_point, out=out)
    return out.add_(torch.index_select(pool.mm(w_pool), 0, local, out=scratch))


# ----------------------------------------------------------------------------------------------- eval
def folded_linear_bn(linear: nn.Linear, bn: nn.BatchNorm1d) -> tuple[torch.Tensor, torch.Tensor]:
    """Weight and bias of ``bn(linear(x))`` as one affine map, for a BatchNorm in eval mode (running stats)."""
    scale = torch.rsqrt(bn.running_var + bn.eps)
    if bn.affine:
        scale = scale * bn.weight
    bias = -bn.running_mean * scale
    if bn.affine:
        bias = bias + bn.bias
    if linear.bias is not None:
        bias = bias + linear.bias * scale
    return linear.weight * scale[:, None], bias


def _folded(lin: nn.Linear, bn: nn.BatchNorm1d) -> tuple[torch.Tensor, torch.Tensor]:
    """``(W^T, b)`` of :func:`folded_linear_bn`, for ``torch.addmm(b, x, W^T)``."""
    weight, bias = folded_linear_bn(lin, bn)
    return weight.t(), bias


def streamed_point_stages(
    pre_mlps: nn.Sequential, mlps: nn.Sequential, points: torch.Tensor, point_of: torch.Tensor, num_polylines: int
) -> torch.Tensor:
    """Eval forward of the point stages, a chunk of whole polylines at a time through every layer.

    Args:
        pre_mlps, mlps: the encoder's stacks (accepted by :func:`streamed_eval_applies`); ``mlps``' first
            Linear acts on ``[point | pooled]``.
        points: ``(M, C)`` valid points, compact layout.
        point_of: ``(M,)`` int64, the polyline of each point, in ``[0, num_polylines)`` (rows not grouped
            by polyline are sorted first).
        num_polylines: ``G``.

    Returns:
        ``(G, H)``: ``segment_max(mlps([h | segment_max(h)[point_of]]))`` with ``h = pre_mlps(points)``.
    """
    if not _grouped(point_of):  # the maxima do not depend on the row order
        order = stable_argsort(point_of)
        points, point_of = points.index_select(0, order), point_of.index_select(0, order)
    pre = [_folded(lin, bn) for lin, bn in _blocks(pre_mlps)]
    post = [_folded(lin, bn) for lin, bn in _blocks(mlps)]
    width = pre[-1][0].shape[1]
    w_point, w_pool = post[0][0].split([width, width], dim=0)
    chunks = _Chunks(point_of, num_polylines, CHUNK_ROWS)
    out = points.new_zeros(int(num_polylines), post[-1][0].shape[1])

    def run(part):
        rows = _max_rows(part)
        bufs = [points.new_empty(rows, w.shape[1]) for w, _ in pre + post]
        spread = points.new_empty(rows, w_pool.shape[1])  # the pooled half at every row
        for _, (r0, r1, g0, g1) in part:
            n, local = r1 - r0, chunks.local[r0:r1]
            x = points[r0:r1]
            for (w, b), buf in zip(pre, bufs):
                x = torch.addmm(b, x, w, out=buf[:n]).clamp_min_(0.0)
            pooled = _pool_(points.new_zeros(g1 - g0, width), x, local)
            y = torch.addmm(post[0][1], x, w_point, out=bufs[len(pre)][:n])
            x = y.add_(torch.index_select(pooled.mm(w_pool), 0, local, out=spread[:n])).clamp_min_(0.0)
            for (w, b), buf in zip(post[1:], bufs[len(pre) + 1 :]):
                x = torch.addmm(b, x, w, out=buf[:n]).clamp_min_(0.0)
            _pool_(out[g0:g1], x, local)

    chunks.run(run)
    return out


def _grouped(point_of: torch.Tensor) -> bool:
    """Whether ``point_of`` is non-decreasing (the compact layout's rows are grouped by polyline)."""
    return point_of.numel() < 2 or bool((point_of[1:] >= point_of[:-1]).all())


# ------------------------------------------------------------------------------------------- training
def fused_point_path(
    pre_mlps: nn.Sequential, mlps: nn.Sequential, points: torch.Tensor, point_of: torch.Tensor, num_polylines: int
) -> torch.Tensor:
    """Training forward of the point stages of :class:`PointNetPolylineEncoder` in one autograd node.

    Args:
        pre_mlps, mlps: the encoder's stacks (accepted by :func:`fused_path_applies`); ``mlps``' first Linear
            acts on ``[point | pooled]``.
        points: ``(M, C)`` valid points, compact layout.
        point_of: ``(M,)`` int64, the polyline of each point, in ``[0, num_polylines)``. Rows not grouped by
            polyline are sorted first (stable: a tie still sends its gradient to the first row).
        num_polylines: ``G``.

    Returns:
        ``(G, H)``: ``segment_max(mlps([h | segment_max(h)[point_of]]))`` with ``h = pre_mlps(points)``,
        BatchNorm with batch statistics (running statistics and ``num_batches_tracked`` updated as the
        modules do).
    """
    if not _grouped(point_of):
        order = stable_argsort(point_of)
        return fused_point_path(
            pre_mlps, mlps, points.index_select(0, order), point_of.index_select(0, order), num_polylines
        )
    blocks = _blocks(pre_mlps) + _blocks(mlps)
    params = []
    for lin, bn in blocks:
        params += [lin.weight, bn.weight, bn.bias]
    return _StreamedPointPath.apply(
        points, point_of, int(num_polylines), len(pre_mlps) // 3, [bn for _, bn in blocks], *params
    )


def _momentum(bn: nn.BatchNorm1d) -> float:
    """``nn.BatchNorm1d``'s exponential-average factor for this step (counts the step)."""
    bn.num_batches_tracked.add_(1)
    return 1.0 / float(bn.num_batches_tracked) if bn.momentum is None else float(bn.momentum)


def _combine(stats: torch.Tensor, lengths: torch.Tensor, rows: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and biased variance ``(H,)`` of all rows from per-chunk ``stats (J, 2, H)`` = (mean, squared
    deviations from it) and chunk ``lengths (J,)`` (Chan et al.'s pairwise update, all chunks at once)."""
    n = lengths.to(stats.dtype)[:, None]
    means, m2 = stats[:, 0], stats[:, 1]
    mean = (means * n).sum(0) / rows
    m2_total = m2.sum(0) + ((means - mean).square_() * n).sum(0)
    return mean, m2_total / rows


def _update_running_(bn: nn.BatchNorm1d, mean: torch.Tensor, var: torch.Tensor, rows: int) -> None:
    momentum = _momentum(bn)
    with torch.no_grad():
        bn.running_mean.mul_(1.0 - momentum).add_(mean.to(bn.running_mean.dtype), alpha=momentum)
        unbiased = var * (rows / (rows - 1))
        bn.running_var.mul_(1.0 - momentum).add_(unbiased.to(bn.running_var.dtype), alpha=momentum)


class _FirstLinear:
    """The first Linear's output ``points @ W^T`` by chunk: recomputed from the ``(M, C)`` points (C = 9 map / 30
    agent channels, a small product) wherever it is needed rather than kept as an ``(M, H)`` tensor (100 MiB
    for the map at the 2M config's batch). The same product on the same rows every time: the same numbers.
    Both stacks hold at least one block, so the first block's output is never the one pooled at the end."""

    def __init__(self, points: torch.Tensor, weight: torch.Tensor) -> None:
        self.points, self.weight_t = points, weight.t()

    def __call__(self, r0: int, r1: int, buf: torch.Tensor) -> torch.Tensor:
        return torch.mm(self.points[r0:r1], self.weight_t, out=buf[: r1 - r0])


class _StreamedPointPath(torch.autograd.Function):
    """Keeps each block's Linear output ``y`` (``M`` rows as one tensor per chunk, see :func:`_chunk_tensors`; but the
    first block's, see :class:`_FirstLinear`, and the last one's, recomputed per chunk in its backward pass) and its
    BatchNorm as ``(scale, shift)``; backward frees each ``y`` once its layer is done and runs on one gradient
    buffer (per-chunk tensors too), updated in place."""

    @staticmethod
    def forward(ctx, points, point_of, num_polylines, num_pre, norms, *params):
        rows = points.shape[0]
        chunks = _Chunks(point_of, num_polylines, CHUNK_ROWS)
        num_chunks = len(chunks.ranges)
        pooled = points.new_zeros(num_polylines, params[0].shape[0])
        widths = [params[3 * i].shape[0] for i in range(len(norms))]
        first = _FirstLinear(points, params[0])
        last = len(norms) - 1  # >= 1: both stacks hold a block
        ys, scales, shifts, means, invstds = [], [], [], [], []
        for i, bn in enumerate(norms):
            weight, gamma, beta = params[3 * i : 3 * i + 3]
            width = weight.shape[0]
            y = None if i in (0, last) else _chunk_tensors(chunks, width, points)  # the first and last: not kept
            stats = points.new_empty(num_chunks, 2, width)
            if i == last:  # per polyline and channel, the extremes of y (the output pooling, see below) and y at
                # the polyline's first row (where the pooled gradient goes when the BatchNorm scale is 0)
                y_max = points.new_full((num_polylines, width), float("-inf"))
                y_min = points.new_full((num_polylines, width), float("inf"))
                y_first = points.new_zeros(num_polylines, width)
                first_row = torch.searchsorted(
                    point_of, torch.arange(num_polylines, device=point_of.device, dtype=point_of.dtype)
                )

            def run(part, i=i, weight=weight, width=width, y=y, stats=stats):
                k_max = _max_rows(part)
                tmp = points.new_empty(k_max, widths[i - 1]) if i else None
                tmp2 = points.new_empty(k_max, width)
                y_buf = points.new_empty(k_max, widths[0]) if i <= 1 else None
                last_buf = points.new_empty(k_max, width) if i == last else None
                for j, (r0, r1, g0, g1) in part:
                    local = chunks.local[r0:r1]
                    if i == 0:
                        x = points[r0:r1]
                    else:
                        below = first(r0, r1, y_buf) if i == 1 else ys[-1][j]
                        x = _affine_relu(below, scales[-1], shifts[-1], tmp[: r1 - r0])
                    if i == 0:
                        yc = first(r0, r1, y_buf)  # only for the statistics
                    else:
                        yc = last_buf[: r1 - r0] if i == last else y[j]
                        pool = _pool_(pooled[g0:g1], x, local) if i == num_pre else None
                        _linear_rows(x, weight.t(), yc, pool, local, tmp2[: r1 - r0])  # tmp2: free until the statistics
                    mean = torch.sum(yc, dim=0, out=stats[j, 0]).div_(r1 - r0)
                    dev = torch.sub(yc, mean, out=tmp2[: r1 - r0])
                    torch.sum(dev.mul_(dev), dim=0, out=stats[j, 1])  # (var_mean along rows is 10x slower)
                    if i == last:
                        where = local[:, None].expand(yc.shape)
                        y_max[g0:g1].scatter_reduce_(0, where, yc, "amax", include_self=True)
                        y_min[g0:g1].scatter_reduce_(0, where, yc, "amin", include_self=True)
                        if g1 > g0:  # polylines without points point past their chunk's rows: clamped, masked later
                            at = (first_row[g0:g1] - r0).clamp_(0, r1 - r0 - 1)
                            torch.index_select(yc, 0, at, out=y_first[g0:g1])

            chunks.run(run)
            mean, var = _combine(stats, chunks.lengths, rows)
            _update_running_(bn, mean, var, rows)
            invstd = torch.rsqrt(var + bn.eps)
            scale = gamma.detach() * invstd
            ys.append(y)
            scales.append(scale)
            shifts.append(beta.detach() - mean * scale)
            means.append(mean)
            invstds.append(invstd)
        # the output pooling max_rows relu(a * y + b) without the rows: per channel the map is monotone in y (its
        # float evaluation too), so the maximum is at y's maximum where a > 0 and at its minimum where a < 0
        extreme = torch.where(scales[-1] > 0, y_max, y_min)
        out = _affine_relu(extreme, scales[-1], shifts[-1], torch.empty_like(extreme))
        empty = torch.bincount(point_of, minlength=int(num_polylines)) == 0
        out.masked_fill_(empty[:, None], 0.0)  # polylines without points (their extremes are infinite)
        # for backward: where the pooled output passes gradient (positive), and y at the row it goes to (a row
        # attaining the extreme; the first row where the scale is 0 and every row attains the maximum)
        passes = out > 0
        y_routed = torch.where(scales[-1] == 0, y_first, extreme).masked_fill_(~passes, 0.0)
        ctx.num_pre, ctx.ys, ctx.chunks, ctx.first = num_pre, ys, chunks, first
        ctx.save_for_backward(points, pooled, passes, y_routed, *params, *scales, *shifts, *means, *invstds)
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        ys, chunks, num_pre, first = ctx.ys, ctx.chunks, ctx.num_pre, ctx.first
        if ys is None:
            raise RuntimeError(
                "fused_point_path: backward ran twice through the same graph (retain_graph is not "
                "supported); set polyline_encoder.USE_FUSED_POINT_PATH = False for that"
            )
        ctx.ys = ctx.first = None
        n = len(ys)
        last = n - 1
        saved = ctx.saved_tensors
        points, pooled, passes, y_routed = saved[:4]
        params = saved[4 : 4 + 3 * n]
        scales, shifts, means, invstds = (saved[4 + 3 * n + k * n : 4 + 3 * n + (k + 1) * n] for k in range(4))
        rows, num_chunks = points.shape[0], len(chunks.ranges)
        grad_out = grad_out.contiguous()
        grads: list[Optional[torch.Tensor]] = [None] * (3 * n)
        width = params[3 * last].shape[0]
        g = _chunk_tensors(
            chunks, width, points
        )  # the gradient of the current block's ReLU output, then of its BatchNorm output
        sums = points.new_empty(num_chunks, 2, width)  # per chunk: sum(g'), sum(g' * (y - mean))
        # The last block's two column sums need no pass over the rows: its ReLU-output gradient is the pooled
        # gradient at one row per polyline and channel (where the pooled output is positive), and y there is
        # the extreme kept by the forward.
        pooled_grad = torch.where(passes, grad_out, 0.0)
        last_sums = torch.stack(
            [pooled_grad.sum(0), (pooled_grad * torch.where(passes, y_routed - means[-1], 0.0)).sum(0)]
        )

        def mask_and_sum(j, gc, h, yc, mean, tmp):
            """ReLU backward on ``gc`` (``h > 0`` where the BatchNorm output is positive), then the sums."""
            torch.ops.aten.threshold_backward.grad_input(gc, h, 0.0, grad_input=gc)
            sums[j, 0] = gc.sum(0)
            sums[j, 1] = torch.sub(yc, mean, out=tmp).mul_(gc).sum(0)

        grad_points = None
        for i in reversed(range(n)):
            weight = params[3 * i]
            total = last_sums if i == last else sums.sum(0)
            d_beta, d_gamma = total[0], total[1] * invstds[i]
            grads[3 * i + 1], grads[3 * i + 2] = d_gamma, d_beta
            a = scales[i]
            coef_y = a * invstds[i] * d_gamma / (-rows)
            coef_0 = a * d_beta / (-rows) - coef_y * means[i]
            y, ys[i] = ys[i], None  # freed after this pass
            h_in = weight.shape[1] // 2 if i == num_pre else weight.shape[1]
            partial = points.new_empty(num_chunks, h_in, weight.shape[0])  # per chunk: x^T dy
            partial_pool = points.new_empty(num_chunks, h_in, weight.shape[0]) if i == num_pre else None
            want_points = i == 0 and ctx.needs_input_grad[0]
            if want_points:
                grad_points = torch.empty_like(points)

            def run(
                part,
                i=i,
                weight=weight,
                y=y,
                a=a,
                coef_y=coef_y,
                coef_0=coef_0,
                partial=partial,
                partial_pool=partial_pool,
                want_points=want_points,
            ):
                k_max = _max_rows(part)
                dy_buf = points.new_empty(k_max, width)
                h_buf = points.new_empty(k_max, h_in) if i else None
                extra = points.new_empty(k_max, h_in) if i == num_pre else None
                y0_buf = points.new_empty(k_max, width) if i <= 1 else None
                if i == last:  # the last block's y, its ReLU output and their gradient: per chunk, not kept
                    y_buf, act_buf, g_last = (points.new_empty(k_max, width) for _ in range(3))
                    spread = points.new_empty(k_max, width) if i == num_pre else None
                for j, (r0, r1, g0, g1) in part:
                    k = r1 - r0
                    local = chunks.local[r0:r1]
                    gc = g[j]
                    if i == 0:
                        yc = first(r0, r1, y0_buf)
                        dy = torch.addcmul(coef_0, yc, coef_y, out=dy_buf[:k]).addcmul_(gc, a)
                        torch.mm(points[r0:r1].t(), dy, out=partial[j])
                        if want_points:
                            torch.mm(dy, weight, out=grad_points[r0:r1])
                        continue
                    below = first(r0, r1, y0_buf) if i == 1 else ys[i - 1][j]
                    h = _affine_relu(below, scales[i - 1], shifts[i - 1], h_buf[:k])
                    if i == last:
                        # y recomputed as the forward computed it; the pooled gradient to the first row attaining
                        # the recomputed rows' maximum (the forward's, unless the product differs in a last bit)
                        pool = pooled[g0:g1] if i == num_pre else None
                        yc = _linear_rows(
                            h, weight.t(), y_buf[:k], pool, local, spread[:k] if pool is not None else None
                        )
                        act = _affine_relu(yc, scales[i], shifts[i], act_buf[:k])
                        maxima = _pool_(act.new_zeros(g1 - g0, width), act, local)
                        g_in = segment_max_backward(
                            grad_out[g0:g1], act, maxima, local, buffer=g_last[:k], scratch=dy_buf
                        )  # dy is not yet computed
                    else:
                        yc, g_in = y[j], gc
                    dy = torch.addcmul(coef_0, yc, coef_y, out=dy_buf[:k]).addcmul_(g_in, a)
                    torch.mm(h.t(), dy, out=partial[j])
                    if i == num_pre:
                        w_point, w_pool = weight.split([h_in, h_in], dim=1)
                        pool = pooled[g0:g1]
                        per_poly = dy.new_zeros(g1 - g0, dy.shape[1]).index_add_(0, local, dy)
                        torch.mm(pool.t(), per_poly, out=partial_pool[j])
                        torch.mm(dy, w_point, out=gc)
                        gc += segment_max_backward(
                            per_poly.mm(w_pool), h, pool, local, buffer=extra[:k], scratch=dy_buf
                        )  # dy is spent
                    else:
                        torch.mm(dy, weight, out=gc)
                    mask_and_sum(j, gc, h, below, means[i - 1], dy_buf[:k])  # dy is spent

            chunks.run(run)
            grad_w = partial.sum(0).t()
            if i == num_pre:
                grad_w = torch.cat([grad_w, partial_pool.sum(0).t()], dim=1)
            grads[3 * i] = grad_w
        return (grad_points, None, None, None, None, *grads)
