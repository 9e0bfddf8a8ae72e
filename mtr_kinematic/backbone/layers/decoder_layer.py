"""DAB-DETR style transformer decoder layer of the MTR motion decoder.

One layer = self-attention over the motion queries, cross-attention from the queries to a key set
(the agents, dense; or the map polylines, local with an index list per query), then a feed-forward
block; every block is residual + post-LayerNorm.

Cross-attention runs at width ``2 * d_model``: per head, the query is ``[content (+ query position in
the first layer) | projected sine embedding of the query's anchor point]`` and the key is
``[key content (+ key position in the first layer) | key position]``; values stay at ``d_model``.
Parameter names are fixed by the checkpoint format (``sa_*``, ``ca_*``, ``self_attn``, ``cross_attn``,
``linear1/2``, ``norm1/2/3``).
"""

from __future__ import annotations

from typing import Callable, Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..kernels import UsesKernels
from .attention import MultiheadAttention, MultiheadAttentionLocal
from .dropout import Dropout, relu_dropout_
from .mlp import apply_to_valid

__all__ = ["TransformerDecoderLayer"]

_ACTIVATIONS: dict[str, Callable[[Tensor], Tensor]] = {"relu": F.relu, "gelu": F.gelu, "glu": F.glu}


def _interleave_heads(first: Tensor, second: Tensor, nhead: int) -> Tensor:
    """``(..., C)`` and ``(..., C)`` -> ``(..., 2C)`` with, per head h, ``[first_h | second_h]``."""
    lead = first.shape[:-1]
    width = first.shape[-1]
    a = first.reshape(*lead, nhead, width // nhead)
    b = second.reshape(*lead, nhead, width // nhead)
    return torch.cat([a, b], dim=-1).reshape(*lead, 2 * width)


class TransformerDecoderLayer(UsesKernels, nn.Module):
    """Decoder layer with self-attention, (local) cross-attention and a feed-forward block.

    Args:
        d_model: query/key/value width C.
        nhead: attention heads (C must be divisible by it).
        dim_feedforward: hidden width of the FFN (MTR uses ``4 * d_model``).
        dropout: dropout of attention weights and of the residual branches.
        activation: ``"relu"``, ``"gelu"`` or ``"glu"``.
        normalize_before: only ``False`` (post-norm) is implemented, as in MTR.
        keep_query_pos: add the query/key positions to the contents in every layer, not only the first.
        rm_self_attn_decoder: drop the self-attention block (and its parameters).
        use_local_attn: cross-attend through an index list per query (``MultiheadAttentionLocal``)
            instead of dense attention over all keys of the sample.
    """

    def __init__(
        self,
        d_model: int,
        nhead: int,
        dim_feedforward: int = 2048,
        dropout: float = 0.1,
        activation: str = "relu",
        normalize_before: bool = False,
        keep_query_pos: bool = False,
        rm_self_attn_decoder: bool = False,
        use_local_attn: bool = False,
    ) -> None:
        super().__init__()
        if d_model % nhead != 0:
            raise ValueError(f"TransformerDecoderLayer: d_model={d_model} must be divisible by nhead={nhead}")
        if activation not in _ACTIVATIONS:
            raise ValueError(
                f"TransformerDecoderLayer: activation={activation!r}; allowed values: {sorted(_ACTIVATIONS)}"
            )
        if normalize_before:
            raise ValueError(
                "TransformerDecoderLayer: normalize_before=True (pre-norm) is not implemented; MTR uses post-norm (False)"
            )

        def linear() -> nn.Linear:
            return nn.Linear(d_model, d_model)

        if not rm_self_attn_decoder:
            self.sa_qcontent_proj = linear()
            self.sa_qpos_proj = linear()
            self.sa_kcontent_proj = linear()
            self.sa_kpos_proj = linear()
            self.sa_v_proj = linear()
            self.self_attn = MultiheadAttention(d_model, nhead, dropout=dropout, vdim=d_model, without_weight=True)
            self.norm1 = nn.LayerNorm(d_model)
            self.dropout1 = Dropout(dropout)

        self.ca_qcontent_proj = linear()
        self.ca_qpos_proj = linear()
        self.ca_kcontent_proj = linear()
        self.ca_kpos_proj = linear()
        self.ca_v_proj = linear()
        self.ca_qpos_sine_proj = linear()

        self.use_local_attn = use_local_attn
        attn_cls = MultiheadAttentionLocal if use_local_attn else MultiheadAttention
        self.cross_attn = attn_cls(d_model * 2, nhead, dropout=dropout, vdim=d_model, without_weight=True)

        self.nhead = nhead
        self.rm_self_attn_decoder = rm_self_attn_decoder

        self.linear1 = nn.Linear(d_model, dim_feedforward)
        self.dropout = Dropout(dropout)
        self.linear2 = nn.Linear(dim_feedforward, d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.norm3 = nn.LayerNorm(d_model)
        self.dropout2 = Dropout(dropout)
        self.dropout3 = Dropout(dropout)

        self.activation = _ACTIVATIONS[activation]
        self.normalize_before = normalize_before
        self.keep_query_pos = keep_query_pos

    @staticmethod
    def with_pos_embed(tensor: Tensor, pos: Optional[Tensor]) -> Tensor:
        return tensor if pos is None else tensor + pos

    def _self_attention(self, tgt: Tensor, query_pos: Tensor, tgt_mask: Optional[Tensor]) -> Tensor:
        """Self-attention over the queries; ``tgt``, ``query_pos`` ``(Q, B, C)``."""
        q = self.sa_qcontent_proj(tgt) + self.sa_qpos_proj(query_pos)
        k = self.sa_kcontent_proj(tgt) + self.sa_kpos_proj(query_pos)
        v = self.sa_v_proj(tgt)
        attended = self.self_attn(q, k, value=v, attn_mask=tgt_mask, key_padding_mask=None)[0]
        return self.norm1(tgt + self.dropout1(attended))

    def forward(
        self,
        tgt: Tensor,
        memory: Tensor,
        tgt_mask: Optional[Tensor] = None,
        memory_mask: Optional[Tensor] = None,
        pos: Optional[Tensor] = None,
        query_pos: Optional[Tensor] = None,
        query_sine_embed: Optional[Tensor] = None,
        is_first: bool = False,
        memory_key_padding_mask: Optional[Tensor] = None,
        key_batch_cnt: Optional[Tensor] = None,
        index_pair: Optional[Tensor] = None,
        index_pair_batch: Optional[Tensor] = None,
        memory_valid_mask: Optional[Tensor] = None,
    ) -> Tensor:
        """Run the layer.

        Args:
            tgt: ``(Q, B, C)`` query contents.
            memory: dense: ``(K, B, C)`` keys; local: ``(B * K, C)`` keys stacked sample-major.
            tgt_mask: optional self-attention mask.
            memory_mask: optional dense cross-attention mask.
            pos: key positional embeddings, same layout as ``memory``.
            query_pos: ``(Q, B, C)`` query positional embeddings (the intention-query embedding).
            query_sine_embed: ``(Q, B, C)`` sine embedding of each query's anchor point.
            is_first: first decoder layer (positions added to the contents).
            memory_key_padding_mask: dense: ``(B, K)`` True where a key is padding.
            key_batch_cnt: local: ``(B,)`` int keys per sample.
            index_pair: local: ``(B * Q, L)`` int key indices (local to the sample) per query, -1 = none; no key
                listed twice in a row (the decoder's map collection is a sorted union): the ``device`` kernels run
                this attention on the regular layout, where a repeated key would share one dropout draw.
            index_pair_batch: local: ``(B * Q,)`` int sample of each query.
            memory_valid_mask: local: ``(B * K,)`` bool; invalid keys get zero projections.

        Returns:
            dense: ``(Q, B, C)``; local: ``(B * Q, C)`` (rows sample-major).
        """
        num_queries, batch_size, width = tgt.shape
        if not self.rm_self_attn_decoder:
            tgt = self._self_attention(tgt, query_pos, tgt_mask)

        if self.use_local_attn:
            # queries to the stacked layout (B * Q, C), sample-major
            tgt = tgt.transpose(0, 1).reshape(-1, width)
            query_pos = query_pos.transpose(0, 1).reshape(-1, width)
            query_sine_embed = query_sine_embed.transpose(0, 1).reshape(-1, width)
            valid = memory_valid_mask
        else:
            valid = None

        def keys(layer: nn.Linear, x: Tensor) -> Tensor:  # invalid local keys: zero, not the bias
            return layer(x) if valid is None else apply_to_valid(layer, x, valid, kernels=self.kernels)

        q_content = self.ca_qcontent_proj(tgt)
        k_content = keys(self.ca_kcontent_proj, memory)
        v = keys(self.ca_v_proj, memory)
        k_pos = keys(self.ca_kpos_proj, pos)

        if is_first or self.keep_query_pos:
            q = q_content + self.ca_qpos_proj(query_pos)
            k = k_content + k_pos
        else:
            q, k = q_content, k_content
        q = _interleave_heads(q, self.ca_qpos_sine_proj(query_sine_embed), self.nhead)
        k = _interleave_heads(k, k_pos, self.nhead)

        if self.use_local_attn:
            if index_pair is None or key_batch_cnt is None or index_pair_batch is None:
                raise ValueError(
                    "TransformerDecoderLayer(use_local_attn=True) needs key_batch_cnt, index_pair and index_pair_batch"
                )
            if index_pair.shape[0] != q.shape[0]:
                raise ValueError(
                    f"TransformerDecoderLayer: index_pair has {index_pair.shape[0]} rows for {q.shape[0]} queries"
                )
            query_batch_cnt = torch.full_like(key_batch_cnt, num_queries)
            attended = self.cross_attn(
                query=q,
                key=k,
                value=v,
                index_pair=index_pair,
                query_batch_cnt=query_batch_cnt,
                key_batch_cnt=key_batch_cnt,
                index_pair_batch=index_pair_batch,
                attn_mask=None,
                vdim=width,
                need_weights=False,
                dense_layout=(num_queries, memory.shape[0] // max(1, batch_size)),
            )[0]
        else:
            attended = self.cross_attn(
                query=q, key=k, value=v, attn_mask=memory_mask, key_padding_mask=memory_key_padding_mask
            )[0]

        tgt = self.norm2(tgt + self.dropout2(attended))
        hidden = self.linear1(tgt)  # fresh: the fused ReLU + dropout may overwrite it
        if self.activation is F.relu:
            ffn = self.linear2(relu_dropout_(hidden, self.dropout.p, self.dropout.training, kernels=self.kernels))
        else:
            ffn = self.linear2(self.dropout(self.activation(hidden)))
        return self.norm3(tgt + self.dropout3(ffn))
