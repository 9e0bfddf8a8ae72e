"""The ``device`` form of the transformer FFN: the plain expression with the ReLU in place (the Linear output is not
needed by its backward)."""

from __future__ import annotations

import torch
import torch.nn as nn

from .. import register_form
from .dropout import relu_dropout_

__all__ = ["feed_forward"]


@register_form("feed_forward", "device")
def feed_forward(x: torch.Tensor, linear1: nn.Linear, linear2: nn.Linear, p: float, training: bool) -> torch.Tensor:
    """``linear2(F.dropout(F.relu(linear1(x), inplace=True)))``."""
    return linear2(relu_dropout_(linear1(x), p, training))
