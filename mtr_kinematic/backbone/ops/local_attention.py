"""Local (index-list) attention products in pure PyTorch, replacing MTR's ``attention_cuda`` op.

Layout (upstream's): queries ``q (Q, H, D)`` and keys/values ``k (K, H, D)``, ``v (K, H, Dv)`` are
stacked over the samples of a batch; ``index_pair (Q, L)`` lists, for every query, key indices *local to
the query's sample* ``b = index_pair_batch[i]``, i.e. stacked key ``offset[b] + index_pair[i, j]`` with
``offset`` the exclusive cumsum of ``key_batch_cnt``; ``-1`` means "no key".

* :func:`local_attention_weights`: ``(Q, L, H)`` dot products ``<q_i, k_{idx}>``, 0 at -1 entries.
* :func:`local_attention_values`: ``(Q, H, Dv)`` = sum over the listed keys of weight * value, -1 entries
  skipped (so a query with no key gets 0).

Two kernels with identical results (up to float summation order):

* ``'gather'`` gathers the ``L`` listed keys of every query (memory ``Q * L * H * D``). Best when ``L`` is
  small relative to the keys per sample (the encoder: k = 16 of ~900 tokens).
* ``'dense'`` multiplies the queries of a sample with *all* keys of that sample as matrix products
  (``B * Qmax * Kmax * H``) and picks/scatters the listed entries. Best when ``L`` is a large share of
  the sample (the map decoder: 384 of 768 polylines).

``'auto'`` picks ``'dense'`` when ``Kmax <= DENSE_RATIO * L`` (see ``benchmarks/bench_local_attention.py``
for the measurements behind it), ``'gather'`` otherwise.
"""
from __future__ import annotations

from typing import Literal

import torch

__all__ = [
    "LocalAttentionKernel",
    "DENSE_RATIO",
    "choose_kernel",
    "local_attention_weights",
    "local_attention_values",
    "attention_weight_computation",
    "attention_value_computation",
]

LocalAttentionKernel = Literal["auto", "gather", "dense"]

#: ``'auto'`` uses the dense kernel when the keys per sample are at most this many times the list length.
DENSE_RATIO = 8


class _Layout:
    """Index bookkeeping shared by the weight and value products of one call."""

    def __init__(self, index_pair: torch.Tensor, index_pair_batch: torch.Tensor, key_batch_cnt: torch.Tensor,
                 num_keys: int) -> None:
        if index_pair.dim() != 2:
            raise ValueError(f"index_pair must be (Q, L), got {tuple(index_pair.shape)}")
        if index_pair_batch.shape != index_pair.shape[:1]:
            raise ValueError(f"index_pair_batch must be (Q,) = ({index_pair.shape[0]},), "
                             f"got {tuple(index_pair_batch.shape)}")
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
                order = torch.argsort(self.qbatch, stable=True)
                q_rank = torch.empty_like(self.qbatch)
                q_rank[order] = torch.arange(self.qbatch.numel(), device=device) - q_starts[self.qbatch[order]]
            equal_queries = sorted_q and b > 0 and qmax * b == self.qbatch.numel()
            self._dense = (key_batch, key_rank, kmax, q_rank, qmax, equal_keys, equal_queries)
        return self._dense


def _pad_rows(x: torch.Tensor, batch: torch.Tensor, rank: torch.Tensor, num_samples: int, width: int,
              equal: bool) -> torch.Tensor:
    """Stacked ``(R, ...)`` -> padded ``(B, width, ...)`` (a view when every sample has ``width`` rows)."""
    if equal:
        return x.reshape(num_samples, width, *x.shape[1:])
    out = x.new_zeros(num_samples, width, *x.shape[1:])
    return out.index_put((batch, rank), x)


