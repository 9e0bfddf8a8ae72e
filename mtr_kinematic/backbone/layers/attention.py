"""Multi-head attention modules with MTR's parameter layout.

* :class:`MultiheadAttention`: dense attention over ``(L, N, E)`` sequences (``torch.nn.MultiheadAttention``
  semantics plus MTR's ``without_weight`` switch and a value width ``vdim`` that may differ from
  ``embed_dim``). Used by the decoder's self- and object cross-attention and by the encoder when
  ``USE_LOCAL_ATTN`` is False.
* :class:`MultiheadAttentionLocal`: attention of stacked queries over a per-query list of key indices
  (``index_pair``, -1 = no key), the pure-PyTorch replacement of MTR's ``attention_cuda`` path.

Parameter names and shapes (``in_proj_weight``, ``in_proj_bias``, ``q/k/v_proj_weight``, ``bias_k``,
``bias_v``, ``out_proj.weight``, ``out_proj.bias``) are the checkpoint format and match upstream.
With ``without_weight=True`` only ``out_proj`` exists: queries/keys/values are used as given.
"""

from __future__ import annotations

import math
from typing import Optional

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.nn.init import constant_, xavier_normal_, xavier_uniform_

from ..kernels import UsesKernels, form
from ..ops.local_attention import LocalAttentionCall, LocalAttentionKernel
from .dropout import dropout

__all__ = ["MultiheadAttention", "MultiheadAttentionLocal"]

Tensor = torch.Tensor


def _check_heads(embed_dim: int, num_heads: int, vdim: int, where: str) -> None:
    if num_heads <= 0 or embed_dim % num_heads != 0:
        raise ValueError(f"{where}: embed_dim={embed_dim} must be a positive multiple of num_heads={num_heads}")
    if vdim % num_heads != 0:
        raise ValueError(f"{where}: vdim={vdim} must be a multiple of num_heads={num_heads}")


def _as_additive_mask(mask: Tensor, dtype: torch.dtype) -> Tensor:
    """Bool/uint8 'True = blocked' masks become 0/-inf float masks; float masks pass through."""
    if mask.dtype in (torch.bool, torch.uint8):
        return torch.zeros(mask.shape, dtype=dtype, device=mask.device).masked_fill_(mask.bool(), float("-inf"))
    if not mask.is_floating_point():
        raise TypeError(f"attention mask must be bool, uint8 or float, got {mask.dtype}")
    return mask.to(dtype)


