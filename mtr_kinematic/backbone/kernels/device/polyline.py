"""The ``device`` forms of the polyline encoder's stages: the reference's point stages with ``mlps``' first Linear
split (the pooled half once per polyline: no ``(M, 2H)`` concatenation made and kept for backward), and the output
MLP (no BatchNorm) on every polyline with the empty ones zeroed (no host sync)."""

from __future__ import annotations

import torch
import torch.nn as nn

from ...layers.mlp import apply_to_valid
from ...layers.polyline_encoder import split_point_stages
from .. import register_form

__all__ = ["out_mlps", "point_stages"]


@register_form("point_stages", "device")
def point_stages(
    enc: nn.Module, points: torch.Tensor, rows: torch.Tensor, num_polylines: int, num_points: int
) -> torch.Tensor:
    """:func:`...layers.polyline_encoder.split_point_stages` with the first Linear split."""
    return split_point_stages(enc, points, rows, num_polylines, num_points, split_first_linear=True)


@register_form("polyline_out_mlps", "device")
def out_mlps(mlp: nn.Sequential, poly_feat: torch.Tensor, has_points: torch.Tensor) -> torch.Tensor:
    """:func:`...layers.mlp.apply_to_valid` on the device kernels."""
    return apply_to_valid(mlp, poly_feat, has_points, kernels="device")
