"""Memory-lean training path of a ``[Linear(bias=False), BatchNorm1d, ReLU] * L`` stack over many rows.

The polyline encoders run such stacks over every valid map point (~400k rows x 64 channels at the 2M
config's batch: 100 MiB per tensor). Under autograd each layer keeps two tensors for backward, the
Linear output (for BatchNorm) and the ReLU output (for the next Linear). :class:`_LeanPointMLP` keeps only
the Linear outputs, the ReLU masks (1 byte per element) and the stack's input, and recomputes each ReLU
output in backward from its Linear output (a multiply-add and a clamp per element): about 40 % less
activation memory for the stack. BatchNorm runs through ATen's own ``native_batch_norm`` /
``native_batch_norm_backward`` (same output, statistics, running-stat update and gradients as the
module; ``num_batches_tracked`` and a ``momentum`` of None handled as ``nn.BatchNorm1d`` does). Results
equal the module-by-module path up to float rounding (tested in float64, and against upstream).
"""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn as nn
import torch.nn.functional as F

__all__ = ["lean_stack_applies", "lean_point_mlp"]


def lean_stack_applies(mlp: nn.Sequential, x: torch.Tensor) -> bool:
    """Whether :func:`lean_point_mlp` can run ``mlp`` on ``x``: training mode with autograd, no autocast,
    at least 2 rows, and ``mlp`` made only of ``[Linear(bias=False), BatchNorm1d (affine, tracking), ReLU]``."""
    if not (mlp.training and torch.is_grad_enabled() and x.dim() == 2 and x.shape[0] > 1):
        return False
    if torch.is_autocast_enabled(x.device.type):
        return False
    layers = list(mlp)
    if not layers or len(layers) % 3:
        return False
    for i in range(0, len(layers), 3):
        lin, bn, act = layers[i:i + 3]
        if not (isinstance(lin, nn.Linear) and lin.bias is None and isinstance(bn, nn.BatchNorm1d) and bn.affine
                and bn.track_running_stats and isinstance(act, nn.ReLU)):
            return False
    return True


def lean_point_mlp(mlp: nn.Sequential, x: torch.Tensor, pooled: Optional[torch.Tensor] = None,
                   pooled_index: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Run a stack accepted by :func:`lean_stack_applies` on ``x (M, C)``; with ``pooled (G, C')`` and
    ``pooled_index (M,)`` the first Linear sees ``[x | pooled[pooled_index]]`` (never built)."""
    layers = list(mlp)
    linears = [layers[i] for i in range(0, len(layers), 3)]
    norms = [layers[i + 1] for i in range(0, len(layers), 3)]
    if pooled is None:
        pooled = x.new_zeros(0, 0)
        pooled_index = torch.zeros(0, dtype=torch.long, device=x.device)
    params = []
    for lin, bn in zip(linears, norms):
        params += [lin.weight, bn.weight, bn.bias]
    return _LeanPointMLP.apply(x, pooled, pooled_index, norms, *params)


def _relu_input(z: torch.Tensor, mean: torch.Tensor, invstd: torch.Tensor, gamma: torch.Tensor,
                beta: torch.Tensor) -> torch.Tensor:
    """BatchNorm's training output recomputed from its input, as ATen's CPU kernel forms it
    (``z * alpha + (beta - mean * alpha)``, ``alpha = invstd * gamma``)."""
    alpha = invstd * gamma
    return torch.addcmul(beta - mean * alpha, z, alpha)


def _momentum(bn: nn.BatchNorm1d) -> float:
    """``nn.BatchNorm1d``'s exponential-average factor for this step (counts the step)."""
    bn.num_batches_tracked.add_(1)
    return 1.0 / float(bn.num_batches_tracked) if bn.momentum is None else float(bn.momentum)


class _LeanPointMLP(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, pooled, pooled_index, norms, *params):
        h = x
        zs, means, invstds, keeps = [], [], [], []
        for i, bn in enumerate(norms):
            weight, gamma, beta = params[3 * i: 3 * i + 3]
            if i == 0 and pooled.numel():
                w_point, w_pool = weight.split([x.shape[1], pooled.shape[1]], dim=1)
                z = F.linear(h, w_point).add_(F.linear(pooled, w_pool).index_select(0, pooled_index))
            else:
                z = F.linear(h, weight)
            # ATen's own training BatchNorm: same output, saved statistics and running-stat update as the module
            out, mean, invstd = torch.native_batch_norm(z, gamma, beta, bn.running_mean, bn.running_var, True,
                                                        _momentum(bn), bn.eps)
            keeps.append(out > 0)  # the ReLU's mask, 1 byte per element
            h = out.clamp_min_(0.0)
            zs.append(z)
            means.append(mean)
            invstds.append(invstd)
        ctx.num_layers = len(norms)
        ctx.eps = [bn.eps for bn in norms]
        ctx.split = x.shape[1] if pooled.numel() else None
        ctx.save_for_backward(x, pooled, pooled_index, *params, *zs, *means, *invstds, *keeps)
        return h

    @staticmethod
    def backward(ctx, grad):
        n = ctx.num_layers
        saved = ctx.saved_tensors
        x, pooled, pooled_index = saved[:3]
        params = saved[3:3 + 3 * n]
        zs, means, invstds, keeps = (saved[3 + 3 * n + k * n: 3 + 3 * n + (k + 1) * n] for k in range(4))
        grads: list[Optional[torch.Tensor]] = [None] * (3 * n)
        g = grad
        grad_x = grad_pooled = None
        for i in reversed(range(n)):
            weight, gamma, beta = params[3 * i: 3 * i + 3]
            g = g * keeps[i]  # the ReLU
            dz, grads[3 * i + 1], grads[3 * i + 2] = torch.ops.aten.native_batch_norm_backward(
                g, zs[i], gamma, None, None, means[i], invstds[i], True, ctx.eps[i], [True, True, True])
            if i > 0:
                h_in = _relu_input(zs[i - 1], means[i - 1], invstds[i - 1], *params[3 * i - 2: 3 * i]).clamp_min_(0.0)
                grads[3 * i] = dz.t().mm(h_in)
                g = dz.mm(weight)
            elif ctx.split is not None:
                w_point, w_pool = weight.split([ctx.split, pooled.shape[1]], dim=1)
                per_poly = dz.new_zeros(pooled.shape[0], dz.shape[1]).index_add_(0, pooled_index, dz)
                grads[0] = torch.cat([dz.t().mm(x), per_poly.t().mm(pooled)], dim=1)
                grad_x = dz.mm(w_point)
                grad_pooled = per_poly.mm(w_pool)
            else:
                grads[0] = dz.t().mm(x)
                grad_x = dz.mm(weight)
        return (grad_x, grad_pooled, None, None, *grads)
