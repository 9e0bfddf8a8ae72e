"""Small shims that keep the ops importable on older torch (the plugin path supports torch >= 1.10).

- :func:`eager_only`: ``torch.compiler.disable`` where it exists (torch >= 2.1), else the function itself
  (nothing compiles there anyway).
- :func:`stable_argsort`: ``torch.sort(x, stable=True).indices`` (torch >= 1.9), the same order as
  ``torch.argsort(x, stable=True)`` (torch >= 1.13).
"""
from __future__ import annotations

from typing import Callable, TypeVar

import torch

__all__ = ["eager_only", "stable_argsort"]

F = TypeVar("F", bound=Callable)


def eager_only(fn: F) -> F:
    """Keep ``fn`` out of ``torch.compile`` graphs (a graph break), where torch has a compiler."""
    compiler = getattr(torch, "compiler", None)
    disable = getattr(compiler, "disable", None)
    return disable(fn) if disable is not None else fn


def stable_argsort(x: torch.Tensor) -> torch.Tensor:
    """Indices that sort ``x`` (1-D) ascending, ties in their original order."""
    return torch.sort(x, stable=True).indices
