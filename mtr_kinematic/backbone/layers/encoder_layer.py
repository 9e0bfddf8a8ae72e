"""Transformer encoder layer (self-attention + FFN) with MTR's module names.

``use_local_attn=True``: self-attention over stacked tokens, each attending to its own key list
(``MultiheadAttentionLocal``; inputs ``(T, d)``). ``use_local_attn=False``: dense attention over a
sequence-first batch (``MultiheadAttention``; inputs ``(S, B, d)`` with a key padding mask).
"""

from __future__ import annotations

from typing import Callable, Optional

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..kernels import UsesKernels
from .attention import MultiheadAttention, MultiheadAttentionLocal
from .dropout import Dropout
from .feed_forward import feed_forward

__all__ = ["TransformerEncoderLayer", "get_activation_fn"]

_ACTIVATIONS: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {"relu": F.relu, "gelu": F.gelu, "glu": F.glu}


def get_activation_fn(activation: str) -> Callable[[torch.Tensor], torch.Tensor]:
    """``'relu' | 'gelu' | 'glu'`` -> the functional activation."""
    try:
        return _ACTIVATIONS[activation]
    except KeyError:
        raise ValueError(f"activation must be one of {sorted(_ACTIVATIONS)}, got {activation!r}") from None


class TransformerEncoderLayer(UsesKernels, nn.Module):
    """Post-norm (default) or pre-norm transformer encoder layer.

    Args:
        d_model: token width.
        nhead: attention heads.
        dim_feedforward: FFN hidden width (MTR uses ``4 * d_model``).
        dropout: dropout on attention probabilities, the FFN hidden layer and both residual branches.
        activation: FFN activation name.
        normalize_before: pre-norm variant (not used by MTR's configs).
        use_local_attn: local (index-list) attention instead of dense attention.
    """

    def __init__(
        self,
        d_model,
        nhead,
        dim_feedforward=2048,
        dropout=0.1,
        activation="relu",
        normalize_before=False,
        use_local_attn=False,
    ):
        super().__init__()
        self.use_local_attn = bool(use_local_attn)
        if self.use_local_attn:
            self.self_attn = MultiheadAttentionLocal(d_model, nhead, dropout=dropout)
        else:
            self.self_attn = MultiheadAttention(d_model, nhead, dropout=dropout)
        self.linear1 = nn.Linear(d_model, dim_feedforward)
        self.dropout = Dropout(dropout)
        self.linear2 = nn.Linear(dim_feedforward, d_model)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.dropout1 = Dropout(dropout)
        self.dropout2 = Dropout(dropout)
        self.activation = get_activation_fn(activation)
        self.normalize_before = bool(normalize_before)

    @staticmethod
    def with_pos_embed(tensor: torch.Tensor, pos: Optional[torch.Tensor]) -> torch.Tensor:
        return tensor if pos is None else tensor + pos

    def _attend(
        self,
        qk: torch.Tensor,
        value: torch.Tensor,
        src_mask,
        src_key_padding_mask,
        index_pair,
        query_batch_cnt,
        key_batch_cnt,
        index_pair_batch,
    ) -> torch.Tensor:
        if self.use_local_attn:
            if index_pair is None or key_batch_cnt is None or index_pair_batch is None:
                raise ValueError(
                    "TransformerEncoderLayer(use_local_attn=True) needs index_pair, key_batch_cnt and index_pair_batch"
                )
            return self.self_attn(
                qk,
                qk,
                value,
                index_pair=index_pair,
                query_batch_cnt=query_batch_cnt,
                key_batch_cnt=key_batch_cnt,
                index_pair_batch=index_pair_batch,
                attn_mask=src_mask,
                need_weights=False,
            )[0]
        return self.self_attn(
            qk, qk, value, attn_mask=src_mask, key_padding_mask=src_key_padding_mask, need_weights=False
        )[0]

    def _feed_forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.activation is F.relu:  # the hidden layer recomputed in backward instead of kept (feed_forward.py)
            return feed_forward(
                x, self.linear1, self.linear2, self.dropout.p, self.dropout.training, kernels=self.kernels
            )
        return self.linear2(self.dropout(self.activation(self.linear1(x))))

    def forward(
        self,
        src: torch.Tensor,
        src_mask: Optional[torch.Tensor] = None,
        src_key_padding_mask: Optional[torch.Tensor] = None,
        pos: Optional[torch.Tensor] = None,
        index_pair: Optional[torch.Tensor] = None,
        query_batch_cnt: Optional[torch.Tensor] = None,
        key_batch_cnt: Optional[torch.Tensor] = None,
        index_pair_batch: Optional[torch.Tensor] = None,
    ) -> torch.Tensor:
        """One encoder layer.

        Args:
            src: ``(T, d)`` stacked tokens (local) or ``(S, B, d)`` (dense).
            src_mask: local: ``(T, L)`` extra blocked pairs; dense: ``(S, S)`` / ``(B*H, S, S)`` mask.
            src_key_padding_mask: dense only, ``(B, S)``, True = padding token.
            pos: positional embedding added to queries and keys (same shape as ``src``).
            index_pair, query_batch_cnt, key_batch_cnt, index_pair_batch: local attention layout (see
                :class:`MultiheadAttentionLocal`).

        Returns:
            Same shape as ``src``.
        """
        args = (src_mask, src_key_padding_mask, index_pair, query_batch_cnt, key_batch_cnt, index_pair_batch)
        if self.normalize_before:
            # Upstream's pre-norm variant attends with the *un-normalised* src as value; kept as is.
            qk = self.with_pos_embed(self.norm1(src), pos)
            src = src + self.dropout1(self._attend(qk, src, *args))
            return src + self.dropout2(self._feed_forward(self.norm2(src)))
        qk = self.with_pos_embed(src, pos)
        src = self.norm1(src + self.dropout1(self._attend(qk, src, *args)))
        return self.norm2(src + self.dropout2(self._feed_forward(src)))
