"""Local (index-list) attention products in pure PyTorch, replacing MTR's ``attention_cuda`` op.

Layout (upstream's): queries ``q (Q, H, D)`` and keys/values ``k (K, H, D)``, ``v (K, H, Dv)`` are
stacked over the samples of a batch; ``index_pair (Q, L)`` lists, for every query, key indices *local to
the query's sample* ``b = index_pair_batch[i]``, i.e. stacked key ``offset[b] + index_pair[i, j]`` with
``offset`` the exclusive cumsum of ``key_batch_cnt``; ``-1`` means "no key".

* :func:`local_attention_weights`: ``(Q, L, H)`` dot products ``<q_i, k_{idx}>``, 0 at -1 entries.
* :func:`local_attention_values`: ``(Q, H, Dv)`` = sum over the listed keys of weight * value, -1 entries
  skipped (so a query with no key gets 0).

The forms (:mod:`..kernels`) of the two products and of the whole attention of a layer (op ``local_attention``):
``reference`` (here) gathers the listed keys by advanced indexing, autograd throughout; ``device``
(:mod:`..kernels.device.local_attention`) gathers with one ``index_select`` and recomputes the gathered keys in
backward, and runs the map decoder's regular layout as batched dense products; ``cpu``
(:mod:`..kernels.cpu.local_attention`) has the blocked ``'gather'`` and the per-sample ``'dense'`` kernels, chosen by
:func:`choose_kernel`:

``'auto'`` picks ``'dense'`` when ``Kmax <= DENSE_RATIO * L`` (see ``benchmarks/bench_local_attention.py``
for the measurements behind it), ``'gather'`` otherwise.
"""

from __future__ import annotations

from typing import Literal, NamedTuple, Optional

import torch
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint

from ..kernels import form, register_form, requested_kernels, resolve_path
from ._compat import eager_only

__all__ = [
    "DENSE_RATIO",
    "LocalAttentionCall",
    "LocalAttentionKernel",
    "attention_value_computation",
    "attention_weight_computation",
    "choose_kernel",
    "gathered_attention",
    "local_attention_values",
    "local_attention_weights",
    "values_by_gather",
    "weights_by_gather",
]

LocalAttentionKernel = Literal["auto", "gather", "dense"]

#: ``'auto'`` uses the dense kernel when the keys per sample are at most this many times the list length.
DENSE_RATIO = 8


def choose_kernel(kernel: LocalAttentionKernel, list_len: int, key_batch_cnt: torch.Tensor) -> str:
    """Resolve ``'auto'`` to ``'gather'`` or ``'dense'`` (the cpu form's kernels; see the module docstring)."""
    if kernel in ("gather", "dense"):
        return kernel
    if kernel != "auto":
        raise ValueError(f"local attention kernel must be 'auto', 'gather' or 'dense', got {kernel!r}")
    kmax = int(key_batch_cnt.max()) if key_batch_cnt.numel() else 0
    return "dense" if kmax <= DENSE_RATIO * max(1, list_len) else "gather"


@eager_only  # data-dependent shapes and Python loops: always eager (a graph break)
def local_attention_weights(
    q: torch.Tensor,
    k: torch.Tensor,
    index_pair: torch.Tensor,
    index_pair_batch: torch.Tensor,
    key_batch_cnt: torch.Tensor,
    kernel: LocalAttentionKernel = "auto",
    zero_invalid: bool = True,
    kernels: str = "auto",
) -> torch.Tensor:
    """Dot products of every query with its listed keys.

    Args:
        q: ``(Q, H, D)`` float queries (already scaled if wanted).
        k: ``(K, H, D)`` float keys, stacked by sample.
        index_pair: ``(Q, L)`` int, local key index or -1.
        index_pair_batch: ``(Q,)`` int, sample of every query.
        key_batch_cnt: ``(B,)`` int, keys per sample (``sum == K``).
        kernel: ``'gather'``, ``'dense'`` or ``'auto'``.
        zero_invalid: write 0 at the -1 entries (as the CUDA op); ``False`` leaves unspecified finite values
            there (for a caller that masks them anyway).
        kernels: the requested kernel path (one of :data:`..kernels.KERNELS`).

    Returns:
        ``(Q, L, H)`` with 0 at -1 entries (as the CUDA op). Differentiable in ``q`` and ``k``.
    """
    if q.dim() != 3 or k.dim() != 3 or q.shape[1:] != k.shape[1:]:
        raise ValueError(
            f"local_attention_weights: q (Q, H, D) and k (K, H, D) must share (H, D), got "
            f"{tuple(q.shape)} and {tuple(k.shape)}"
        )
    run = form("local_attention_weights", resolve_path(kernels, q))
    return run(q, k, index_pair, index_pair_batch, key_batch_cnt, kernel, zero_invalid)