class MultiheadAttention(UsesKernels, nn.Module):
    """Dense multi-head attention (sequence-first by default).

    Args:
        embed_dim: width ``E`` of queries and keys (split over heads).
        num_heads: number of heads ``H``; ``E`` and ``vdim`` must be multiples of it.
        dropout: dropout on the attention probabilities (training only).
        bias: in/out projection biases.
        add_bias_kv: learnable key/value rows appended to the keys.
        add_zero_attn: a zero key/value row appended to the keys.
        kdim, vdim: key and value widths (default ``embed_dim``). ``out_proj`` is ``Linear(vdim, vdim)``.
        batch_first: inputs are ``(N, L, E)`` instead of ``(L, N, E)``.
        without_weight: no input projections (only ``out_proj``); q/k/v are used as given.
    """

    def __init__(
        self,
        embed_dim,
        num_heads,
        dropout=0.0,
        bias=True,
        add_bias_kv=False,
        add_zero_attn=False,
        kdim=None,
        vdim=None,
        batch_first=False,
        device=None,
        dtype=None,
        without_weight=False,
    ) -> None:
        super().__init__()
        factory = {"device": device, "dtype": dtype}
        self.embed_dim = int(embed_dim)
        self.kdim = int(kdim) if kdim is not None else self.embed_dim
        self.vdim = int(vdim) if vdim is not None else self.embed_dim
        self._qkv_same_embed_dim = self.kdim == self.embed_dim and self.vdim == self.embed_dim
        self.num_heads = int(num_heads)
        self.dropout = float(dropout)
        self.batch_first = bool(batch_first)
        _check_heads(self.embed_dim, self.num_heads, self.vdim, "MultiheadAttention")
        self.head_dim = self.embed_dim // self.num_heads
        self.without_weight = bool(without_weight)
        self.add_zero_attn = bool(add_zero_attn)

        e = self.embed_dim
        if self._qkv_same_embed_dim:
            self.in_proj_weight = nn.Parameter(torch.empty((3 * e, e), **factory))
            self.register_parameter("q_proj_weight", None)
            self.register_parameter("k_proj_weight", None)
            self.register_parameter("v_proj_weight", None)
        else:
            self.q_proj_weight = nn.Parameter(torch.empty((e, e), **factory))
            self.k_proj_weight = nn.Parameter(torch.empty((e, self.kdim), **factory))
            self.v_proj_weight = nn.Parameter(torch.empty((e, self.vdim), **factory))
            self.register_parameter("in_proj_weight", None)
        if bias:
            self.in_proj_bias = nn.Parameter(torch.empty(3 * e, **factory))
        else:
            self.register_parameter("in_proj_bias", None)
        self.out_proj = nn.Linear(self.vdim, self.vdim, bias=bias, **factory)
        if add_bias_kv:
            self.bias_k = nn.Parameter(torch.empty((1, 1, e), **factory))
            self.bias_v = nn.Parameter(torch.empty((1, 1, self.vdim), **factory))
        else:
            self.register_parameter("bias_k", None)
            self.register_parameter("bias_v", None)

        if self.without_weight:
            for name in (
                "in_proj_weight",
                "q_proj_weight",
                "k_proj_weight",
                "v_proj_weight",
                "in_proj_bias",
                "bias_k",
                "bias_v",
            ):
                self.register_parameter(name, None)
            if self.out_proj.bias is not None:
                constant_(self.out_proj.bias, 0.0)
        else:
            self._reset_parameters()

    def _reset_parameters(self) -> None:
        for w in (self.in_proj_weight, self.q_proj_weight, self.k_proj_weight, self.v_proj_weight):
            if w is not None:
                xavier_uniform_(w)
        if self.in_proj_bias is not None:
            constant_(self.in_proj_bias, 0.0)
            if self.out_proj.bias is not None:
                constant_(self.out_proj.bias, 0.0)
        for b in (self.bias_k, self.bias_v):
            if b is not None:
                xavier_normal_(b)

    def _project(self, query: Tensor, key: Tensor, value: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        e = self.embed_dim
        b_q = b_k = b_v = None
        if self.in_proj_bias is not None:
            b_q, b_k, b_v = self.in_proj_bias.split([e, e, e])
        if self.in_proj_weight is not None:
            w_q, w_k, w_v = self.in_proj_weight.split([e, e, e])
        elif self.q_proj_weight is not None:
            w_q, w_k, w_v = self.q_proj_weight, self.k_proj_weight, self.v_proj_weight
        else:
            return query, key, value
        return F.linear(query, w_q, b_q), F.linear(key, w_k, b_k), F.linear(value, w_v, b_v)

    def forward(
        self,
        query: Tensor,
        key: Tensor,
        value: Tensor,
        key_padding_mask: Optional[Tensor] = None,
        need_weights: bool = True,
        attn_mask: Optional[Tensor] = None,
    ) -> tuple[Tensor, Optional[Tensor]]:
        """Attend ``query`` to ``key``/``value``.

        Args:
            query: ``(L, N, E)`` (``(N, L, E)`` if ``batch_first``).
            key: ``(S, N, kdim)``; with ``without_weight`` its width must be ``E``.
            value: ``(S, N, vdim)``.
            key_padding_mask: ``(N, S)``, True (or non-zero) = ignore that key; float masks are added.
            need_weights: also return the head-averaged attention probabilities.
            attn_mask: ``(L, S)`` or ``(N * H, L, S)``, bool (True = blocked) or additive float.

        Returns:
            ``(output (L, N, vdim), weights (N, L, S) or None)``. A query whose keys are all masked
            gets NaN, as in ``torch.nn.MultiheadAttention`` and upstream MTR.
        """
        if self.batch_first:
            query, key, value = (t.transpose(0, 1) for t in (query, key, value))
        tgt_len, bsz, _ = query.shape
        if query.shape[-1] != self.embed_dim:
            raise ValueError(f"MultiheadAttention: query width {query.shape[-1]} != embed_dim {self.embed_dim}")
        if key.shape[:2] != value.shape[:2]:
            raise ValueError(
                f"MultiheadAttention: key {tuple(key.shape)} and value {tuple(value.shape)} must share (S, N)"
            )
        h, dq, dv = self.num_heads, self.head_dim, self.vdim // self.num_heads

        q, k, v = self._project(query, key, value)
        mask = None
        if attn_mask is not None:
            mask = _as_additive_mask(attn_mask, q.dtype)
            if mask.dim() == 2:
                if mask.shape != (tgt_len, key.shape[0]):
                    raise RuntimeError(f"2-D attn_mask must be {(tgt_len, key.shape[0])}, got {tuple(mask.shape)}")
                mask = mask.unsqueeze(0)
            elif mask.dim() == 3:
                if mask.shape != (bsz * h, tgt_len, key.shape[0]):
                    raise RuntimeError(
                        f"3-D attn_mask must be {(bsz * h, tgt_len, key.shape[0])}, got {tuple(mask.shape)}"
                    )
            else:
                raise RuntimeError(f"attn_mask must be 2-D or 3-D, got {mask.dim()}-D")
        kpm = key_padding_mask
        if self.bias_k is not None and self.bias_v is not None:
            k = torch.cat([k, self.bias_k.expand(1, bsz, -1)])
            v = torch.cat([v, self.bias_v.expand(1, bsz, -1)])
            mask = F.pad(mask, (0, 1)) if mask is not None else None
            kpm = F.pad(kpm, (0, 1)) if kpm is not None else None

        q = q.reshape(tgt_len, bsz * h, dq).transpose(0, 1)
        k = k.reshape(k.shape[0], bsz * h, dq).transpose(0, 1)
        v = v.reshape(v.shape[0], bsz * h, dv).transpose(0, 1)
        if self.add_zero_attn:
            k = torch.cat([k, k.new_zeros(bsz * h, 1, dq)], dim=1)
            v = torch.cat([v, v.new_zeros(bsz * h, 1, dv)], dim=1)
            mask = F.pad(mask, (0, 1)) if mask is not None else None
            kpm = F.pad(kpm, (0, 1)) if kpm is not None else None
        src_len = k.shape[1]

        if kpm is not None:
            if kpm.shape != (bsz, src_len):
                raise ValueError(f"key_padding_mask must be {(bsz, src_len)}, got {tuple(kpm.shape)}")
            kpm_add = _as_additive_mask(kpm, q.dtype).view(bsz, 1, 1, src_len).expand(-1, h, -1, -1)
            kpm_add = kpm_add.reshape(bsz * h, 1, src_len)
            mask = kpm_add if mask is None else mask + kpm_add

        logits = torch.bmm(q / math.sqrt(dq), k.transpose(1, 2))  # (N*H, L, S)
        if mask is not None:
            logits = logits + mask
        probs = F.softmax(logits, dim=-1)
        if self.training and self.dropout > 0.0:
            probs = dropout(probs, self.dropout, kernels=self.kernels)
        out = torch.bmm(probs, v).transpose(0, 1).reshape(tgt_len, bsz, self.vdim)
        out = self.out_proj(out)
        weights = probs.view(bsz, h, tgt_len, src_len).sum(dim=1) / h if need_weights else None
        if self.batch_first:
            out = out.transpose(0, 1)
        return out, weights


class MultiheadAttentionLocal(UsesKernels, nn.Module):
    """Multi-head attention of each query over its own list of keys (MTR's local attention).

    Queries and keys are *stacked* over the samples of a batch: query ``i`` belongs to sample
    ``index_pair_batch[i]`` and ``index_pair[i, j]`` is a key index *local to that sample* (key
    ``offset[b] + index_pair[i, j]`` of the stacked keys, ``offset = cumsum(key_batch_cnt)`` exclusive),
    ``-1`` meaning "no key". The weight/value products run in pure PyTorch (see
    :mod:`mtr_kinematic.backbone.ops.local_attention`).

    Args:
        embed_dim: width of queries and keys.
        num_heads: number of heads.
        dropout: dropout on the attention probabilities (training only).
        without_weight: no input projection (only ``out_proj``).
        version: accepted for upstream compatibility (``'v1'`` or ``'v2'``); both give the same result.
        vdim: value width (default ``embed_dim``); ``out_proj`` is ``Linear(vdim, vdim)``.
        kernel: how the local products are computed: ``'gather'`` (gather the listed keys; best for
            short lists), ``'dense'`` (per-sample dense products, then pick the listed entries; best when
            the list covers a large share of the sample's keys) or ``'auto'`` (choose per call from the
            list length and the keys per sample). Not part of the checkpoint.
    """

    def __init__(
        self,
        embed_dim,
        num_heads,
        dropout=0.0,
        without_weight=False,
        version="v2",
        vdim=None,
        kernel: LocalAttentionKernel = "auto",
    ):
        super().__init__()
        if version not in ("v1", "v2"):
            raise ValueError(f"MultiheadAttentionLocal: version must be 'v1' or 'v2', got {version!r}")
        if kernel not in ("auto", "gather", "dense"):
            raise ValueError(f"MultiheadAttentionLocal: kernel must be 'auto', 'gather' or 'dense', got {kernel!r}")
        self.embed_dim = int(embed_dim)
        self.vdim = int(vdim) if vdim is not None else self.embed_dim
        self.num_heads = int(num_heads)
        self.dropout = float(dropout)
        _check_heads(self.embed_dim, self.num_heads, self.vdim, "MultiheadAttentionLocal")
        self.head_dim = self.embed_dim // self.num_heads
        self.attention_version = version
        self.kernel = kernel
        self.without_weight = bool(without_weight)

        self.in_proj_weight = nn.Parameter(torch.empty(3 * self.embed_dim, self.embed_dim))
        self.in_proj_bias = nn.Parameter(torch.empty(3 * self.embed_dim))
        self.out_proj = nn.Linear(self.vdim, self.vdim, bias=True)
        if self.without_weight:
            self.register_parameter("in_proj_weight", None)
            self.register_parameter("in_proj_bias", None)
            constant_(self.out_proj.bias, 0.0)
        else:
            xavier_uniform_(self.in_proj_weight)
            constant_(self.in_proj_bias, 0.0)
            constant_(self.out_proj.bias, 0.0)

    def forward(
        self,
        query: Tensor,
        key: Tensor,
        value: Tensor,
        index_pair: Tensor,
        query_batch_cnt: Optional[Tensor],
        key_batch_cnt: Tensor,
        index_pair_batch: Tensor,
        attn_mask: Optional[Tensor] = None,
        vdim: Optional[int] = None,
        relative_atten_weights: Optional[Tensor] = None,
        ctx_rpe_query=None,
        ctx_rpe_key=None,
        ctx_rpe_value=None,
        rpe_distance=None,
        need_weights: bool = True,
        dense_layout: Optional[tuple[int, int]] = None,
        **kwargs,
    ) -> tuple[Tensor, Optional[Tensor]]:
        """Local attention over stacked tokens.

        Args:
            query: ``(Q, E)`` stacked queries.
            key: ``(K, E)`` stacked keys.
            value: ``(K, vdim)`` stacked values (``vdim`` defaults to ``E``).
            index_pair: ``(Q, L)`` int, key index local to the query's sample, -1 = none.
            query_batch_cnt: ``(B,)`` queries per sample (not needed; kept for the upstream signature).
            key_batch_cnt: ``(B,)`` int, keys per sample.
            index_pair_batch: ``(Q,)`` int, sample of each query.
            attn_mask: ``(Q, L)``, True/non-zero = additionally blocked.
            vdim: value width of this call (default ``E``).
            relative_atten_weights: ``(Q, L, H)`` added to the logits.
            ctx_rpe_*, rpe_distance: contextual relative position encodings; not supported (MTR does not
                use them).
            need_weights: also return the weights. ``False`` lets the dense kernel's case run as one masked
                dense attention (:func:`~mtr_kinematic.backbone.kernels.cpu.local_attention.masked_dense_attention`:
                no gathered logits, same outputs up to float summation order) and returns ``None`` weights.
            dense_layout: ``(queries per sample, keys per sample)`` when every sample holds exactly that many
                queries (sorted by sample) and keys and no query lists a key twice (the map decoder's layout); the
                ``device`` kernels then run the attention as batched dense products
                (:func:`~mtr_kinematic.backbone.kernels.device.local_attention.dense_layout_attention`). Ours; upstream ignores it.
            **kwargs: ignored (e.g. ``key_padding_mask=None`` passed by encoder layers).

        Returns:
            ``(output (Q, vdim), weights (Q, L) or None)``; weights are the probabilities summed over heads
            and divided by ``H``. Entries with index -1 get probability 0; a query with no key gets output 0
            (as the CUDA kernel, which skips -1 entries) and weights 0 (upstream: NaN).
        """
        if ctx_rpe_query is not None or ctx_rpe_key is not None or ctx_rpe_value is not None:
            raise NotImplementedError("MultiheadAttentionLocal: ctx_rpe_* encodings are not supported")
        total_q, embed_dim = query.shape
        if embed_dim != self.embed_dim:
            raise ValueError(f"MultiheadAttentionLocal: query width {embed_dim} != embed_dim {self.embed_dim}")
        if vdim is None:
            if key.shape != value.shape:
                raise ValueError(
                    f"MultiheadAttentionLocal: key {tuple(key.shape)} and value {tuple(value.shape)} differ; pass vdim="
                )
            vdim = embed_dim
        if vdim % self.num_heads != 0:
            raise ValueError(f"MultiheadAttentionLocal: vdim={vdim} must be a multiple of num_heads={self.num_heads}")
        h = self.num_heads
        scaling = float(self.head_dim) ** -0.5
        path = self.kernel_path(query)
        if self.without_weight:
            q, k, v = query * scaling, key, value
        elif path == "reference":  # upstream's order: project, then scale
            e = self.embed_dim
            w_q, w_k, w_v = self.in_proj_weight.split([e, e, e])
            b_q, b_k, b_v = self.in_proj_bias.split([e, e, e])
            q, k, v = F.linear(query, w_q, b_q) * scaling, F.linear(key, w_k, b_k), F.linear(value, w_v, b_v)
        else:
            e = self.embed_dim
            w_q, w_k, w_v = self.in_proj_weight.split([e, e, e])
            b_q, b_k, b_v = self.in_proj_bias.split([e, e, e])
            # the scaling folded into the (E, E) weights instead of a pass over the (Q, E) output: the same
            # numbers when it is a power of two (head width 64: 1/8), else up to rounding
            q = F.linear(query, w_q * scaling, b_q * scaling)
            k = F.linear(key, w_k, b_k)
            v = F.linear(value, w_v, b_v)
        q = q.reshape(total_q, h, self.head_dim)
        k = k.reshape(-1, h, self.head_dim)
        v = v.reshape(-1, h, vdim // h)

        call = LocalAttentionCall(
            q,
            k,
            v,
            index_pair,
            index_pair_batch,
            key_batch_cnt,
            blocked=attn_mask,
            relative_weights=relative_atten_weights,
            dropout_p=self.dropout,
            training=self.training,
            need_weights=need_weights,
            dense_layout=dense_layout,
            kernel=self.kernel,
        )
        out, probs = form("local_attention", path)(call)
        out = F.linear(out.reshape(total_q, vdim), self.out_proj.weight, self.out_proj.bias)
        return out, (probs.sum(dim=-1) / h if need_weights and probs is not None else None)
