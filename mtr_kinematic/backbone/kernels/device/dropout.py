"""The ``device`` form of the fused ReLU and dropout: the ReLU in place (a fresh Linear output is not needed by its
backward), then ``F.dropout``; plain dropout's device form is its reference, ``F.dropout`` (CUDA's
``native_dropout`` keeps a 1-byte mask already)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ...layers.dropout import plain_dropout
from .. import register_form

__all__ = ["relu_dropout_"]

register_form("dropout", "device")(plain_dropout)


@register_form("relu_dropout", "device")
def relu_dropout_(x: torch.Tensor, p: float, training: bool = True) -> torch.Tensor:
    """``F.dropout(F.relu(x, inplace=True))``."""
    return F.dropout(F.relu(x, inplace=True), p=p, training=training)
