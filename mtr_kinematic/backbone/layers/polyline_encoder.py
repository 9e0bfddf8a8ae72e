"""PointNet-style polyline encoder (MTR's agent-history and map-polyline encoders)."""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn as nn

from .mlp import apply_to_valid, build_mlps

__all__ = ["PointNetPolylineEncoder"]


class PointNetPolylineEncoder(nn.Module):
    """Encode each polyline (a set of points) into one feature vector.

    Per valid point: ``pre_mlps`` (BN). Each point then gets the max-pool of its polyline appended,
    goes through ``mlps`` (BN) and is max-pooled again (invalid points count as zeros). With
    ``out_channels``, ``out_mlps`` (``hidden -> hidden -> out``, no BN) maps every valid polyline.

    Args:
        in_channels: point feature width ``C``.
        hidden_dim: width of every hidden layer.
        num_layers: total number of BN layers (pre + post pooling); must exceed ``num_pre_layers``.
        num_pre_layers: layers before the first pooling.
        out_channels: width of the output MLP (``None``: no output MLP, features of width ``hidden_dim``).
    """

    def __init__(self, in_channels: int, hidden_dim: int, num_layers: int = 3, num_pre_layers: int = 1,
                 out_channels: Optional[int] = None) -> None:
        super().__init__()
        if num_pre_layers < 1 or num_layers <= num_pre_layers:
            raise ValueError(
                f"PointNetPolylineEncoder: need 1 <= num_pre_layers < num_layers, got num_pre_layers="
                f"{num_pre_layers}, num_layers={num_layers}"
            )
        self.pre_mlps = build_mlps(c_in=in_channels, mlp_channels=[hidden_dim] * num_pre_layers)
        self.mlps = build_mlps(c_in=2 * hidden_dim, mlp_channels=[hidden_dim] * (num_layers - num_pre_layers))
        if out_channels is not None:
            self.out_mlps = build_mlps(c_in=hidden_dim, mlp_channels=[hidden_dim, out_channels],
                                       ret_before_act=True, without_norm=True)
        else:
            self.out_mlps = None

    def forward(self, polylines: torch.Tensor, polylines_mask: torch.Tensor) -> torch.Tensor:
        """Encode polylines.

        Args:
            polylines: ``(B, P, N, C)`` float point features (B rows, P polylines, N points each).
            polylines_mask: ``(B, P, N)`` bool, valid points.

        Returns:
            ``(B, P, out_channels or hidden_dim)``; rows of polylines without a valid point are 0 when
            ``out_channels`` is set.
        """
        if polylines_mask.shape != polylines.shape[:3] or polylines_mask.dtype != torch.bool:
            raise ValueError(
                f"PointNetPolylineEncoder: polylines_mask must be a bool tensor of shape "
                f"{tuple(polylines.shape[:3])}, got {polylines_mask.dtype} {tuple(polylines_mask.shape)}"
            )
        num_points = polylines.shape[2]
        point_feat = apply_to_valid(self.pre_mlps, polylines, polylines_mask)  # (B, P, N, H)
        pooled = point_feat.max(dim=2).values  # (B, P, H)
        point_feat = torch.cat([point_feat, pooled[:, :, None, :].expand(-1, -1, num_points, -1)], dim=-1)
        point_feat = apply_to_valid(self.mlps, point_feat, polylines_mask)  # (B, P, N, H)
        poly_feat = point_feat.max(dim=2).values  # (B, P, H)
        if self.out_mlps is not None:
            poly_valid = polylines_mask.any(dim=-1)
            poly_feat = apply_to_valid(self.out_mlps, poly_feat, poly_valid)
        return poly_feat
