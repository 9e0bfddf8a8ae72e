"""The ``device`` forms of local attention: the listed keys gathered with one ``index_select`` (its backward one
``index_add_``) and, with autograd, gathered again in backward instead of kept; the map decoder's regular layout as
batched dense products (:func:`dense_layout_attention`)."""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F

from ...ops.local_attention import LocalAttentionCall, gathered_attention, values_by_gather, weights_by_gather
from .. import register_form

__all__ = ["dense_layout_attention"]


@register_form("local_attention_weights", "device")
def indexed_weights(q, k, index_pair, index_pair_batch, key_batch_cnt, kernel, zero_invalid):
    """:func:`...ops.local_attention.weights_by_gather` with one ``index_select`` (``kernel`` unused)."""
    return weights_by_gather(q, k, index_pair, index_pair_batch, key_batch_cnt, zero_invalid, gather_by_index=True)


@register_form("local_attention_values", "device")
def indexed_values(weights, v, index_pair, index_pair_batch, key_batch_cnt, kernel):
    """:func:`...ops.local_attention.values_by_gather` with one ``index_select`` (``kernel`` unused)."""
    return values_by_gather(weights, v, index_pair, index_pair_batch, key_batch_cnt, gather_by_index=True)


def dense_layout_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    index_pair: torch.Tensor,
    queries_per_sample: int,
    keys_per_sample: int,
    blocked: Optional[torch.Tensor] = None,
    dropout_p: float = 0.0,
    training: bool = False,
) -> torch.Tensor:
    """Local attention on the regular layout of MTR's map decoder as batched dense products (the ``device`` form).

    Every one of ``B`` samples holds exactly ``Qm = queries_per_sample`` queries (sorted by sample) and
    ``Km = keys_per_sample`` keys, and no query lists a key twice (the decoder's sorted union guarantees it). Each
    query's list becomes a ``(Km,)`` additive bias (``log c`` for a key listed ``c`` times: 0 once, ``-inf`` never),
    and the attention runs as ``softmax(q k^T + bias) v`` per sample and head: two batched matrix products, no
    gathered keys, autograd throughout. Equal to :func:`gathered_attention` up to summation order (dropout aside:
    its mask covers every ``(sample, head, query, key)`` entry; a listed key's entry is dropped with probability p).

    Args:
        q: ``(B * Qm, H, D)`` queries (scaled), k: ``(B * Km, H, D)``, v: ``(B * Km, H, Dv)``, sample-major.
        index_pair: ``(B * Qm, L)`` key index within the sample, -1 = none.
        blocked: optional ``(B * Qm, L)`` bool, True = entry additionally blocked.

    Returns:
        ``(B * Qm, H, Dv)``; a query without a listed key gets 0.
    """
    num_q, heads, dim = q.shape
    b, qm, km = num_q // max(1, queries_per_sample), queries_per_sample, keys_per_sample
    listed = index_pair >= 0 if blocked is None else (index_pair >= 0) & ~blocked.bool()
    column = torch.where(listed, index_pair.long(), torch.full_like(index_pair, km, dtype=torch.long))
    ones = torch.ones((), dtype=q.dtype, device=q.device).expand(column.shape)
    counts = q.new_zeros(num_q, km + 1).scatter_add_(1, column, ones)[:, :km]
    no_key = ~listed.any(dim=1)  # (B * Qm,)
    bias = counts.log_().masked_fill_(no_key[:, None], 0.0).view(b, 1, qm, km)
    logits = torch.matmul(
        q.reshape(b, qm, heads, dim).transpose(1, 2), k.reshape(b, km, heads, dim).permute(0, 2, 3, 1)
    )
    probs = torch.softmax(logits + bias, dim=-1) * (~no_key).to(q.dtype).view(b, 1, qm, 1)
    if training and dropout_p > 0.0:
        probs = F.dropout(probs, p=dropout_p, training=True)
    out = torch.matmul(probs, v.reshape(b, km, heads, v.shape[2]).transpose(1, 2))  # (B, H, Qm, Dv)
    return out.transpose(1, 2).reshape(num_q, heads, v.shape[2])


@register_form("local_attention", "device")
def device_attention(call: LocalAttentionCall) -> tuple[torch.Tensor, Optional[torch.Tensor]]:
    """The op ``local_attention``: :func:`dense_layout_attention` on the decoder's regular layout when no weights are
    needed, else :func:`...ops.local_attention.gathered_attention` by index with the gathered keys recomputed in
    backward."""
    p = call.dropout_p if call.training else 0.0
    if call.dense_layout is not None and not call.need_weights and call.relative_weights is None:
        queries, keys = call.dense_layout
        out = dense_layout_attention(
            call.q,
            call.k,
            call.v,
            call.index_pair,
            queries,
            keys,
            blocked=call.blocked,
            dropout_p=p,
            training=call.training,
        )
        return out, None
    return gathered_attention(
        *call[:6],
        blocked=call.blocked,
        relative_weights=call.relative_weights,
        dropout_p=p,
        training=call.training,
        gather_by_index=True,
        recompute=True,
    )
