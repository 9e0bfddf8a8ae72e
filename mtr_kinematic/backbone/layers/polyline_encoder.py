"""PointNet-style polyline encoder (MTR's agent-history and map-polyline encoders)."""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..kernels import UsesKernels, form, register_form
from .masked_rows import masked_rows, take_rows
from .mlp import apply_to_valid, build_mlps

__all__ = ["PointNetPolylineEncoder", "dense_max_pool", "split_point_stages"]


class PointNetPolylineEncoder(UsesKernels, nn.Module):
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

    def __init__(
        self,
        in_channels: int,
        hidden_dim: int,
        num_layers: int = 3,
        num_pre_layers: int = 1,
        out_channels: Optional[int] = None,
    ) -> None:
        super().__init__()
        if num_pre_layers < 1 or num_layers <= num_pre_layers:
            raise ValueError(
                f"PointNetPolylineEncoder: need 1 <= num_pre_layers < num_layers, got num_pre_layers="
                f"{num_pre_layers}, num_layers={num_layers}"
            )
        self.pre_mlps = build_mlps(c_in=in_channels, mlp_channels=[hidden_dim] * num_pre_layers)
        self.mlps = build_mlps(c_in=2 * hidden_dim, mlp_channels=[hidden_dim] * (num_layers - num_pre_layers))
        if out_channels is not None:
            self.out_mlps = build_mlps(
                c_in=hidden_dim, mlp_channels=[hidden_dim, out_channels], ret_before_act=True, without_norm=True
            )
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
        path = self.kernel_path(polylines)
        rows = masked_rows(polylines_mask)  # (M,) flat point rows (a host sync: M depends on the data)
        points = take_rows(polylines, rows, 3)  # (M, C)
        poly_feat = form("point_stages", path)(self, points, rows, batch * num_poly, num_points)  # (B*P, H)
        if self.out_mlps is not None:
            has_points = polylines_mask.any(dim=-1).reshape(-1)  # (B*P,)
            poly_feat = form("polyline_out_mlps", path)(self.out_mlps, poly_feat, has_points)
        return poly_feat.view(batch, num_poly, -1)


def dense_max_pool(x: torch.Tensor, rows: torch.Tensor, num_segments: int, segment_len: int) -> torch.Tensor:
    """The pooling of the ``reference`` and ``device`` point stages (upstream's): the rows in a zero-filled dense layout, then
    ``max`` over each segment's slots (autograd's: the gradient goes to the index ``max`` returns).

    Args:
        x: ``(M, H)`` features of the valid slots; rows: ``(M,)`` int64 flat slot of each row in the ``(G, S)`` dense
            layout (``rows // S`` is the segment); num_segments: ``G``; segment_len: ``S``.

    Returns:
        ``(G, H)``: ``max(0, max of the segment's rows)`` for non-negative ``x`` (the same values as
        :func:`segment_max`; 0 for a segment without rows).
    """
    dense = x.new_zeros(num_segments * segment_len, x.shape[1]).index_copy(0, rows, x)
    return dense.view(num_segments, segment_len, x.shape[1]).max(dim=1).values


def split_point_stages(
    enc: PointNetPolylineEncoder,
    points: torch.Tensor,
    rows: torch.Tensor,
    num_polylines: int,
    num_points: int,
    split_first_linear: bool,
) -> torch.Tensor:
    """The point stages, upstream's algorithm with autograd throughout: ``(M, C)`` valid points (flat rows ``rows`` of the ``(G, N)``
    dense layout) -> ``(G, H)``: ``pre_mlps`` on the valid
    points, the max over each polyline's dense zero-filled ``(N, H)`` slots, ``mlps`` on
    ``[point | pooled]``, the max again.

    ``split_first_linear`` (the device form): ``mlps``' first Linear applied as ``W_point @ point +
    (W_pool @ pooled)[polyline]``, the pooled half once per polyline, so that no ``(M, 2H)`` concatenation is
    made and kept for backward (the same function, another summation order)."""
    point_feat = enc.pre_mlps(points)  # (M, H)
    pooled = dense_max_pool(point_feat, rows, num_polylines, num_points)  # (G, H)
    point_of = rows // num_points
    first = enc.mlps[0]
    if split_first_linear and isinstance(first, nn.Linear) and first.in_features == 2 * point_feat.shape[1]:
        w_point, w_pool = first.weight.split([point_feat.shape[1], pooled.shape[1]], dim=1)
        y = F.linear(point_feat, w_point, first.bias) + F.linear(pooled, w_pool).index_select(0, point_of)
        point_feat = enc.mlps[1:](y)
    else:
        point_feat = enc.mlps(torch.cat([point_feat, pooled.index_select(0, point_of)], dim=-1))
    return dense_max_pool(point_feat, rows, num_polylines, num_points)


@register_form("point_stages", "reference")
def plain_point_stages(
    enc: PointNetPolylineEncoder, points: torch.Tensor, rows: torch.Tensor, num_polylines: int, num_points: int
) -> torch.Tensor:
    """The op ``point_stages``: ``(M, C)`` valid points at flat rows ``rows`` of the ``(G, N)`` dense layout ->
    ``(G, H)`` (:func:`split_point_stages` with the concatenation, upstream's)."""
    return split_point_stages(enc, points, rows, num_polylines, num_points, split_first_linear=False)


@register_form("polyline_out_mlps", "reference")
def plain_out_mlps(out_mlps: nn.Sequential, poly_feat: torch.Tensor, has_points: torch.Tensor) -> torch.Tensor:
    """The op ``polyline_out_mlps``: ``(G, H)`` -> ``(G, out)``, the polylines with a valid point (``has_points``)
    mapped by ``out_mlps``, the others 0 (:func:`.mlp.apply_to_valid`)."""
    return apply_to_valid(out_mlps, poly_feat, has_points, kernels="reference")