@eager_only  # data-dependent shapes and Python loops: always eager (a graph break)
def local_attention_values(
    weights: torch.Tensor,
    v: torch.Tensor,
    index_pair: torch.Tensor,
    index_pair_batch: torch.Tensor,
    key_batch_cnt: torch.Tensor,
    kernel: LocalAttentionKernel = "auto",
    kernels: str = "auto",
) -> torch.Tensor:
    """Weighted sums of every query's listed values.

    Args:
        weights: ``(Q, L, H)`` float (e.g. softmax probabilities); entries at -1 indices are ignored.
        v: ``(K, H, Dv)`` float values, stacked by sample.
        index_pair, index_pair_batch, key_batch_cnt, kernel, kernels: as in :func:`local_attention_weights`.

    Returns:
        ``(Q, H, Dv)``. Differentiable in ``weights`` and ``v``. A listed key that appears twice counts
        twice (as in the CUDA op).
    """
    if weights.dim() != 3 or v.dim() != 3 or weights.shape[2] != v.shape[1]:
        raise ValueError(
            f"local_attention_values: weights (Q, L, H) and v (K, H, Dv) must share H, got "
            f"{tuple(weights.shape)} and {tuple(v.shape)}"
        )
    run = form("local_attention_values", resolve_path(kernels, weights))
    return run(weights, v, index_pair, index_pair_batch, key_batch_cnt, kernel)


