"""Synchronised BatchNorm for data-parallel training on GPUs *and* on CPUs.

``torch.nn.SyncBatchNorm`` refuses CPU tensors, so a two-process gloo run on a laptop would silently
train with per-process statistics. :class:`DistributedBatchNorm` computes the batch statistics over
all processes with a differentiable ``all_reduce`` (autograd then gives the synchronised backward),
which makes a data-parallel step equal to the single-process step on the concatenated batch.

:func:`convert_sync_batchnorm` uses torch's CUDA kernel on GPUs and :class:`DistributedBatchNorm`
elsewhere. Parameter and buffer names stay those of ``nn.BatchNorm1d`` (checkpoints do not change).
"""

from __future__ import annotations

import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.nn.modules.batchnorm import _BatchNorm

__all__ = ["DistributedBatchNorm", "convert_sync_batchnorm"]


def _all_reduce_sum(t: Tensor) -> Tensor:
    from torch.distributed.nn.functional import all_reduce

    return all_reduce(t, op=dist.ReduceOp.SUM)


class DistributedBatchNorm(_BatchNorm):
    """BatchNorm over ``(M, C)`` or ``(M, C, L)`` inputs whose training statistics span every process.

    Outside training, or without an initialised process group of more than one process, it is plain
    ``F.batch_norm``. Running statistics use the unbiased variance over the global batch, as
    ``nn.BatchNorm`` does for its local batch.
    """

    def _check_input_dim(self, input: Tensor) -> None:
        if input.dim() not in (2, 3):
            raise ValueError(f"DistributedBatchNorm expects (M, C) or (M, C, L) input, got {tuple(input.shape)}")

    def forward(self, input: Tensor) -> Tensor:  # noqa: D102  (see the class docstring)
        self._check_input_dim(input)
        synced = self.training and dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1
        if not synced:
            return super().forward(input)
        channels = input.shape[1]
        flat = input.transpose(0, 1).reshape(channels, -1)  # (C, M*L)
        count = torch.tensor([float(flat.shape[1])], dtype=input.dtype, device=input.device)
        stats = _all_reduce_sum(torch.cat([flat.sum(dim=1), count]))  # two passes: as accurate as F.batch_norm
        n = stats[-1]
        mean = stats[:channels] / n
        var = _all_reduce_sum(((flat - mean[:, None]) ** 2).sum(dim=1)) / n
        if self.track_running_stats:
            with torch.no_grad():
                self.num_batches_tracked.add_(1)
                momentum = (1.0 / float(self.num_batches_tracked)) if self.momentum is None else self.momentum
                unbiased = var.detach() * (n.detach() / (n.detach() - 1).clamp_min(1.0))
                self.running_mean.mul_(1 - momentum).add_(mean.detach(), alpha=momentum)
                self.running_var.mul_(1 - momentum).add_(unbiased, alpha=momentum)
        shape = (1, channels) + (1,) * (input.dim() - 2)
        out = (input - mean.view(shape)) * torch.rsqrt(var.view(shape) + self.eps)
        if self.affine:
            out = out * self.weight.view(shape) + self.bias.view(shape)
        return out


def _convert_to_distributed(module: nn.Module) -> nn.Module:
    if (
        isinstance(module, _BatchNorm)
        and not isinstance(module, DistributedBatchNorm)
        and module.weight is not None
        and not isinstance(module, nn.BatchNorm2d)
        and not isinstance(module, nn.BatchNorm3d)
    ):
        new = DistributedBatchNorm(
            module.num_features, module.eps, module.momentum, module.affine, module.track_running_stats
        )
        with torch.no_grad():
            new.weight.copy_(module.weight)
            new.bias.copy_(module.bias)
        if module.track_running_stats:
            new.running_mean = module.running_mean
            new.running_var = module.running_var
            new.num_batches_tracked = module.num_batches_tracked
        new.training = module.training
        new.to(module.weight.device)
        return new
    for name, child in list(module.named_children()):
        module.add_module(name, _convert_to_distributed(child))
    return module


def convert_sync_batchnorm(model: nn.Module, device: torch.device) -> nn.Module:
    """Every BatchNorm of ``model`` synchronised across processes (torch's on CUDA, ours elsewhere)."""
    if device.type == "cuda":
        return nn.SyncBatchNorm.convert_sync_batchnorm(model)
    return _convert_to_distributed(model)
