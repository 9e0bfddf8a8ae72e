"""The ``cpu`` forms of local attention (:mod:`...ops.local_attention`).

Two kernels with identical results (up to float summation order):

* ``'gather'`` gathers the ``L`` listed keys of every query, a block of query rows at a time (a block is a
  few MiB and stays in cache; the backward pass re-gathers per block instead of keeping a ``Q * L * H * D``
  copy of the keys). Best when ``L`` is small relative to the keys per sample (the encoder: k = 16 of
  ~900 tokens).
* ``'dense'`` multiplies the queries of a sample with *all* keys of that sample as matrix products
  (``B * Qmax * Kmax * H``) and picks/scatters the listed entries. Best when ``L`` is a large share of
  the sample (the map decoder: 384 of 768 polylines).

:func:`masked_dense_attention` is the whole attention (products, softmax, dropout, weighted values) for the
dense case as masked per-sample products: each query's list becomes a ``(Kmax,)`` additive bias (0 at a
listed key, -inf elsewhere), so nothing is gathered or scattered, and the heads are taken as strided
views of the stacked ``(Q, H, D)`` / ``(K, H, D)`` tensors (no transposed copies).

"""

from __future__ import annotations

from typing import Callable, Optional

import torch
import torch.nn.functional as F

from ...ops._compat import eager_only, stable_argsort
from ...ops.local_attention import LocalAttentionCall, LocalAttentionKernel, choose_kernel
from .. import register_form
from .dropout import draw_drop_mask, dropout
from .masked_scale import masked_scale
from .threads import autocast_on, spread_blocks

__all__ = ["masked_dense_attention"]


class _Layout:
    """Index bookkeeping shared by the weight and value products of one call."""

    def __init__(
        self, index_pair: torch.Tensor, index_pair_batch: torch.Tensor, key_batch_cnt: torch.Tensor, num_keys: int
    ) -> None:
        if index_pair.dim() != 2:
            raise ValueError(f"index_pair must be (Q, L), got {tuple(index_pair.shape)}")
        if index_pair_batch.shape != index_pair.shape[:1]:
            raise ValueError(
                f"index_pair_batch must be (Q,) = ({index_pair.shape[0]},), got {tuple(index_pair_batch.shape)}"
            )
        device = index_pair.device
        self.valid = index_pair >= 0
        self.local = index_pair.long().clamp_min(0)
        self.qbatch = index_pair_batch.to(device=device, dtype=torch.long)
        counts = key_batch_cnt.to(device=device, dtype=torch.long).reshape(-1)
        self.key_counts = counts
        self.key_offsets = counts.cumsum(0) - counts
        self.num_samples = counts.numel()
        self.num_keys = num_keys
        self._dense = None

    def absolute(self) -> torch.Tensor:
        """``(Q, L)`` stacked key rows (0 where the entry is -1)."""
        idx = self.key_offsets[self.qbatch][:, None] + self.local
        return torch.where(self.valid, idx, torch.zeros_like(idx))

    def dense(self):
        """Per-sample padding: (key_batch, key_rank, kmax, q_rank, qmax, equal_keys, equal_queries)."""
        if self._dense is None:
            device = self.local.device
            b = self.num_samples
            kmax = int(self.key_counts.max()) if b else 0
            equal_keys = b > 0 and kmax * b == self.num_keys and bool((self.key_counts == kmax).all())
            key_batch = torch.repeat_interleave(torch.arange(b, device=device), self.key_counts)
            key_rank = torch.arange(self.num_keys, device=device) - self.key_offsets[key_batch]
            q_counts = torch.bincount(self.qbatch, minlength=b)
            q_starts = q_counts.cumsum(0) - q_counts
            qmax = int(q_counts.max()) if self.qbatch.numel() else 0
            sorted_q = bool((self.qbatch[1:] >= self.qbatch[:-1]).all()) if self.qbatch.numel() > 1 else True
            if sorted_q:
                q_rank = torch.arange(self.qbatch.numel(), device=device) - q_starts[self.qbatch]
            else:
                order = stable_argsort(self.qbatch)
                q_rank = torch.empty_like(self.qbatch)
                q_rank[order] = torch.arange(self.qbatch.numel(), device=device) - q_starts[self.qbatch[order]]
            equal_queries = sorted_q and b > 0 and qmax * b == self.qbatch.numel()
            self._dense = (key_batch, key_rank, kmax, q_rank, qmax, equal_keys, equal_queries)
        return self._dense


