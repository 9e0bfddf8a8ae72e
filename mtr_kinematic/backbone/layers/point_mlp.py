"""Fused training path of a polyline encoder's point stages: stack, max-pool, stack, max-pool.

The polyline encoders run ``[Linear(bias=False), BatchNorm1d, ReLU]`` stacks over every valid map point
(~400k rows x 64 channels at the 2M config's batch: 100 MiB per tensor). Under autograd, layer by layer,
each block keeps two such tensors for backward (the Linear output for BatchNorm, the ReLU output for
the next Linear and for the pooling). :func:`fused_point_path` keeps one per block, the BatchNorm output
``z`` (before the ReLU), as in-place activated BatchNorm does:

- the ReLU's backward needs only the sign of ``z``;
- BatchNorm's backward needs the normalised input ``x_hat = (z - beta) / gamma``; it is formed chunk by
  chunk (cache-sized temporaries) and the input gradient is written over ``z``, which is not needed after;
- the next Linear's weight gradient needs ``relu(z)``, recomputed (one pass); the pooling's backward finds
  its maxima on ``z`` itself (a positive maximum is attained by the same rows before and after the ReLU).

Half the activation memory of the stages, no fresh ``(M, H)`` tensor per block in backward, and each
first-layer weight gradient is formed as ``(x^T dy)^T``, which BLAS runs much faster than ``dy^T x`` for the
9-channel map input. BatchNorm's forward is ATen's ``native_batch_norm`` (same output, statistics and
running-stat update as the module;
``num_batches_tracked`` and a ``momentum`` of None as ``nn.BatchNorm1d``). Results equal the module path up
to float rounding (tested in float64, and against upstream). It applies only where it is exact to do so
(:func:`fused_path_applies`): training with autograd, no autocast, not under ``torch.compile``, blocks of
exactly that form, and no BatchNorm weight equal to 0.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..ops.segment_max import segment_max, segment_max_backward  # no graph inside forward

__all__ = ["fused_path_applies", "fused_point_path"]


def _blocks(mlp: nn.Sequential) -> list[tuple[nn.Linear, nn.BatchNorm1d]] | None:
    layers = list(mlp)
    if not layers or len(layers) % 3:
        return None
    blocks = []
    for i in range(0, len(layers), 3):
        lin, bn, act = layers[i:i + 3]
        if not (isinstance(lin, nn.Linear) and lin.bias is None and isinstance(bn, nn.BatchNorm1d) and bn.affine
                and bn.track_running_stats and isinstance(act, nn.ReLU)):
            return None
        blocks.append((lin, bn))
    return blocks


def fused_path_applies(pre_mlps: nn.Sequential, mlps: nn.Sequential, points: torch.Tensor) -> bool:
    """Whether :func:`fused_point_path` can run: both stacks in training mode and made only of
    ``[Linear(bias=False), BatchNorm1d (affine, tracking), ReLU]`` blocks with no BatchNorm weight equal to 0,
    autograd on, no autocast, not compiling, a floating ``points (M, C)`` with at least 2 rows."""
    if not (pre_mlps.training and mlps.training and torch.is_grad_enabled()):
        return False
    if points.dim() != 2 or points.shape[0] < 2 or not points.is_floating_point():
        return False
    compiling = getattr(getattr(torch, "compiler", None), "is_compiling", lambda: False)()
    if torch.is_autocast_enabled(points.device.type) or compiling:
        return False
    blocks = [_blocks(pre_mlps), _blocks(mlps)]
    if blocks[0] is None or blocks[1] is None:
        return False
    return all(bool((bn.weight != 0).all()) for stack in blocks for _, bn in stack)


def fused_point_path(pre_mlps: nn.Sequential, mlps: nn.Sequential, points: torch.Tensor, point_of: torch.Tensor,
                     num_polylines: int) -> torch.Tensor:
    """Point stages of :class:`PointNetPolylineEncoder` in one autograd node.

    Args:
        pre_mlps, mlps: the encoder's stacks (accepted by :func:`fused_path_applies`); ``mlps``' first Linear
            acts on ``[point | pooled]``.
        points: ``(M, C)`` valid points, compact layout.
        point_of: ``(M,)`` int64, the polyline of each point, in ``[0, num_polylines)``.
        num_polylines: ``G``.

    Returns:
        ``(G, H)``: ``segment_max(mlps([h | segment_max(h)[point_of]]))`` with ``h = pre_mlps(points)``.
    """
    blocks = _blocks(pre_mlps) + _blocks(mlps)
    params = []
    for lin, bn in blocks:
        params += [lin.weight, bn.weight, bn.bias]
    return _FusedPointPath.apply(points, point_of, int(num_polylines), len(pre_mlps) // 3,
                                 [bn for _, bn in blocks], *params)


def _momentum(bn: nn.BatchNorm1d) -> float:
    """``nn.BatchNorm1d``'s exponential-average factor for this step (counts the step)."""
    bn.num_batches_tracked.add_(1)
    return 1.0 / float(bn.num_batches_tracked) if bn.momentum is None else float(bn.momentum)


