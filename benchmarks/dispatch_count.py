"""Count the aten ops a piece of PyTorch code dispatches: a proxy for GPU kernel launches measured on any device.

On a GPU nearly every compute op is one kernel launch, and at MTR's sizes a training step can be bound by the
launches rather than the arithmetic. :class:`DispatchCounter` is a ``TorchDispatchMode`` that sorts every op that
reaches the dispatcher (forward and backward; the autograd engine carries the mode into backward) into:

- ``views``: ops that only make a new view of existing storage (``view``, ``slice``, ``transpose``, ``expand``, ...,
  i.e. ``OpOverload.is_view``, plus ``_unsafe_view``, ``alias`` and ``lift_fresh``): no kernel on a GPU;
- ``allocations``: ``empty*`` factories (memory from the caching allocator, no kernel);
- ``compute``: everything else (each one a kernel launch, or a few, on a GPU);
- ``syncs``: the subset of ops that make the host wait for the device: reading a value back
  (``_local_scalar_dense``: ``.item()``, ``bool(t)``, ``int(t)``), ops whose output shape depends on the data
  (``nonzero``, ``masked_select``, ``unique``, boolean-mask ``index`` / ``index_put_``, ``repeat_interleave``
  without ``output_size``, ``bincount``), comparisons returning a Python bool (``equal``, ``allclose``),
  copies from another device to the CPU, and the Python-level reads ``Tensor.tolist()`` / ``Tensor.numpy()``
  (which bypass the dispatcher and are patched for the duration of the mode).

:meth:`DispatchCounter.as_ops` counts a block of code as a given number of compute ops (e.g. a compiled CUDA
extension's kernel replaced on the CPU by a pure-torch stand-in). Counts are per thread: code that spreads work
over Python threads must run on the counting thread (e.g. ``torch.set_num_threads(1)``).

A benchmark helper (``benchmarks/bench_device_path.py`` imports it from this folder), not part of the package.
"""

from __future__ import annotations

import collections
import contextlib
from typing import Any, Dict, Iterator, Optional

import torch
from torch.utils._python_dispatch import TorchDispatchMode

__all__ = ["DispatchCounter", "SYNC_OPS"]

_aten = torch.ops.aten

#: Ops that always make the host wait for the device.
SYNC_OPS = frozenset(
    {
        "aten::_local_scalar_dense",
        "aten::nonzero",
        "aten::masked_select",
        "aten::unique_consecutive",
        "aten::_unique",
        "aten::_unique2",
        "aten::unique_dim",
        "aten::equal",
        "aten::bincount",
        "aten::allclose",
    }
)
_EXTRA_VIEWS = frozenset({"aten::_unsafe_view", "aten::alias", "aten::lift_fresh", "aten::detach"})
_ALLOCATIONS = frozenset(
    {"aten::empty", "aten::empty_like", "aten::empty_strided", "aten::new_empty", "aten::new_empty_strided"}
)


def _is_bool_index(x: Any) -> bool:
    return isinstance(x, torch.Tensor) and x.dtype in (torch.bool, torch.uint8)


def _sync_reason(name: str, func: Any, args: tuple, kwargs: dict) -> Optional[str]:
    if name in SYNC_OPS:
        return name
    if name in ("aten::index", "aten::index_put", "aten::index_put_", "aten::_index_put_impl_"):
        indices = args[1] if len(args) > 1 else kwargs.get("indices", ())
        if any(_is_bool_index(i) for i in (indices or ())):
            return f"{name} (boolean mask)"
    if name == "aten::repeat_interleave" and func._overloadname == "Tensor" and kwargs.get("output_size") is None:
        return "aten::repeat_interleave (no output_size)"  # reads repeats.sum() back
    if name in ("aten::_to_copy", "aten::copy_"):
        src = args[1] if name == "aten::copy_" else args[0]
        dst_device = args[0].device if name == "aten::copy_" else kwargs.get("device")
        if isinstance(src, torch.Tensor) and dst_device is not None:
            if torch.device(dst_device).type == "cpu" and src.device.type not in ("cpu", "meta"):
                return f"{name} (device to host)"
    return None


class DispatchCounter(TorchDispatchMode):
    """Counts dispatched ops (see the module docstring). Use as a context manager; read the attributes after.

    Attributes:
        compute, views, allocations, syncs: totals.
        by_op: ``Counter`` of compute ops by name; sync_by_reason: ``Counter`` of the syncs by reason.
    """

    def __init__(self) -> None:
        super().__init__()
        self.compute = self.views = self.allocations = self.syncs = 0
        self.by_op: collections.Counter = collections.Counter()
        self.sync_by_reason: collections.Counter = collections.Counter()
        self._suspended = 0
        self._patched: list = []

    # ------------------------------------------------------------------ counting
    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if not self._suspended:
            self._count(func, args, kwargs)
        return func(*args, **kwargs)

    def _count(self, func, args, kwargs) -> None:
        name = func._schema.name
        reason = _sync_reason(name, func, args, kwargs)
        if reason is not None:
            self.syncs += 1
            self.sync_by_reason[reason] += 1
        if func.is_view or name in _EXTRA_VIEWS:
            self.views += 1
        elif name in _ALLOCATIONS:
            self.allocations += 1
        else:
            self.compute += 1
            self.by_op[name] += 1

    def _python_sync(self, reason: str) -> None:
        if not self._suspended:
            self.syncs += 1
            self.sync_by_reason[reason] += 1

    @contextlib.contextmanager
    def as_ops(self, name: str, compute: int = 1, allocations: int = 0) -> Iterator[None]:
        """Count the block as ``compute`` compute ops named ``name`` (and ``allocations``), whatever it dispatches."""
        self._suspended += 1
        try:
            yield
        finally:
            self._suspended -= 1
        if not self._suspended:
            self.compute += compute
            self.allocations += allocations
            self.by_op[name] += compute

    # ------------------------------------------------------------------ Python-level reads
    def __enter__(self):
        counter = self
        for attr, reason in (("tolist", "Tensor.tolist"), ("numpy", "Tensor.numpy")):
            original = getattr(torch.Tensor, attr)

            def patched(t, *a, _original=original, _reason=reason, **k):
                counter._python_sync(_reason)
                return _original(t, *a, **k)

            setattr(torch.Tensor, attr, patched)
            self._patched.append((attr, original))
        return super().__enter__()

    def __exit__(self, *exc):
        try:
            return super().__exit__(*exc)
        finally:
            for attr, original in reversed(self._patched):
                setattr(torch.Tensor, attr, original)
            self._patched.clear()

    def summary(self) -> Dict[str, Any]:
        """The totals, the 15 most frequent compute ops and the syncs by reason, as a plain dict."""
        return {
            "compute": self.compute,
            "views": self.views,
            "allocations": self.allocations,
            "syncs": self.syncs,
            "top_compute_ops": dict(self.by_op.most_common(15)),
            "syncs_by_reason": dict(self.sync_by_reason),
        }