def _stacked_rows(
    index_pair: torch.Tensor, index_pair_batch: torch.Tensor, key_batch_cnt: torch.Tensor, num_keys: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(rows (Q, L) int64, valid (Q, L) bool)``: the stacked key row of every listed entry (``offset[b] + index``)
    and which entries are listed; a -1 entry points at its sample's first key row (any row would do: it is masked),
    or at row 0 when there are no keys at all (the caller's products then see an empty key set)."""
    device = index_pair.device
    counts = key_batch_cnt.to(device=device, dtype=torch.long).reshape(-1)
    offsets = counts.cumsum(0) - counts
    valid = index_pair >= 0
    rows = offsets.index_select(0, index_pair_batch.to(device=device, dtype=torch.long))[
        :, None
    ] + index_pair.long().clamp_min(0)
    if num_keys == 0:
        rows = torch.zeros_like(rows)
    return rows, valid


def _gather_keys(x: torch.Tensor, rows: torch.Tensor, by_index: bool) -> torch.Tensor:
    """``x (K, H, C)`` at ``rows (Q, L)`` -> ``(Q, L, H, C)``: ``x[rows]`` (advanced indexing; the reference form) or
    one ``index_select`` of the flat rows (the device form: its backward is one ``index_add_``). With no keys
    (``K == 0``) a zero tensor that keeps the graph."""
    if x.shape[0] == 0:
        return x.new_zeros(*rows.shape, *x.shape[1:]) + 0.0 * x.sum()
    if by_index:
        return x.index_select(0, rows.reshape(-1)).view(*rows.shape, *x.shape[1:])
    return x[rows]


def _gathered_weights(q: torch.Tensor, k: torch.Tensor, rows: torch.Tensor, gather_by_index: bool) -> torch.Tensor:
    """``(Q, H, D)`` queries x their listed keys -> ``(Q, L, H)`` dot products (autograd throughout)."""
    dtype = torch.promote_types(q.dtype, k.dtype)  # mixed under autocast
    keys = _gather_keys(k.to(dtype), rows, gather_by_index)  # (Q, L, H, D)
    return (keys * q.to(dtype)[:, None]).sum(dim=-1)


def _gathered_values(w: torch.Tensor, v: torch.Tensor, rows: torch.Tensor, gather_by_index: bool) -> torch.Tensor:
    """``(Q, L, H)`` weights x the listed ``(K, H, Dv)`` values -> ``(Q, H, Dv)`` (autograd throughout)."""
    dtype = torch.promote_types(w.dtype, v.dtype)
    values = _gather_keys(v.to(dtype), rows, gather_by_index)  # (Q, L, H, Dv)
    return (w.to(dtype)[..., None] * values).sum(dim=1)


def gathered_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    index_pair: torch.Tensor,
    index_pair_batch: torch.Tensor,
    key_batch_cnt: torch.Tensor,
    blocked: Optional[torch.Tensor] = None,
    relative_weights: Optional[torch.Tensor] = None,
    dropout_p: float = 0.0,
    training: bool = False,
    gather_by_index: bool = False,
    recompute: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Softmax attention of every query over its listed keys, by gathering them (the ``reference`` form of local
    attention, and the ``device`` form where the layout is not the decoder's regular one).

    The semantics of upstream MTR's local attention: logits ``<q_i, k_j>`` (+ ``relative_weights``) over the listed
    entries, ``-inf`` at -1 and ``blocked`` entries, softmax over the list, ``F.dropout``, the weighted sum of the
    listed values; a query with no listed key gets output 0 and probabilities 0 (upstream: NaN).

    Args:
        q: ``(Q, H, D)`` queries (already scaled); k: ``(K, H, D)`` and v: ``(K, H, Dv)`` stacked by sample.
        index_pair: ``(Q, L)`` key index local to the query's sample, -1 = none; index_pair_batch: ``(Q,)`` sample of
            every query; key_batch_cnt: ``(B,)`` keys per sample.
        blocked: optional ``(Q, L)`` bool, True = entry additionally blocked.
        relative_weights: optional ``(Q, L, H)`` added to the logits.
        dropout_p, training: dropout on the probabilities (``F.dropout``).
        gather_by_index: gather with one ``index_select`` (device) instead of advanced indexing (reference).
        recompute: with autograd, keep only the inputs of the two gathered products and gather again in backward
            (``torch.utils.checkpoint``; the device form: the gathered ``(Q, L, H, D)`` keys and values are the
            largest tensors of a training step otherwise, 1.2 GB per encoder layer of the 2M config at 10 scenes).

    Returns:
        ``(out (Q, H, Dv), probs (Q, L, H))``, differentiable in q, k, v (and ``relative_weights``).
    """
    rows, valid = _stacked_rows(index_pair, index_pair_batch, key_batch_cnt, k.shape[0])
    recompute = recompute and torch.is_grad_enabled()
    logits = (
        checkpoint(_gathered_weights, q, k, rows, gather_by_index, use_reentrant=False)
        if recompute
        else _gathered_weights(q, k, rows, gather_by_index)
    )
    if relative_weights is not None:
        logits = logits + relative_weights
    masked = ~valid if blocked is None else ~valid | blocked.bool()
    no_key = masked.all(dim=1)  # (Q,): such rows keep finite logits (no NaN in forward or backward), then 0
    logits = logits.masked_fill((masked & ~no_key[:, None])[:, :, None], float("-inf"))
    probs = torch.softmax(logits, dim=1) * (~no_key).to(logits.dtype)[:, None, None]
    if training and dropout_p > 0.0:
        probs = F.dropout(probs, p=dropout_p, training=True)
    out = (
        checkpoint(_gathered_values, probs, v, rows, gather_by_index, use_reentrant=False)
        if recompute
        else _gathered_values(probs, v, rows, gather_by_index)
    )
    return out, probs


def weights_by_gather(
    q: torch.Tensor,
    k: torch.Tensor,
    index_pair: torch.Tensor,
    index_pair_batch: torch.Tensor,
    key_batch_cnt: torch.Tensor,
    zero_invalid: bool,
    gather_by_index: bool,
) -> torch.Tensor:
    """:func:`local_attention_weights` by gathering the listed keys (autograd throughout): advanced indexing (the
    ``reference`` form) or one ``index_select`` (``gather_by_index``, the ``device`` form)."""
    rows, valid = _stacked_rows(index_pair, index_pair_batch, key_batch_cnt, k.shape[0])
    logits = _gathered_weights(q, k, rows, gather_by_index)
    return logits * valid[:, :, None].to(logits.dtype) if zero_invalid else logits


def values_by_gather(
    weights: torch.Tensor,
    v: torch.Tensor,
    index_pair: torch.Tensor,
    index_pair_batch: torch.Tensor,
    key_batch_cnt: torch.Tensor,
    gather_by_index: bool,
) -> torch.Tensor:
    """:func:`local_attention_values` by gathering the listed values (as :func:`weights_by_gather`)."""
    rows, valid = _stacked_rows(index_pair, index_pair_batch, key_batch_cnt, v.shape[0])
    return _gathered_values(weights * valid[:, :, None].to(weights.dtype), v, rows, gather_by_index)


@register_form("local_attention_weights", "reference")
def reference_weights(q, k, index_pair, index_pair_batch, key_batch_cnt, kernel, zero_invalid):
    """The ``reference`` form of :func:`local_attention_weights` (``kernel`` is the cpu form's choice: unused)."""
    return weights_by_gather(q, k, index_pair, index_pair_batch, key_batch_cnt, zero_invalid, gather_by_index=False)


@register_form("local_attention_values", "reference")
def reference_values(weights, v, index_pair, index_pair_batch, key_batch_cnt, kernel):
    """The ``reference`` form of :func:`local_attention_values` (``kernel`` unused)."""
    return values_by_gather(weights, v, index_pair, index_pair_batch, key_batch_cnt, gather_by_index=False)


class LocalAttentionCall(NamedTuple):
    """The inputs of the op ``local_attention`` (what :class:`..layers.attention.MultiheadAttentionLocal` runs between
    its projections; every form takes one and returns ``(out (Q, H, Dv), probs (Q, L, H) or None)``).

    Attributes:
        q: ``(Q, H, D)`` scaled queries; k: ``(K, H, D)``; v: ``(K, H, Dv)``, stacked by sample.
        index_pair, index_pair_batch, key_batch_cnt, blocked, relative_weights: as in :func:`gathered_attention`.
        dropout_p, training: dropout on the probabilities when training.
        need_weights: whether the caller needs ``probs`` (a form may return ``None`` otherwise).
        dense_layout: ``(queries, keys)`` per sample of the map decoder's regular layout, or ``None`` (the device
            form's batched dense products).
        kernel: the cpu form's choice of products (:func:`choose_kernel`).
    """

    q: torch.Tensor
    k: torch.Tensor
    v: torch.Tensor
    index_pair: torch.Tensor
    index_pair_batch: torch.Tensor
    key_batch_cnt: torch.Tensor
    blocked: Optional[torch.Tensor]
    relative_weights: Optional[torch.Tensor]
    dropout_p: float
    training: bool
    need_weights: bool
    dense_layout: Optional[tuple[int, int]]
    kernel: LocalAttentionKernel


@register_form("local_attention", "reference")
def reference_attention(call: LocalAttentionCall) -> tuple[torch.Tensor, Optional[torch.Tensor]]:
    """The op ``local_attention``: :func:`gathered_attention` with advanced indexing, ``F.dropout`` in training."""
    return gathered_attention(
        call.q,
        call.k,
        call.v,
        call.index_pair,
        call.index_pair_batch,
        call.key_batch_cnt,
        blocked=call.blocked,
        relative_weights=call.relative_weights,
        dropout_p=call.dropout_p if call.training else 0.0,
        training=call.training,
    )


def attention_weight_computation(
    query_batch_cnt,
    key_batch_cnt,
    index_pair_batch,
    index_pair,
    query_features,
    key_features,
    kernel: LocalAttentionKernel = "auto",
):
    """Upstream ``attention_utils_v2.attention_weight_computation`` argument order; see
    :func:`local_attention_weights`. ``query_batch_cnt`` is not needed and is ignored."""
    kernels = requested_kernels("auto", where="the kernels of attention_weight_computation")
    return local_attention_weights(
        query_features, key_features, index_pair, index_pair_batch, key_batch_cnt, kernel=kernel, kernels=kernels
    )


def attention_value_computation(
    query_batch_cnt,
    key_batch_cnt,
    index_pair_batch,
    index_pair,
    attn_weight,
    value_features,
    kernel: LocalAttentionKernel = "auto",
):
    """Upstream ``attention_utils_v2.attention_value_computation`` argument order; see
    :func:`local_attention_values`. ``query_batch_cnt`` is not needed and is ignored."""
    kernels = requested_kernels("auto", where="the kernels of attention_value_computation")
    return local_attention_values(
        attn_weight, value_features, index_pair, index_pair_batch, key_batch_cnt, kernel=kernel, kernels=kernels
    )
