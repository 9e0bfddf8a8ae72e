"""PointNet-style polyline encoder (MTR's agent-history and map-polyline encoders)."""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn as nn
import torch.nn.functional as F

from .. import kernels
from ..ops.segment_max import dense_max_pool, segment_max
from .masked_rows import masked_rows, put_rows, take_rows
from .mlp import apply_to_valid, build_mlps
from .point_mlp import (
    folded_linear_bn,
    fused_path_applies,
    fused_point_path,
    streamed_eval_applies,
    streamed_point_stages,
)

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
        path = kernels.kernel_path(polylines)
        rows = masked_rows(polylines_mask)  # (M,) flat point rows (a host sync: M depends on the data)
        point_of = rows // num_points  # (M,) polyline of each valid point
        points = take_rows(polylines, rows, 3)  # (M, C)
        if path == "cpu":
            poly_feat = _point_stages(self, points, point_of, batch * num_poly)  # (B*P, H)
        else:
            poly_feat = self._point_stages_plain(
                points, rows, batch * num_poly, num_points, split_first_linear=path == "device"
            )
        if self.out_mlps is not None:
            has_points = polylines_mask.any(dim=-1).reshape(-1)  # (B*P,)
            if path == "cpu":  # the polylines with a valid point gathered (a host sync), mapped, scattered back
                poly_rows = masked_rows(has_points)
                poly_feat = put_rows(
                    run_mlp(self.out_mlps, poly_feat.index_select(0, poly_rows)), poly_rows, (batch * num_poly,)
                )
            else:  # out_mlps has no BatchNorm: every row mapped, the empty polylines zeroed (device: no host sync)
                poly_feat = apply_to_valid(self.out_mlps, poly_feat, has_points)
        return poly_feat.view(batch, num_poly, -1)

    def _point_stages_plain(
        self,
        points: torch.Tensor,
        rows: torch.Tensor,
        num_polylines: int,
        num_points: int,
        split_first_linear: bool = False,
    ) -> torch.Tensor:
        """The ``reference`` / ``device`` point stages: ``(M, C)`` valid points (flat rows ``rows`` of the ``(G, N)``
        dense layout) -> ``(G, H)``, upstream's algorithm with autograd throughout: ``pre_mlps`` on the valid
        points, the max over each polyline's dense zero-filled ``(N, H)`` slots, ``mlps`` on
        ``[point | pooled]``, the max again.

        ``split_first_linear`` (the device form): ``mlps``' first Linear applied as ``W_point @ point +
        (W_pool @ pooled)[polyline]``, the pooled half once per polyline, so that no ``(M, 2H)`` concatenation is
        made and kept for backward (the same function, another summation order)."""
        point_feat = self.pre_mlps(points)  # (M, H)
        pooled = dense_max_pool(point_feat, rows, num_polylines, num_points)  # (G, H)
        point_of = rows // num_points
        first = self.mlps[0]
        if split_first_linear and isinstance(first, nn.Linear) and first.in_features == 2 * point_feat.shape[1]:
            w_point, w_pool = first.weight.split([point_feat.shape[1], pooled.shape[1]], dim=1)
            y = F.linear(point_feat, w_point, first.bias) + F.linear(pooled, w_pool).index_select(0, point_of)
            point_feat = self.mlps[1:](y)
        else:
            point_feat = self.mlps(torch.cat([point_feat, pooled.index_select(0, point_of)], dim=-1))
        return dense_max_pool(point_feat, rows, num_polylines, num_points)


