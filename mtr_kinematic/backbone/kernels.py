"""The kernel switch: which implementation of every backbone op runs (``MODEL.KERNELS``).

Every op of the portable backbone (kNN, local attention, map collection, the polyline encoders' point stages,
the FFNs, dropout, the masked row gathers and scatters) exists in up to three forms:

- ``reference``: the plainest torch expression (autograd everywhere, ``F.dropout``, no blocking, no threads): the
  definition that the other two are checked against (and the one checked against upstream MTR);
- ``cpu``: the CPU fast paths (blocking for caches, work spread over threads, hand-written backward passes,
  recomputation, cheap dropout masks); CPU tensors only;
- ``device``: what a GPU runs: whole-batch vectorised ops, few kernel launches, host synchronisations only where an
  output shape depends on the data; any device (``cuda``, ``mps``, ``meta``, and ``cpu`` when forced).

Requested values are those and ``auto`` (the default): ``cpu`` for CPU tensors, ``device`` for any other device.
The value in force is, in order of precedence:

1. the innermost :func:`use_kernels` block (tests, benchmarks);
2. the environment variable :data:`ENV_VAR` (``MTR_KINEMATIC_KERNELS=device pytest ...``);
3. ``MODEL.KERNELS`` of the model being run (:class:`~mtr_kinematic.backbone.model.MotionTransformer` enters
   :func:`configured_kernels` around its forward);
4. ``auto``.

Ops call :func:`kernel_path` with a tensor (or device) they work on and get ``'reference'``, ``'cpu'`` or
``'device'``. The choice is made in the forward pass; backward passes follow what the forward chose. The setting is
process-wide inside a ``with`` block (not per thread).
"""

from __future__ import annotations

import contextlib
import os
from typing import Iterator, List, Optional, Union

import torch

__all__ = [
    "DEVICE_BLOCK_SHARE",
    "ENV_VAR",
    "KERNELS",
    "check_kernels",
    "configured_kernels",
    "device_block_bytes",
    "kernel_path",
    "requested_kernels",
    "sample_blocks",
    "use_kernels",
]

#: The accepted values of ``MODEL.KERNELS`` / :func:`use_kernels` / :data:`ENV_VAR`.
KERNELS = ("auto", "cpu", "device", "reference")

#: Environment variable that forces a kernel path (above ``MODEL.KERNELS``, below :func:`use_kernels`).
ENV_VAR = "MTR_KINEMATIC_KERNELS"

_explicit: List[str] = []
_configured: List[str] = []


def check_kernels(value: object, where: str = "MODEL.KERNELS") -> str:
    """Return ``value`` if it is one of :data:`KERNELS`, else raise ``ValueError`` naming ``where``."""
    if not isinstance(value, str) or value not in KERNELS:
        raise ValueError(
            f"{where}={value!r} is invalid; allowed values: {', '.join(KERNELS)} "
            "(auto: cpu kernels for CPU tensors, device kernels elsewhere)"
        )
    return value


@contextlib.contextmanager
def use_kernels(name: str) -> Iterator[str]:
    """Force a kernel path for the block (above the environment variable and ``MODEL.KERNELS``)."""
    _explicit.append(check_kernels(name, where="use_kernels(name)"))
    try:
        yield name
    finally:
        _explicit.pop()


@contextlib.contextmanager
def configured_kernels(name: Optional[str]) -> Iterator[None]:
    """The model's ``MODEL.KERNELS`` for the block (below :func:`use_kernels` and the environment variable).
    ``None`` adds nothing."""
    if name is None:
        yield
        return
    _configured.append(check_kernels(name))
    try:
        yield
    finally:
        _configured.pop()


def requested_kernels() -> str:
    """The requested value in force (one of :data:`KERNELS`), before ``auto`` is resolved."""
    if _explicit:
        return _explicit[-1]
    env = os.environ.get(ENV_VAR)
    if env:
        return check_kernels(env, where=f"environment variable {ENV_VAR}")
    if _configured:
        return _configured[-1]
    return "auto"


def kernel_path(where: Union[torch.Tensor, torch.device, str]) -> str:
    """``'reference'``, ``'cpu'`` or ``'device'``: the form of an op to run on ``where``'s device.

    Raises:
        ValueError: ``cpu`` kernels requested for a tensor that is not on the CPU.
    """
    device = where.device if isinstance(where, torch.Tensor) else torch.device(where)
    requested = requested_kernels()
    if requested == "auto":
        return "cpu" if device.type == "cpu" else "device"
    if requested == "cpu" and device.type != "cpu":
        raise ValueError(
            f"kernels 'cpu' run CPU tensors only, got a tensor on {device}; use auto, device or "
            f"reference (MODEL.KERNELS, {ENV_VAR} or use_kernels)"
        )
    return requested


#: Share of a device's memory one block of a blocked ``device`` op may take (see :func:`device_block_bytes`).
DEVICE_BLOCK_SHARE = 8


def device_block_bytes(device: Union[torch.device, str]) -> Optional[int]:
    """Bytes one block of a ``device``-path op may use: ``1 / DEVICE_BLOCK_SHARE`` of the device's memory.

    The ``device`` forms of the kNN and of the map collection work on the whole batch at once and cut it into
    blocks of whole samples only when their temporaries would exceed this (on an 80 GB GPU: 10 GB, so a loop of one
    trip at MTR's per-GPU batch); the number of blocks grows with the batch only beyond that. CUDA: the device's total
    memory; MPS: ``torch.mps.recommended_max_memory()``; CPU (the device path forced): the physical memory;
    ``meta`` (no storage): ``None``, no blocking.
    """
    device = torch.device(device)
    if device.type == "meta":
        return None
    total: Optional[int] = None
    if device.type == "cuda":
        total = torch.cuda.get_device_properties(device).total_memory
    elif device.type == "mps":
        getter = getattr(getattr(torch, "mps", None), "recommended_max_memory", None)
        total = int(getter()) if getter is not None else None
    elif device.type == "cpu":
        try:
            total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
        except (ValueError, OSError, AttributeError):
            total = None
    if not total:
        total = 8 << 30
    return max(1, total // DEVICE_BLOCK_SHARE)


def sample_blocks(num_samples: int, bytes_per_sample: int, device: Union[torch.device, str]) -> List[tuple]:
    """``[(s0, s1), ...]``: consecutive sample ranges whose temporaries fit :func:`device_block_bytes`
    (one range for the whole batch unless it does not fit)."""
    budget = device_block_bytes(device)
    if budget is None or num_samples == 0:
        return [(0, num_samples)]
    per_block = max(1, budget // max(1, bytes_per_sample))
    return [(s0, min(num_samples, s0 + per_block)) for s0 in range(0, num_samples, per_block)]
