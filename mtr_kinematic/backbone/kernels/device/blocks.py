"""How the ``device`` forms size their blocks: whole-batch ops, cut into blocks of whole samples only when the
temporaries would not fit a share of the device's memory."""

from __future__ import annotations

import os
from typing import List, Optional, Tuple, Union

import torch

__all__ = ["DEVICE_BLOCK_SHARE", "device_block_bytes", "sample_blocks"]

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


def sample_blocks(num_samples: int, bytes_per_sample: int, device: Union[torch.device, str]) -> List[Tuple[int, int]]:
    """``[(s0, s1), ...]``: consecutive sample ranges whose temporaries fit :func:`device_block_bytes`
    (one range for the whole batch unless it does not fit)."""
    budget = device_block_bytes(device)
    if budget is None or num_samples == 0:
        return [(0, num_samples)]
    per_block = max(1, budget // max(1, bytes_per_sample))
    return [(s0, min(num_samples, s0 + per_block)) for s0 in range(0, num_samples, per_block)]