def _pad_rows(
    x: torch.Tensor, batch: torch.Tensor, rank: torch.Tensor, num_samples: int, width: int, equal: bool
) -> torch.Tensor:
    """Stacked ``(R, ...)`` -> padded ``(B, width, ...)`` (a view when every sample has ``width`` rows)."""
    if equal:
        return x.reshape(num_samples, width, *x.shape[1:])
    out = x.new_zeros(num_samples, width, *x.shape[1:])
    return out.index_put((batch, rank), x)


#: Query rows per block of the gather kernel (a block's gathered keys, ``rows * L * H * D`` floats, stay in cache).
_GATHER_BLOCK_ELEMS = 1 << 19


def _row_blocks(num_rows: int, per_row: int):
    step = max(1, _GATHER_BLOCK_ELEMS // max(1, per_row))
    return [(r0, min(num_rows, r0 + step)) for r0 in range(0, num_rows, step)]


def _block_buffer(x: torch.Tensor, rows: torch.Tensor, part) -> torch.Tensor:
    """Flat storage for the largest ``(r1 - r0, L, H, C)`` block of ``part``, reused block after block: a fresh
    tensor per block (2 MiB) costs page faults each time."""
    return x.new_empty(max(r1 - r0 for r0, r1 in part) * rows.shape[1] * x.shape[1] * x.shape[2])


def _gather_block(x: torch.Tensor, rows: torch.Tensor, r0: int, r1: int, buf: torch.Tensor) -> torch.Tensor:
    """Rows ``x[rows[r0:r1]]`` of ``x (K, H, C)`` as an ``(r1 - r0, L, H, C)`` view of ``buf``."""
    index = rows[r0:r1].reshape(-1)
    out = buf[: index.numel() * x.shape[1] * x.shape[2]].view(index.numel(), *x.shape[1:])
    return torch.index_select(x, 0, index, out=out).view(r1 - r0, rows.shape[1], *x.shape[1:])


class _BlockedGather(torch.autograd.Function):
    """The two local products over the keys/values ``x (K, H, C)`` listed in ``rows (Q, L)``, a block of query
    rows at a time; the backward pass re-gathers per block instead of keeping an ``(Q, L, H, C)`` copy alive.
    The blocks are spread over the intra-op threads (:func:`.threads.spread_blocks`); in backward each
    part sums its key gradients into its own ``(K, H, C)`` tensor, added in part order.

    * ``weights``: ``a = q (Q, H, C)``, ``out[i, l, h] = <q[i, h], x[rows[i, l], h]>`` -> ``(Q, L, H)``;
    * ``values``: ``a = w (Q, L, H)``, ``out[i, h] = sum_l w[i, l, h] * x[rows[i, l], h]`` -> ``(Q, H, C)``.
    """

    @staticmethod
    def forward(ctx, a: torch.Tensor, x: torch.Tensor, rows: torch.Tensor, weights: bool) -> torch.Tensor:
        nq, length = rows.shape
        out = x.new_empty((nq, length, x.shape[1]) if weights else (nq, x.shape[1], x.shape[2]))

        def run(part):
            buf = _block_buffer(x, rows, part)
            for r0, r1 in part:
                picked = _gather_block(x, rows, r0, r1, buf)
                factor = a[r0:r1, None] if weights else a[r0:r1, :, :, None]
                torch.sum(picked.mul_(factor), dim=-1 if weights else 1, out=out[r0:r1])

        spread_blocks(run, _row_blocks(nq, length * x.shape[1] * x.shape[2]), enabled=x.device.type == "cpu")
        ctx.weights = weights
        ctx.save_for_backward(a, x, rows)
        return out

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        a, x, rows = ctx.saved_tensors
        weights = ctx.weights
        nq, length = rows.shape
        grad_a = torch.empty_like(a) if ctx.needs_input_grad[0] else None
        want_x = ctx.needs_input_grad[1]
        grad = grad.contiguous()

        def run(part):  # grad_a rows of its own blocks; its own accumulator of grad_x (rows are shared)
            acc = torch.zeros_like(x) if want_x else None
            buf = _block_buffer(x, rows, part)
            for r0, r1 in part:
                g = grad[r0:r1, :, :, None] if weights else grad[r0:r1, None]  # (n, L, H, 1) / (n, 1, H, C)
                if grad_a is not None:  # weights: sum over l; values: sum over channels
                    picked = _gather_block(x, rows, r0, r1, buf)
                    torch.sum(picked.mul_(g), dim=1 if weights else -1, out=grad_a[r0:r1])
                if acc is not None:
                    other = a[r0:r1, None] if weights else a[r0:r1, :, :, None]
                    n = (r1 - r0) * length
                    term = torch.mul(
                        g, other, out=buf[: n * x.shape[1] * x.shape[2]].view(r1 - r0, length, *x.shape[1:])
                    )
                    acc.index_add_(0, rows[r0:r1].reshape(-1), term.view(n, *x.shape[1:]))
            return acc

        accs = spread_blocks(run, _row_blocks(nq, length * x.shape[1] * x.shape[2]), enabled=x.device.type == "cpu")
        grad_x = None
        if want_x:
            grad_x = accs[0]
            for other_acc in accs[1:]:
                grad_x += other_acc
        return grad_a, grad_x, None, None


def _gather_weights(q: torch.Tensor, k: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """(Q, H, D) queries, (K, H, D) keys, (Q, L) stacked key rows -> (Q, L, H)."""
    dtype = torch.promote_types(q.dtype, k.dtype)  # mixed under autocast
    return _BlockedGather.apply(q.to(dtype).contiguous(), k.to(dtype).contiguous(), rows, True)


def _gather_values(w: torch.Tensor, v: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """(Q, L, H) weights x (K, H, Dv) values at (Q, L) stacked rows -> (Q, H, Dv)."""
    dtype = torch.promote_types(w.dtype, v.dtype)  # mixed under autocast
    return _BlockedGather.apply(w.to(dtype).contiguous(), v.to(dtype).contiguous(), rows, False)


@register_form("local_attention_weights", "cpu")
def gathered_or_dense_weights(
    q, k, index_pair, index_pair_batch, key_batch_cnt, kernel: LocalAttentionKernel, zero_invalid: bool
):
    """The blocked gather or the per-sample dense products (:func:`choose_kernel`)."""
    layout = _Layout(index_pair, index_pair_batch, key_batch_cnt, k.shape[0])
    mode = choose_kernel(kernel, index_pair.shape[1], layout.key_counts)
    if k.shape[0] == 0:  # no keys at all: every entry must be -1
        return q.new_zeros(index_pair.shape[0], index_pair.shape[1], q.shape[1]) + 0.0 * q.sum()
    if mode == "gather":
        logits = _gather_weights(q, k, layout.absolute())
    else:
        key_batch, key_rank, kmax, q_rank, qmax, eq_k, eq_q = layout.dense()
        b = layout.num_samples
        k_pad = _pad_rows(k, key_batch, key_rank, b, kmax, eq_k).permute(0, 2, 3, 1)  # (B, H, D, Kmax)
        q_pad = _pad_rows(q, layout.qbatch, q_rank, b, qmax, eq_q).transpose(1, 2)  # (B, H, Qmax, D)
        full = torch.matmul(q_pad, k_pad).transpose(1, 2)  # (B, Qmax, H, Kmax)
        rows = full.reshape(-1, *full.shape[2:]) if eq_q else full[layout.qbatch, q_rank]  # (Q, H, Kmax)
        # a gather along the keys (its backward a scatter_add, parallel over rows; advanced indexing's is a
        # serial index_put with accumulate)
        logits = rows.gather(2, _key_index(layout, rows.shape[1])).transpose(1, 2)  # (Q, L, H)
    return logits.masked_fill(~layout.valid[:, :, None], 0.0) if zero_invalid else logits


def _key_index(layout: _Layout, heads: int) -> torch.Tensor:
    """``(Q, H, L)`` the local key index of every listed entry, for every head (0 at -1 entries)."""
    return layout.local[:, None, :].expand(-1, heads, -1)


@register_form("local_attention_values", "cpu")
def gathered_or_dense_values(weights, v, index_pair, index_pair_batch, key_batch_cnt, kernel: LocalAttentionKernel):
    """The blocked gather or the per-sample dense products (:func:`choose_kernel`)."""
    layout = _Layout(index_pair, index_pair_batch, key_batch_cnt, v.shape[0])
    mode = choose_kernel(kernel, index_pair.shape[1], layout.key_counts)
    w = weights.masked_fill(~layout.valid[:, :, None], 0.0)
    if v.shape[0] == 0:  # no keys at all: every entry must be -1
        return v.new_zeros(index_pair.shape[0], v.shape[1], v.shape[2]) + 0.0 * w.sum()
    if mode == "gather":
        return _gather_values(w, v, layout.absolute())
    key_batch, key_rank, kmax, q_rank, qmax, eq_k, eq_q = layout.dense()
    b, h = layout.num_samples, weights.shape[2]
    v_pad = _pad_rows(v, key_batch, key_rank, b, kmax, eq_k).transpose(1, 2)  # (B, H, Kmax, Dv)
    # every query's weights spread over all keys of its sample; a key listed twice adds up (-1 entries add 0)
    w_rows = w.new_zeros(w.shape[0], h, kmax).scatter_add_(2, _key_index(layout, h), w.transpose(1, 2))
    w_full = _pad_rows(w_rows, layout.qbatch, q_rank, b, qmax, eq_q)  # (B, Qmax, H, Kmax)
    out = torch.matmul(w_full.transpose(1, 2), v_pad).transpose(1, 2)  # (B, Qmax, H, Dv)
    return out.reshape(-1, *out.shape[2:]) if eq_q else out[layout.qbatch, q_rank]  # (Q, H, Dv)


class _MaskedDense(torch.autograd.Function):
    """Softmax attention of ``q (B, Qm, H, D)`` over ``k (B, Km, H, D)`` / ``v (B, Km, H, Dv)`` with an additive
    ``bias (B, Qm, Km)`` shared by the heads -> ``(H, B, Qm, Dv)``.

    Per head ``h`` the products run on the strided views ``q[:, :, h]`` etc. (BLAS takes their row stride;
    no copy). Kept for backward: the inputs, the probabilities ``(H, B, Qm, Km)`` (rows of ``no_key`` set to
    0) and the dropout mask (1 byte per entry); the dropped-and-scaled probabilities are recomputed per head.
    """

    @staticmethod
    def forward(ctx, q, k, v, bias, keep, drop, scale):
        b, qm, heads, _ = q.shape
        probs = q.new_empty(heads, b, qm, k.shape[1])
        out = q.new_empty(heads, b, qm, v.shape[3])
        buf = q.new_empty(b, qm, k.shape[1]) if drop is not None else None
        for h in range(heads):
            logits = torch.baddbmm(bias, q[:, :, h], k[:, :, h].transpose(1, 2), out=probs[h])
            p = torch.ops.aten._softmax.out(logits, -1, False, out=logits)  # in place (row by row)
            if keep is not None:  # queries without a listed key: output 0 (their bias row was 0, finite)
                p.mul_(keep)
            if drop is not None:
                p = masked_scale(p, drop[h], scale, buf)
            torch.bmm(p, v[:, :, h], out=out[h])
        ctx.save_for_backward(q, k, v, probs, drop)
        ctx.scale = scale
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        q, k, v, probs, drop = ctx.saved_tensors
        grad = grad.contiguous()
        gq = torch.empty_like(q, memory_format=torch.contiguous_format) if ctx.needs_input_grad[0] else None
        gk = torch.empty_like(k, memory_format=torch.contiguous_format) if ctx.needs_input_grad[1] else None
        gv = torch.empty_like(v, memory_format=torch.contiguous_format) if ctx.needs_input_grad[2] else None
        gp = torch.empty_like(probs[0])
        buf = torch.empty_like(probs[0]) if drop is not None else None
        for h in range(probs.shape[0]):
            g = grad[h]  # (B, Qm, Dv)
            if gv is not None:
                p = probs[h] if drop is None else masked_scale(probs[h], drop[h], ctx.scale, buf)
                torch.bmm(p.transpose(1, 2), g, out=gv[:, :, h])
            torch.bmm(g, v[:, :, h].transpose(1, 2), out=gp)  # d loss / d (dropped) probabilities
            if drop is not None:
                masked_scale(gp, drop[h], ctx.scale, gp)
            gl = torch._softmax_backward_data(gp, probs[h], -1, probs.dtype)  # 0 on rows set to 0
            if gq is not None:
                torch.bmm(gl, k[:, :, h], out=gq[:, :, h])
            if gk is not None:
                torch.bmm(gl.transpose(1, 2), q[:, :, h], out=gk[:, :, h])
        return gq, gk, gv, None, None, None, None


@eager_only  # data-dependent checks: always eager (a graph break)
def masked_dense_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    index_pair: torch.Tensor,
    index_pair_batch: torch.Tensor,
    key_batch_cnt: torch.Tensor,
    blocked: Optional[torch.Tensor] = None,
    dropout_p: float = 0.0,
    draw_mask: Optional[Callable[[tuple[int, ...]], torch.Tensor]] = None,
) -> Optional[torch.Tensor]:
    """Softmax attention of every query over its listed keys, as masked dense per-sample products.

    The same result (up to float summation order) as ``softmax`` over the ``(Q, L, H)`` logits of
    :func:`local_attention_weights` (with ``-inf`` at -1 and ``blocked`` entries), dropout on those
    probabilities, then :func:`local_attention_values`, when every sample has the same number of keys and
    of queries (queries sorted by sample): the map decoder's layout. A key listed ``c`` times gets the bias
    ``log c`` (the same weight as ``c`` separate entries); a query without any listed key gets 0.

    Args:
        q: ``(Q, H, D)`` float queries (already scaled), ``Q = B * Qm``, sample-major.
        k: ``(K, H, D)`` keys, ``K = B * Km``; v: ``(K, H, Dv)`` values.
        index_pair: ``(Q, L)`` int, key index local to the query's sample, -1 = none.
        index_pair_batch: ``(Q,)`` sample of every query; key_batch_cnt: ``(B,)`` keys per sample.
        blocked: optional ``(Q, L)`` bool, True = entry additionally blocked.
        dropout_p: dropout probability on the attention probabilities (0 = none).
        draw_mask: ``shape -> bool mask`` (True = drop), used when ``dropout_p > 0``; the mask covers every
            ``(head, sample, query, key)`` entry (``(H, B, Qm, Km)``), a listed key's entry as likely as
            one of the ``(Q, L, H)`` entries.

    Returns:
        ``(Q, H, Dv)``, differentiable in ``q``, ``k`` and ``v``; or ``None`` where this path does not
        apply (then use the two products): another device than CPU, dtypes other than one float32/float64,
        autocast, unequal per-sample counts, or a key listed twice with dropout (whose entries would need
        separate masks).
    """
    if (
        q.device.type != "cpu"
        or q.dtype not in (torch.float32, torch.float64)
        or k.dtype != q.dtype
        or v.dtype != q.dtype
        or autocast_on()
        or q.dim() != 3
        or k.dim() != 3
        or v.dim() != 3
        or q.shape[1:] != k.shape[1:]
        or v.shape[:2] != k.shape[:2]
        or k.shape[0] == 0
    ):
        return None
    layout = _Layout(index_pair, index_pair_batch, key_batch_cnt, k.shape[0])
    _, _, kmax, _, qmax, eq_k, eq_q = layout.dense()
    if not (eq_k and eq_q) or qmax == 0:
        return None
    listed = layout.valid if blocked is None else layout.valid & ~blocked.bool()
    column = torch.where(listed, layout.local, torch.full_like(layout.local, kmax))  # kmax: a spare column
    counts = q.new_zeros(index_pair.shape[0], kmax + 1).scatter_add_(
        1, column, torch.ones(column.shape, dtype=q.dtype, device=q.device)
    )[:, :kmax]
    use_dropout = dropout_p > 0.0 and draw_mask is not None
    if bool((counts > 1).any()):
        if use_dropout:
            return None
        bias = counts.log()  # log c at a key listed c times, -inf at an unlisted one
    else:  # (log of 0 is slow: ~8 ns an entry)
        bias = torch.where(counts > 0, 0.0, float("-inf")).to(q.dtype)
    no_key = ~listed.any(dim=1)
    keep = None
    if bool(no_key.any()):
        bias[no_key] = 0.0
        keep = (~no_key).to(q.dtype).view(layout.num_samples, qmax, 1)
    b, heads = layout.num_samples, q.shape[1]
    drop = draw_mask((heads, b, qmax, kmax)) if use_dropout else None
    out = _MaskedDense.apply(
        q.reshape(b, qmax, heads, q.shape[2]),
        k.reshape(b, kmax, heads, k.shape[2]),
        v.reshape(b, kmax, heads, v.shape[2]),
        bias.reshape(b, qmax, kmax),
        keep,
        drop,
        1.0 / (1.0 - dropout_p) if use_dropout else 1.0,
    )
    return out.permute(1, 2, 0, 3).reshape(q.shape[0], heads, v.shape[2])


@register_form("local_attention", "cpu")
def cpu_attention(call: LocalAttentionCall) -> tuple[torch.Tensor, Optional[torch.Tensor]]:
    """The op ``local_attention``: :func:`masked_dense_attention` where the dense kernel is chosen and no weights are
    needed, else the two products around a softmax, with the 1-byte dropout masks of :mod:`.dropout`."""
    q, k, v, index_pair, index_pair_batch, key_batch_cnt, blocked, relative_weights = call[:8]
    dropout_p, training, need_weights, _, kernel = call[8:]
    p = dropout_p if training else 0.0
    if (
        not need_weights
        and relative_weights is None
        and choose_kernel(kernel, index_pair.shape[1], key_batch_cnt) == "dense"
    ):
        out = masked_dense_attention(
            q,
            k,
            v,
            index_pair,
            index_pair_batch,
            key_batch_cnt,
            blocked=blocked,
            dropout_p=p,
            draw_mask=lambda shape: draw_drop_mask(shape, p, q.device),
        )
        if out is not None:
            return out, None
    masked = index_pair < 0
    if blocked is not None:
        masked = masked | blocked.bool()
    logits = gathered_or_dense_weights(
        q, k, index_pair, index_pair_batch, key_batch_cnt, kernel=kernel, zero_invalid=False
    )
    if relative_weights is not None:
        logits = logits + relative_weights
    # masked entries -inf through one broadcast add (a bool masked_fill over (Q, L, H) is a scalar loop, in
    # backward too): they get probability exactly 0. A row with no key at all keeps finite logits (no NaN
    # in forward or backward) and is set to 0 afterwards (the kernel skips it).
    no_key = masked.all(dim=1)
    any_empty = bool(no_key.any())
    to_block = masked & ~no_key[:, None] if any_empty else masked
    minus_inf = torch.zeros(masked.shape + (1,), dtype=logits.dtype, device=logits.device)
    probs = F.softmax(logits + minus_inf.masked_fill_(to_block.unsqueeze(-1), float("-inf")), dim=1)
    if any_empty:
        probs = probs.masked_fill(no_key[:, None, None], 0.0)
    if p > 0.0:
        probs = dropout(probs, p)
    return gathered_or_dense_values(probs, v, index_pair, index_pair_batch, key_batch_cnt, kernel=kernel), probs
