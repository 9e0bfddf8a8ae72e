"""The transformer FFN ``linear2(dropout(relu(linear1(x))))`` in the kernel path's form (:mod:`..kernels`):
``reference`` the plain expression with autograd, ``device`` (:mod:`..kernels.device.feed_forward`) the same with
the ReLU in place, ``cpu``
(:mod:`..kernels.cpu.feed_forward`) with its hidden layer recomputed in backward instead of kept."""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..kernels import form, register_form, resolve_path

__all__ = ["feed_forward"]


def feed_forward(
    x: torch.Tensor, linear1: nn.Linear, linear2: nn.Linear, p: float, training: bool, kernels: str = "auto"
) -> torch.Tensor:
    """``linear2(dropout(relu(linear1(x)), p))``.

    Args:
        x: ``(M, d)`` rows (or any shape outside the ``cpu`` form's recomputation).
        linear1, linear2: ``d -> F`` and ``F -> d`` (both with bias).
        p: dropout probability of the hidden layer.
        training: dropout on.
        kernels: the requested kernel path (one of :data:`..kernels.KERNELS`).

    Returns:
        ``(M, d)``.
    """
    return form("feed_forward", resolve_path(kernels, x))(x, linear1, linear2, p, training)


@register_form("feed_forward", "reference")
def plain_feed_forward(
    x: torch.Tensor, linear1: nn.Linear, linear2: nn.Linear, p: float, training: bool
) -> torch.Tensor:
    """``linear2(F.dropout(F.relu(linear1(x))))``."""
    return linear2(F.dropout(F.relu(linear1(x)), p=p, training=training))
