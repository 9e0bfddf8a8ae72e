"""The ``device`` form of the encoder's input check: an asynchronous device assert (no host sync; on a GPU a failure
surfaces as a device-side assert)."""

from __future__ import annotations

import torch

from ...context_encoder import EMPTY_ROWS
from .. import register_form

__all__ = ["rows_have_tokens_async"]


@register_form("check_rows_have_tokens", "device")
def rows_have_tokens_async(token_mask: torch.Tensor) -> None:
    """Asserts, on the device, that every row of ``token_mask (N, T)`` has a valid token."""
    torch._assert_async(token_mask.any(dim=1).all(), f"MTREncoder: some centre-object rows {EMPTY_ROWS}")
