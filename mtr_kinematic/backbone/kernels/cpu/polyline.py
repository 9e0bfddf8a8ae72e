"""The ``cpu`` forms of the polyline encoder's stages: the point stages through :mod:`.point_mlp` where it applies
(else the module path with :func:`run_mlp` and :func:`.segment_max.segment_max`), the output MLP on the gathered
polylines through :func:`run_mlp`."""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn as nn
import torch.nn.functional as F

from ...layers.masked_rows import masked_rows
from .. import register_form
from .point_mlp import (
    folded_linear_bn,
    fused_path_applies,
    fused_point_path,
    streamed_eval_applies,
    streamed_point_stages,
)
from .rows import put_rows
from .segment_max import segment_max

__all__ = ["out_mlps", "point_stages", "run_mlp"]


@register_form("point_stages", "cpu")
def point_stages(
    enc: nn.Module, points: torch.Tensor, rows: torch.Tensor, num_polylines: int, num_points: int
) -> torch.Tensor:
    """The ``cpu`` point stages: ``(M, C)`` valid points -> ``(G, H)`` pooled features after both per-point stacks.

    Through :mod:`.point_mlp` where it applies: in training :func:`.point_mlp.fused_point_path` (one autograd node,
    one kept tensor per block), in eval :func:`.point_mlp.streamed_point_stages` (a chunk of polylines through every
    layer in cache); elsewhere the module path with :func:`run_mlp` and :func:`.segment_max.segment_max`."""
    point_of = rows // num_points  # (M,) polyline of each valid point
    if fused_path_applies(enc.pre_mlps, enc.mlps, points):
        return fused_point_path(enc.pre_mlps, enc.mlps, points, point_of, num_polylines)
    if streamed_eval_applies(enc.pre_mlps, enc.mlps, points):
        return streamed_point_stages(enc.pre_mlps, enc.mlps, points, point_of, num_polylines)
    point_feat = run_mlp(enc.pre_mlps, points)  # (M, H)
    pooled = segment_max(point_feat, point_of, num_polylines)  # (G, H)
    point_feat = run_mlp(enc.mlps, point_feat, pooled=pooled, pooled_index=point_of, consume_input=True)  # (M, H)
    return segment_max(point_feat, point_of, num_polylines)


@register_form("polyline_out_mlps", "cpu")
def out_mlps(mlp: nn.Sequential, poly_feat: torch.Tensor, has_points: torch.Tensor) -> torch.Tensor:
    """The polylines with a valid point gathered (a host sync), mapped by :func:`run_mlp`, scattered back."""
    poly_rows = masked_rows(has_points)
    return put_rows(run_mlp(mlp, poly_feat.index_select(0, poly_rows)), poly_rows, poly_feat.shape[0])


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
