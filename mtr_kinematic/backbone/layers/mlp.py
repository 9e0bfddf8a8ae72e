"""Stacks of ``Linear`` (+ ``BatchNorm1d``) + ``ReLU`` layers with MTR's checkpoint layout.

The ``nn.Sequential`` indices produced here are part of the checkpoint format: a hidden layer is
``[Linear(bias=False), BatchNorm1d, ReLU]`` (three slots) or, with ``without_norm``,
``[Linear(bias=True), ReLU]`` (two slots); with ``ret_before_act`` the last layer is a single
``Linear(bias=True)`` slot.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn as nn

from .. import kernels
from .masked_rows import masked_rows, put_rows, take_rows

__all__ = ["build_mlps", "apply_to_valid"]


def apply_to_valid(module: nn.Module, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Run ``module`` on the rows ``x[mask]`` only (BatchNorm statistics see valid rows only); zeros elsewhere.

    Args:
        module: maps ``(M, C)`` to ``(M, C_out)``.
        x: ``(*mask.shape, C)``.
        mask: bool, the leading dims of ``x``.

    Returns:
        ``(*mask.shape, C_out)``, same dtype/device as ``x``; rows outside ``mask`` are 0 (no bias added).

    ``device`` kernels, for a module without BatchNorm (whose rows are independent): ``module(x)`` on every row with
    the rows outside ``mask`` set to 0 (no gather, no scatter, no host sync); the same values and gradients.
    Elsewhere the valid rows are gathered (a host sync for their count), mapped and scattered back.
    """
    if kernels.kernel_path(x) == "device" and not _has_batch_norm(module):
        return module(x).masked_fill(~mask[..., None], 0.0)
    rows = masked_rows(mask)
    valid_out = module(take_rows(x, rows, mask.dim()))
    return put_rows(valid_out, rows, mask.shape)  # the module's output dtype (autocast)


def _has_batch_norm(module: nn.Module) -> bool:
    return any(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in module.modules())


def _hidden_block(c_in: int, c_out: int, without_norm: bool) -> list[nn.Module]:
    if without_norm:
        return [nn.Linear(c_in, c_out, bias=True), nn.ReLU()]
    return [nn.Linear(c_in, c_out, bias=False), nn.BatchNorm1d(c_out), nn.ReLU()]


def build_mlps(
    c_in: int,
    mlp_channels: Sequence[int] | None = None,
    ret_before_act: bool = False,
    without_norm: bool = False,
) -> nn.Sequential:
    """Build an MLP ``c_in -> mlp_channels[0] -> ... -> mlp_channels[-1]``.

    Args:
        c_in: input width.
        mlp_channels: output width of every layer, in order (at least one entry).
        ret_before_act: make the last layer a bare ``Linear(bias=True)`` (no norm, no activation).
        without_norm: hidden layers are ``Linear(bias=True) + ReLU`` instead of
            ``Linear(bias=False) + BatchNorm1d + ReLU``.

    Returns:
        ``nn.Sequential`` mapping ``(M, c_in)`` to ``(M, mlp_channels[-1])``. With BatchNorm the input
        must be 2-D (rows = samples).
    """
    if not mlp_channels:
        raise ValueError(f"build_mlps: mlp_channels must list at least one width, got {mlp_channels!r}")
    widths = [int(c) for c in mlp_channels]
    if any(c <= 0 for c in widths) or int(c_in) <= 0:
        raise ValueError(f"build_mlps: widths must be positive, got c_in={c_in} and mlp_channels={widths}")
    modules: list[nn.Module] = []
    width_in = int(c_in)
    for i, width_out in enumerate(widths):
        if ret_before_act and i == len(widths) - 1:
            modules.append(nn.Linear(width_in, width_out, bias=True))
        else:
            modules.extend(_hidden_block(width_in, width_out, without_norm))
        width_in = width_out
    return nn.Sequential(*modules)