def _point_stages(
    enc: "PointNetPolylineEncoder", points: torch.Tensor, point_of: torch.Tensor, num_polylines: int
) -> torch.Tensor:
    """The ``cpu`` point stages: ``(M, C)`` valid points -> ``(G, H)`` pooled features after both per-point stacks.

    Through :mod:`.point_mlp` where it applies: in training :func:`.point_mlp.fused_point_path` (one autograd node,
    one kept tensor per block), in eval :func:`.point_mlp.streamed_point_stages` (a chunk of polylines through every
    layer in cache); elsewhere the module path with :func:`run_mlp` and :func:`..ops.segment_max.segment_max`."""
    if fused_path_applies(enc.pre_mlps, enc.mlps, points):
        return fused_point_path(enc.pre_mlps, enc.mlps, points, point_of, num_polylines)
    if streamed_eval_applies(enc.pre_mlps, enc.mlps, points):
        return streamed_point_stages(enc.pre_mlps, enc.mlps, points, point_of, num_polylines)
    point_feat = run_mlp(enc.pre_mlps, points)  # (M, H)
    pooled = segment_max(point_feat, point_of, num_polylines)  # (G, H)
    point_feat = run_mlp(enc.mlps, point_feat, pooled=pooled, pooled_index=point_of, consume_input=True)  # (M, H)
    return segment_max(point_feat, point_of, num_polylines)


def _foldable(layer: nn.Module, nxt: Optional[nn.Module]) -> bool:
    return (
        isinstance(layer, nn.Linear)
        and isinstance(nxt, nn.BatchNorm1d)
        and not nxt.training
        and nxt.running_mean is not None
        and nxt.running_var is not None
    )


def run_mlp(
    mlp: nn.Sequential,
    x: torch.Tensor,
    pooled: Optional[torch.Tensor] = None,
    pooled_index: Optional[torch.Tensor] = None,
    consume_input: bool = False,
) -> torch.Tensor:
    """Apply a :func:`build_mlps` stack to rows ``x (M, C)`` with in-place ReLUs (no extra temporaries).

    With ``pooled (G, C')`` and ``pooled_index (M,)``, the first layer, a ``Linear(C + C', ...)``, sees the
    rows ``[x | pooled[pooled_index]]`` without that concatenation being built. A BatchNorm in eval mode is
    folded into the Linear before it (one affine map; the same function up to float rounding). Without
    autograd (and autocast), each Linear writes into the tensor two layers back, so a stack of any depth
    makes at most two new ``(M, H)`` tensors; ``consume_input=True`` lets it write into ``x`` as well.
    """
    reuse = not torch.is_grad_enabled() and not torch.is_autocast_enabled(x.device.type)
    spare = None  # a tensor of this call's that no one reads any more
    owned = consume_input  # whether x may be overwritten once it is read
    layers = list(mlp)
    i = 0
    while i < len(layers):
        layer = layers[i]
        nxt = layers[i + 1] if i + 1 < len(layers) else None
        if isinstance(layer, nn.ReLU):
            x = F.relu(x, inplace=True)
            i += 1
            continue
        if _foldable(layer, nxt):
            weight, bias = folded_linear_bn(layer, nxt)
            step = 2
        elif isinstance(layer, nn.Linear):
            weight, bias, step = layer.weight, layer.bias, 1
        else:
            if i == 0 and pooled is not None:
                raise ValueError("run_mlp: with pooled features the first layer must be a Linear over [x | pooled]")
            x = layer(x)
            owned = False
            i += 1
            continue
        if i == 0 and pooled is not None:
            if layer.in_features != x.shape[1] + pooled.shape[1]:
                raise ValueError("run_mlp: with pooled features the first layer must be a Linear over [x | pooled]")
            w_point, w_pool = weight.split([x.shape[1], pooled.shape[1]], dim=1)
            y = _linear(x, w_point, bias, spare if reuse else None)
            y.add_(F.linear(pooled, w_pool).index_select(0, pooled_index))
        else:
            y = _linear(x, weight, bias, spare if reuse else None)
        spare = x if (reuse and owned) else None
        x, owned = y, True
        i += step
    return x


def _linear(
    x: torch.Tensor, weight: torch.Tensor, bias: Optional[torch.Tensor], out: Optional[torch.Tensor]
) -> torch.Tensor:
    """``F.linear(x, weight, bias)``, written into ``out`` when it has the result's shape and dtype."""
    shape = (x.shape[0], weight.shape[0])
    if out is None or x.dim() != 2 or out.shape != shape or out.dtype != x.dtype or not out.is_contiguous():
        return F.linear(x, weight, bias)
    if bias is None:
        return torch.mm(x, weight.t(), out=out)
    return torch.addmm(bias, x, weight.t(), out=out)
