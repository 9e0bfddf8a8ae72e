"""Dropout in the kernel path's form (:mod:`..kernels`): ``F.dropout`` (``reference``, ``device``) or 1-byte masks
from cheap random bits (``cpu``, :mod:`..kernels.cpu.dropout`; speed and memory: ``benchmarks/bench_dropout.py``)."""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..kernels import UsesKernels, form, register_form, resolve_path

__all__ = ["Dropout", "dropout", "relu_dropout_"]


def dropout(x: torch.Tensor, p: float, training: bool = True, kernels: str = "auto") -> torch.Tensor:
    """``F.dropout(x, p, training)`` (the masks of the ``cpu`` form differ for the same seed: another draw, the same
    distribution). ``kernels``: the requested kernel path (one of :data:`..kernels.KERNELS`)."""
    return form("dropout", resolve_path(kernels, x))(x, p, training)


def relu_dropout_(x: torch.Tensor, p: float, training: bool = True, kernels: str = "auto") -> torch.Tensor:
    """``dropout(relu(x), p, training)``, computed in ``x``'s own storage where the form allows (``x`` must not be
    needed elsewhere, e.g. a fresh Linear output): ``reference`` out of place, ``device`` with an in-place ReLU,
    ``cpu`` keeping only its output for backward."""
    return form("relu_dropout", resolve_path(kernels, x))(x, p, training)


@register_form("dropout", "reference")
def plain_dropout(x: torch.Tensor, p: float, training: bool = True) -> torch.Tensor:
    """``F.dropout``."""
    return F.dropout(x, p=p, training=training)


@register_form("relu_dropout", "reference")
def plain_relu_dropout(x: torch.Tensor, p: float, training: bool = True) -> torch.Tensor:
    """``F.dropout(F.relu(x))`` out of place."""
    return F.dropout(F.relu(x), p=p, training=training)


class Dropout(UsesKernels, nn.Dropout):
    """``nn.Dropout`` (same attributes and state dict, i.e. none) running :func:`dropout` on its kernel path."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.inplace:
            return super().forward(x)
        return dropout(x, self.p, self.training, kernels=self.kernels)
