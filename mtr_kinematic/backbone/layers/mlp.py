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

from ..kernels import form, register_form, resolve_path
from .masked_rows import masked_rows, put_rows, take_rows

__all__ = ["apply_to_valid", "build_mlps", "gather_map_scatter", "gathered_apply", "has_batch_norm"]


def apply_to_valid(module: nn.Module, x: torch.Tensor, mask: torch.Tensor, kernels: str = "auto") -> torch.Tensor:
    """Run ``module`` on the rows ``x[mask]`` only (BatchNorm statistics see valid rows only); zeros elsewhere.

    Args:
        module: maps ``(M, C)`` to ``(M, C_out)``.
        x: ``(*mask.shape, C)``.
        mask: bool, the leading dims of ``x``.
        kernels: the requested kernel path (one of :data:`..kernels.KERNELS`).

    Returns:
        ``(*mask.shape, C_out)``, same dtype/device as ``x``; rows outside ``mask`` are 0 (no bias added).
    """
    return form("apply_to_valid", resolve_path(kernels, x))(module, x, mask)


def gather_map_scatter(module: nn.Module, x: torch.Tensor, mask: torch.Tensor, kernels: str) -> torch.Tensor:
    """:func:`apply_to_valid` by gathering the valid rows (a host sync for their count), mapping them and scattering
    them back with :func:`.masked_rows.put_rows` on ``kernels``."""
    rows = masked_rows(mask)
    valid_out = module(take_rows(x, rows, mask.dim()))
    return put_rows(valid_out, rows, mask.shape, kernels=kernels)  # the module's output dtype (autocast)


@register_form("apply_to_valid", "reference")
def gathered_apply(module: nn.Module, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The ``reference`` form: :func:`gather_map_scatter`."""
    return gather_map_scatter(module, x, mask, kernels="reference")


def has_batch_norm(module: nn.Module) -> bool:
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
