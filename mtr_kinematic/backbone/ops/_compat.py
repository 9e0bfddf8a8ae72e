"""Small shims that keep the ops importable on older torch (the plugin path supports torch >= 1.10).

- :func:`eager_only`: ``torch.compiler.disable`` where it exists (torch >= 2.1), else the function itself
  (nothing compiles there anyway).
- :func:`compiling`: ``torch.compiler.is_compiling()`` where it exists, else False.
- :func:`stable_argsort`: ``torch.sort(x, stable=True).indices`` (torch >= 1.9), the same order as
  ``torch.argsort(x, stable=True)`` (torch >= 1.13).
- :func:`smallest_k`: ``topk(k, largest=False)`` of non-negative floats, ranked on their bit patterns.
- :func:`autocast_off`: ``torch.autocast(device_type, enabled=False)`` where the device type has autocast, else a
  no-op (``meta`` has none: ``torch.autocast('meta', ...)`` raises).
"""

from __future__ import annotations

import contextlib
from typing import Callable, ContextManager, TypeVar

import torch

__all__ = ["autocast_off", "compiling", "eager_only", "smallest_k", "stable_argsort"]

F = TypeVar("F", bound=Callable)


def eager_only(fn: F) -> F:
    """Keep ``fn`` out of ``torch.compile`` graphs (a graph break), where torch has a compiler."""
    compiler = getattr(torch, "compiler", None)
    disable = getattr(compiler, "disable", None)
    return disable(fn) if disable is not None else fn


def compiling() -> bool:
    """Whether the caller is being traced by ``torch.compile`` (False where torch has no compiler)."""
    return getattr(getattr(torch, "compiler", None), "is_compiling", lambda: False)()


def stable_argsort(x: torch.Tensor) -> torch.Tensor:
    """Indices that sort ``x`` (1-D) ascending, ties in their original order."""
    return torch.sort(x, stable=True).indices


_SAME_WIDTH_INT = {torch.float32: torch.int32, torch.float64: torch.int64}


def smallest_k(x: torch.Tensor, k: int, dim: int = -1, sorted: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """``x.topk(k, dim, largest=False, sorted=sorted)`` for ``x >= 0`` (``+inf`` allowed; squared distances, norms).

    Non-negative IEEE floats order as their bit patterns read as integers of the same width, and
    ``torch.topk`` ranks integers faster than floats on CPU (``cpu`` kernels). The
    values are gathered back from ``x``, so they are exactly ``x``'s. Ties at the k-th place are
    resolved by ``topk`` as for floats (no promised order). Other dtypes and devices use ``topk`` itself.
    """
    key = _SAME_WIDTH_INT.get(x.dtype)
    if key is None or x.device.type != "cpu":
        return x.topk(k, dim=dim, largest=False, sorted=sorted)
    idx = x.view(key).topk(k, dim=dim, largest=False, sorted=sorted).indices
    return x.gather(dim, idx), idx


def autocast_off(device_type: str) -> ContextManager:
    """A region without autocast for tensors of ``device_type`` (a no-op for device types without autocast)."""
    try:
        return torch.autocast(device_type, enabled=False)
    except (RuntimeError, ValueError):  # e.g. 'meta': "unsupported scalarType"
        return contextlib.nullcontext()
