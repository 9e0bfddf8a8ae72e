"""Run a loop of small, cache-sized tensor ops on one intra-op thread.

The blocked kernels (:mod:`.local_attention` gather, :mod:`.knn`, :mod:`.point_distance`) issue hundreds
of small ops per call. Each op with an OpenMP parallel region ends in a barrier; when another process
holds one of the cores (the shared 2-core box, DataLoader workers), the barrier waits for the preempted
thread and a 0.1 ms op takes several ms: measured on the 2-core box under load, the encoder's gather
went from 0.03 s to 1.9 s with 2 threads. On one thread the ops keep their cost (they are memory-bound
and cache-resident; 1 thread was also faster without load for these sizes).
"""
from __future__ import annotations

import contextlib
from typing import Iterator

import torch

__all__ = ["single_intra_op_thread"]


@contextlib.contextmanager
def single_intra_op_thread(enabled: bool = True) -> Iterator[None]:
    """``torch.set_num_threads(1)`` for the block (CPU tensors only; restored afterwards, also on error)."""
    previous = torch.get_num_threads()
    if not enabled or previous == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)
