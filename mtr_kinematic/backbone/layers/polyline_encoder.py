"""PointNet-style polyline encoder (MTR's agent-history and map-polyline encoders)."""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn as nn
import torch.nn.functional as F

from .mlp import build_mlps
from .point_mlp import lean_point_mlp, lean_stack_applies

__all__ = ["PointNetPolylineEncoder", "run_mlp"]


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

        The points are processed in the compact layout of the valid points only (``(M, C)``, row-major
        over (row, polyline, point)): upstream pools over a zero-filled dense layout, which gives the
        same maximum because every pooled feature comes out of a ReLU (>= 0). The first post-pooling
        Linear acts on ``[point | pooled]``; it is applied as ``W_point @ point + (W_pool @ pooled)`` with
        the pooled half computed once per polyline instead of once per point (same product, a
        different float summation order).
        """
        if polylines_mask.shape != polylines.shape[:3] or polylines_mask.dtype != torch.bool:
            raise ValueError(
                f"PointNetPolylineEncoder: polylines_mask must be a bool tensor of shape "
                f"{tuple(polylines.shape[:3])}, got {polylines_mask.dtype} {tuple(polylines_mask.shape)}"
            )
        batch, num_poly, num_points, channels = polylines.shape
        rows = polylines_mask.reshape(-1).nonzero().squeeze(1)  # (M,) flat point rows
        counts = polylines_mask.sum(dim=-1).reshape(-1)  # (B*P,) valid points per polyline
        point_of = rows // num_points  # (M,) polyline of each valid point
        points = polylines.reshape(-1, channels).index_select(0, rows)  # (M, C)
        point_feat = _point_mlp(self.pre_mlps, points)  # (M, H)
        pooled = _polyline_max(point_feat, counts)  # (B*P, H)
        point_feat = _point_mlp(self.mlps, point_feat, pooled=pooled, pooled_index=point_of)  # (M, H)
        poly_feat = _polyline_max(point_feat, counts)  # (B*P, H)
        if self.out_mlps is not None:
            poly_rows = (counts > 0).nonzero().squeeze(1)
            encoded = run_mlp(self.out_mlps, poly_feat.index_select(0, poly_rows))
            poly_feat = encoded.new_zeros(batch * num_poly, encoded.shape[-1]).index_copy(0, poly_rows, encoded)
        return poly_feat.view(batch, num_poly, -1)


#: Train the per-point stacks through :mod:`.point_mlp` (keeps Linear outputs and ReLU masks only, recomputes
#: the rest in backward). Off by default: measured on the 2-core box it saves about 0.1-0.2 GiB of a
#: training step's peak RSS but costs ~30 % more CPU time in the map encoder (the recomputation).
USE_LEAN_POINT_MLP = False


def _point_mlp(mlp: nn.Sequential, x: torch.Tensor, pooled: Optional[torch.Tensor] = None,
               pooled_index: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Per-point stack: the memory-lean training path when enabled and applicable, else layer by layer."""
    if USE_LEAN_POINT_MLP and lean_stack_applies(mlp, x):
        return lean_point_mlp(mlp, x, pooled=pooled, pooled_index=pooled_index)
    return run_mlp(mlp, x, pooled=pooled, pooled_index=pooled_index)


def _polyline_max(point_feat: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
    """``(M, H)`` non-negative features of points grouped by polyline (``counts (G,)``, rows in order) -> ``(G, H)``
    maxima, 0 for a polyline without points (as a max over a zero-filled dense layout)."""
    if point_feat.shape[0] == 0:
        return point_feat.new_zeros(counts.shape[0], point_feat.shape[1])
    return torch.segment_reduce(point_feat, "max", lengths=counts, unsafe=True, initial=0.0)


def run_mlp(mlp: nn.Sequential, x: torch.Tensor, pooled: Optional[torch.Tensor] = None,
            pooled_index: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Apply a :func:`build_mlps` stack to rows ``x (M, C)`` with in-place ReLUs (no extra temporaries).

    With ``pooled (G, C')`` and ``pooled_index (M,)``, the first layer, a ``Linear(C + C', ...)``, sees the
    rows ``[x | pooled[pooled_index]]`` without that concatenation being built.
    """
    for i, layer in enumerate(mlp):
        if i == 0 and pooled is not None:
            if not isinstance(layer, nn.Linear) or layer.in_features != x.shape[1] + pooled.shape[1]:
                raise ValueError("run_mlp: with pooled features the first layer must be a Linear over [x | pooled]")
            w_point, w_pool = layer.weight.split([x.shape[1], pooled.shape[1]], dim=1)
            x = F.linear(x, w_point, layer.bias).add_(F.linear(pooled, w_pool).index_select(0, pooled_index))
        elif isinstance(layer, nn.ReLU):
            x = F.relu(x, inplace=True)
        else:
            x = layer(x)
    return x