def _gather_rows(x: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """``x (K, H, C)``, ``rows (Q, L)`` -> head-major ``(H * Q, L, C)`` (one index_select, no big permute)."""
    h, c = x.shape[1], x.shape[2]
    picked = x.transpose(0, 1).contiguous().index_select(1, rows.reshape(-1))  # (H, Q*L, C)
    return picked.view(h * rows.shape[0], rows.shape[1], c)


def _gather_weights(q: torch.Tensor, k: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """(Q, H, D) x gathered keys -> (Q, L, H) as a batched matrix-vector product over (H, Q)."""
    nq, h, d = q.shape
    keys = _gather_rows(k, rows)  # (H*Q, L, D)
    q_hm = q.transpose(0, 1).reshape(h * nq, d, 1)
    return torch.bmm(keys, q_hm).view(h, nq, rows.shape[1]).permute(1, 2, 0)


def _gather_values(w: torch.Tensor, v: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """(Q, L, H) weights x gathered values -> (Q, H, Dv)."""
    nq, length, h = w.shape
    vals = _gather_rows(v, rows)  # (H*Q, L, Dv)
    w_hm = w.permute(2, 0, 1).reshape(h * nq, 1, length)
    return torch.bmm(w_hm, vals).view(h, nq, -1).transpose(0, 1)


def choose_kernel(kernel: LocalAttentionKernel, list_len: int, key_batch_cnt: torch.Tensor) -> str:
    """Resolve ``'auto'`` to ``'gather'`` or ``'dense'`` (see the module docstring)."""
    if kernel in ("gather", "dense"):
        return kernel
    if kernel != "auto":
        raise ValueError(f"local attention kernel must be 'auto', 'gather' or 'dense', got {kernel!r}")
    kmax = int(key_batch_cnt.max()) if key_batch_cnt.numel() else 0
    return "dense" if kmax <= DENSE_RATIO * max(1, list_len) else "gather"


def local_attention_weights(q: torch.Tensor, k: torch.Tensor, index_pair: torch.Tensor,
                            index_pair_batch: torch.Tensor, key_batch_cnt: torch.Tensor,
                            kernel: LocalAttentionKernel = "auto") -> torch.Tensor:
    """Dot products of every query with its listed keys.

    Args:
        q: ``(Q, H, D)`` float queries (already scaled if wanted).
        k: ``(K, H, D)`` float keys, stacked by sample.
        index_pair: ``(Q, L)`` int, local key index or -1.
        index_pair_batch: ``(Q,)`` int, sample of every query.
        key_batch_cnt: ``(B,)`` int, keys per sample (``sum == K``).
        kernel: ``'gather'``, ``'dense'`` or ``'auto'``.

    Returns:
        ``(Q, L, H)`` with 0 at -1 entries (as the CUDA op). Differentiable in ``q`` and ``k``.
    """
    if q.dim() != 3 or k.dim() != 3 or q.shape[1:] != k.shape[1:]:
        raise ValueError(f"local_attention_weights: q (Q, H, D) and k (K, H, D) must share (H, D), got "
                         f"{tuple(q.shape)} and {tuple(k.shape)}")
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
        full = torch.matmul(q_pad, k_pad)  # (B, H, Qmax, Kmax)
        logits = full[layout.qbatch[:, None], :, q_rank[:, None], layout.local]  # (Q, L, H)
    return logits.masked_fill(~layout.valid[:, :, None], 0.0)


def local_attention_values(weights: torch.Tensor, v: torch.Tensor, index_pair: torch.Tensor,
                           index_pair_batch: torch.Tensor, key_batch_cnt: torch.Tensor,
                           kernel: LocalAttentionKernel = "auto") -> torch.Tensor:
    """Weighted sums of every query's listed values.

    Args:
        weights: ``(Q, L, H)`` float (e.g. softmax probabilities); entries at -1 indices are ignored.
        v: ``(K, H, Dv)`` float values, stacked by sample.
        index_pair, index_pair_batch, key_batch_cnt, kernel: as in :func:`local_attention_weights`.

    Returns:
        ``(Q, H, Dv)``. Differentiable in ``weights`` and ``v``. A listed key that appears twice counts
        twice (as in the CUDA op).
    """
    if weights.dim() != 3 or v.dim() != 3 or weights.shape[2] != v.shape[1]:
        raise ValueError(f"local_attention_values: weights (Q, L, H) and v (K, H, Dv) must share H, got "
                         f"{tuple(weights.shape)} and {tuple(v.shape)}")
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
    qb = layout.qbatch[:, None].expand_as(layout.local)
    qr = q_rank[:, None].expand_as(layout.local)
    w_full = w.new_zeros(b, qmax, kmax, h).index_put((qb, qr, layout.local), w, accumulate=True)
    out = torch.matmul(w_full.permute(0, 3, 1, 2), v_pad)  # (B, H, Qmax, Dv)
    return out.permute(0, 2, 1, 3)[layout.qbatch, q_rank]  # (Q, H, Dv)


def attention_weight_computation(query_batch_cnt, key_batch_cnt, index_pair_batch, index_pair,
                                 query_features, key_features, kernel: LocalAttentionKernel = "auto"):
    """Upstream ``attention_utils_v2.attention_weight_computation`` argument order; see
    :func:`local_attention_weights`. ``query_batch_cnt`` is not needed and is ignored."""
    return local_attention_weights(query_features, key_features, index_pair, index_pair_batch, key_batch_cnt,
                                   kernel=kernel)


def attention_value_computation(query_batch_cnt, key_batch_cnt, index_pair_batch, index_pair,
                                attn_weight, value_features, kernel: LocalAttentionKernel = "auto"):
    """Upstream ``attention_utils_v2.attention_value_computation`` argument order; see
    :func:`local_attention_values`. ``query_batch_cnt`` is not needed and is ignored."""
    return local_attention_values(attn_weight, value_features, index_pair, index_pair_batch, key_batch_cnt,
                                  kernel=kernel)