def _weight_grad(dy: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``dy^T x`` (``(H_out, H_in)``), as ``(x^T dy)^T``."""
    return x.t().mm(dy).t()


#: Rows per cache-resident chunk of the BatchNorm backward (8192 x 64 float32 = 2 MiB).
_CHUNK_ROWS = 8192
#: ATen's BatchNorm writing into a given output (absent from old torch versions: then a copy).
_NATIVE_BN_OUT = getattr(torch.ops.aten.native_batch_norm, "out", None)


def _batch_norm_forward(x: torch.Tensor, gamma: torch.Tensor, beta: torch.Tensor, bn: nn.BatchNorm1d,
                        out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Training-mode BatchNorm of ``x (M, H)`` written into ``out (M, H)`` (ATen's kernel, as the module;
    updates the running statistics and ``num_batches_tracked``). Returns ``(out, invstd (H,))``."""
    momentum = _momentum(bn)
    if _NATIVE_BN_OUT is not None:
        save_mean, invstd = x.new_empty(x.shape[1]), x.new_empty(x.shape[1])
        _NATIVE_BN_OUT(x, gamma, beta, bn.running_mean, bn.running_var, True, momentum, bn.eps,
                       out=out, save_mean=save_mean, save_invstd=invstd)
        return out, invstd
    z, _, invstd = torch.native_batch_norm(x, gamma, beta, bn.running_mean, bn.running_var, True, momentum, bn.eps)
    return out.copy_(z), invstd


def _relu_batch_norm_backward_(g: torch.Tensor, z: torch.Tensor, gamma: torch.Tensor, beta: torch.Tensor,
                               invstd: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Backward of ``relu(batch_norm(y))`` (training mode) from the BatchNorm output ``z``, written over ``z``.

    ``g`` is first zeroed where ``z <= 0`` (the ReLU's backward, in place, chunk by chunk with the sums).
    With ``x_hat = (z - beta) / gamma`` and ``M`` rows: ``d_beta = sum(g)``, ``d_gamma = sum(g * x_hat)``,
    ``dy = gamma * invstd * (g - d_beta / M - x_hat * d_gamma / M)``, formed chunk by chunk as
    ``a * g + b * (z - beta) + c`` (per-channel ``a, b, c``) so that each chunk's temporaries stay in cache.

    Args:
        g: ``(M, H)`` gradient of the ReLU output; becomes that of the BatchNorm output.
        z: ``(M, H)`` the BatchNorm output; overwritten with the gradient of its input.
        gamma, beta, invstd: ``(H,)`` weight, bias and the forward's inverse standard deviation.

    Returns:
        ``(dy, d_gamma, d_beta)``, ``dy`` being ``z``'s storage.
    """
    rows = z.shape[0]
    sum_g = torch.zeros_like(gamma)
    sum_gc = torch.zeros_like(gamma)  # sum(g * (z - beta))
    tmp = z.new_empty(min(rows, _CHUNK_ROWS), z.shape[1])
    for start in range(0, rows, _CHUNK_ROWS):
        zc, gc = z[start:start + _CHUNK_ROWS], g[start:start + _CHUNK_ROWS]
        torch.ops.aten.threshold_backward.grad_input(gc, zc, 0.0, grad_input=gc)  # the ReLU
        t = torch.sub(zc, beta, out=tmp[:zc.shape[0]])
        sum_gc += t.mul_(gc).sum(0)
        sum_g += gc.sum(0)
    d_gamma = sum_gc / gamma
    a = gamma * invstd
    b = invstd * d_gamma / (-rows)
    c = a * sum_g / (-rows)
    for start in range(0, rows, _CHUNK_ROWS):
        zc, gc = z[start:start + _CHUNK_ROWS], g[start:start + _CHUNK_ROWS]
        zc.sub_(beta).mul_(b).add_(c).addcmul_(gc, a)
    return z, d_gamma, sum_g


class _FusedPointPath(torch.autograd.Function):
    """Forward runs on two reused ``(M, H)`` work buffers besides the BatchNorm outputs ``z``; backward
    writes each BatchNorm input gradient over its ``z`` and needs one more buffer (a fresh 100 MiB tensor
    costs about as much in page faults as the arithmetic on it). The outputs ``z`` are kept on ``ctx`` (not ``save_for_backward``) so that backward can hand each
    one on as soon as it is done with it."""

    @staticmethod
    def forward(ctx, points, point_of, num_polylines, num_pre, norms, *params):
        rows, width = points.shape[0], params[0].shape[0]
        linear_out = points.new_empty(rows, width)
        relu_out = points.new_empty(rows, width)
        h = points
        pooled = None
        zs, invstds = [], []
        for i, bn in enumerate(norms):
            weight, gamma, beta = params[3 * i: 3 * i + 3]
            if i == num_pre:
                pooled = segment_max(h, point_of, num_polylines)
                w_point, w_pool = weight.split([h.shape[1], pooled.shape[1]], dim=1)
                torch.mm(h, w_point.t(), out=linear_out)
                # h is spent: its buffer takes the per-point rows of the pooled half
                linear_out += torch.index_select(F.linear(pooled, w_pool), 0, point_of, out=relu_out)
            else:
                torch.mm(h, weight.t(), out=linear_out)
            z, invstd = _batch_norm_forward(linear_out, gamma, beta, bn, points.new_empty(rows, width))
            h = torch.clamp_min(z, 0.0, out=relu_out)
            zs.append(z)
            invstds.append(invstd)
        out = segment_max(h, point_of, num_polylines)
        del linear_out, relu_out
        ctx.num_pre, ctx.zs = num_pre, zs
        ctx.save_for_backward(points, point_of, pooled, out, *params, *invstds)
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        zs = ctx.zs
        if zs is None:
            raise RuntimeError("fused_point_path: backward ran twice through the same graph (retain_graph is not "
                               "supported); set polyline_encoder.USE_FUSED_POINT_PATH = False for that")
        ctx.zs = None
        n = len(zs)
        saved = ctx.saved_tensors
        points, point_of, pooled, out = saved[:4]
        params = saved[4:4 + 3 * n]
        invstds = saved[4 + 3 * n: 4 + 4 * n]
        grads: list[torch.Tensor | None] = [None] * (3 * n)
        g = torch.empty_like(zs[-1])
        # the last ReLU output's gradient; its maxima are found on z (equal where the maximum is positive)
        segment_max_backward(grad_out, zs[-1], out, point_of, buffer=g)
        grad_points = None
        for i in reversed(range(n)):
            weight, gamma, beta = params[3 * i: 3 * i + 3]
            z = zs[i]
            # the ReLU (from the sign of z), then BatchNorm
            dy, grads[3 * i + 1], grads[3 * i + 2] = _relu_batch_norm_backward_(g, z, gamma, beta, invstds[i])
            zs[i] = z = None  # dy now holds its storage
            if i == 0:
                grads[0] = _weight_grad(dy, points)
                if ctx.needs_input_grad[0]:
                    grad_points = dy.mm(weight)
                break
            h = torch.clamp_min(zs[i - 1], 0.0, out=g)  # this block's input, recomputed (g is spent)
            if i == ctx.num_pre:
                w_point, w_pool = weight.split([h.shape[1], pooled.shape[1]], dim=1)
                per_poly = dy.new_zeros(pooled.shape[0], dy.shape[1]).index_add_(0, point_of, dy)
                grads[3 * i] = torch.cat([_weight_grad(dy, h), per_poly.t().mm(pooled)], dim=1)
                torch.mm(dy, w_point, out=g)
                g += segment_max_backward(per_poly.mm(w_pool), zs[i - 1], pooled, point_of, buffer=dy)
            else:
                grads[3 * i] = _weight_grad(dy, h)
                torch.mm(dy, weight, out=g)
        return (grad_points, None, None, None, None, *grads)
