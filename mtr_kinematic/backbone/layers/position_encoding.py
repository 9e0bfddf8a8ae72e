"""Sinusoidal embeddings of 2-D (or 4-D) positions, DAB-DETR style, as MTR uses them.

For a coordinate ``u`` and ``half = hidden_dim // 2`` frequencies ``t_i = 10000 ** (2 * (i // 2) / half)``
(``i = 0 .. half-1``), the embedding of ``u`` is ``[sin(2*pi*u / t_0), cos(2*pi*u / t_1),
sin(2*pi*u / t_2), cos(2*pi*u / t_3), ...]`` (even slots sine, odd slots cosine; ``t_{2j} == t_{2j+1}``).
The embeddings of the coordinates are concatenated in the order ``(y, x)`` for 2-D input and
``(y, x, w, h)`` for 4-D input; this order is fixed by trained checkpoints.
"""

from __future__ import annotations

import math

import torch

__all__ = ["gen_sineembed_for_position"]


def _embed_coordinate(u: torch.Tensor, freq_div: torch.Tensor, even_slot: torch.Tensor) -> torch.Tensor:
    """``u (...)``, divisors ``t_i (half,)``, ``even_slot (half,) bool`` -> ``(..., half)``: sin in even, cos in odd slots."""
    angles = (u * (2.0 * math.pi))[..., None] / freq_div
    return torch.where(even_slot, angles.sin(), angles.cos())


def gen_sineembed_for_position(pos_tensor: torch.Tensor, hidden_dim: int = 256) -> torch.Tensor:
    """Sine embedding of positions.

    Args:
        pos_tensor: ``(..., 2)`` positions ``(x, y)`` or ``(..., 4)`` boxes ``(x, y, w, h)``, float, any
            frame and unit (MTR feeds agent-frame metres). Upstream requires 3-D input ``(A, B, C)``;
            any number of leading dims is accepted here.
        hidden_dim: embedding width per *pair* of coordinates; each coordinate gets ``hidden_dim // 2``
            channels.

    Returns:
        ``(..., hidden_dim)`` for 2-D input or ``(..., 2 * hidden_dim)`` for 4-D input, dtype float32
        (or the input dtype if wider), on the input's device.
    """
    n_coord = pos_tensor.shape[-1]
    if n_coord not in (2, 4):
        raise ValueError(
            f"gen_sineembed_for_position: the last dim of pos_tensor must be 2 (x, y) or 4 (x, y, w, h), "
            f"got shape {tuple(pos_tensor.shape)}; slice positions with [..., 0:2] first"
        )
    half = hidden_dim // 2
    idx = torch.arange(half, dtype=torch.float32, device=pos_tensor.device)
    freq_div = 10000 ** (2 * (idx // 2) / half)
    even_slot = (torch.arange(half, device=pos_tensor.device) % 2) == 0
    x, y = pos_tensor[..., 0], pos_tensor[..., 1]
    parts = [_embed_coordinate(y, freq_div, even_slot), _embed_coordinate(x, freq_div, even_slot)]
    if n_coord == 4:
        parts += [
            _embed_coordinate(pos_tensor[..., 2], freq_div, even_slot),
            _embed_coordinate(pos_tensor[..., 3], freq_div, even_slot),
        ]
    return torch.cat(parts, dim=-1)
