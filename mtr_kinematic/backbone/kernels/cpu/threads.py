"""Run a loop of small, cache-sized tensor ops on one intra-op thread, or split it over Python threads.

Used by the ``cpu`` kernels only. Their blocked loops (:mod:`.local_attention` gather, :mod:`.knn`,
:mod:`.point_distance`, the point stages) issue hundreds of small ops per call. Each op with an OpenMP parallel
region ends in a barrier; when another process holds one of the cores (DataLoader workers, other jobs), the barrier
waits for the preempted thread and a sub-millisecond op takes milliseconds. On one intra-op thread the ops keep their
cost (they are memory-bound and cache-resident).

:func:`spread_blocks` uses the other cores without those barriers: the blocks are split into as many
contiguous parts as ``torch.get_num_threads()``, each part runs on its own Python thread (the caller's
thread takes the first) with one intra-op thread; ATen releases the GIL inside each op. The split depends
only on the number of blocks and threads, so results are reproducible for a given thread count.
"""

from __future__ import annotations

import contextlib
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Iterator, Sequence, TypeVar

import torch

__all__ = ["autocast_on", "single_intra_op_thread", "spread_blocks"]

T = TypeVar("T")
R = TypeVar("R")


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


_pool: ThreadPoolExecutor | None = None
_pool_key: tuple[int, int] = (0, 0)  # (pid, workers)
_pool_lock = threading.Lock()


def _executor(workers: int) -> ThreadPoolExecutor:
    """A process-wide pool of ``workers`` threads (made again after a fork or for another thread count)."""
    global _pool, _pool_key
    key = (os.getpid(), workers)
    with _pool_lock:
        if _pool is None or _pool_key != key:
            if _pool is not None and _pool_key[0] == key[0]:
                _pool.shutdown(wait=False)
            _pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="mtrk-blocks")
            _pool_key = key
        return _pool


def autocast_on() -> bool:
    """Whether autocast is enabled on CPU or CUDA in this thread."""
    try:
        return torch.is_autocast_enabled("cpu") or torch.is_autocast_enabled("cuda")
    except TypeError:  # torch < 2.4
        return torch.is_autocast_cpu_enabled() or torch.is_autocast_enabled()


def _run_part(fn: Callable[[Sequence[T]], R], part: Sequence[T], grad_enabled: bool) -> R:
    torch.set_num_threads(1)  # this thread's OpenMP team: itself
    with torch.set_grad_enabled(grad_enabled):
        return fn(part)


def spread_blocks(fn: Callable[[Sequence[T]], R], blocks: Sequence[T], enabled: bool = True) -> list[R]:
    """``[fn(part) for part in parts]`` with ``blocks`` cut into contiguous parts, one per intra-op thread.

    Args:
        fn: processes a contiguous run of blocks; runs with the caller's grad mode and one intra-op thread.
            Parts run at the same time: ``fn`` may write only what belongs to its own blocks.
        blocks: the work items, in order.
        enabled: ``False`` (e.g. CUDA tensors, or under autocast, which is per thread): one part, on the
            calling thread with its intra-op threads as they are.

    Returns:
        One result per part, in block order (a single one when the work is not split).
    """
    threads = torch.get_num_threads()
    if not enabled or threads == 1 or len(blocks) < 2 or autocast_on():
        if not enabled:
            return [fn(blocks)]
        with single_intra_op_thread():
            return [fn(blocks)]
    parts = min(threads, len(blocks))
    bounds = [len(blocks) * i // parts for i in range(parts + 1)]
    chunks = [blocks[bounds[i] : bounds[i + 1]] for i in range(parts)]
    grad = torch.is_grad_enabled()
    with single_intra_op_thread():
        pool = _executor(threads - 1)  # sized by the thread count, not by this call's parts: no churn
        futures = [pool.submit(_run_part, fn, chunk, grad) for chunk in chunks[1:]]
        try:
            first = fn(chunks[0])
        finally:
            rest = [f.result() for f in futures]  # wait for every part, also when the first one failed
    return [first, *rest]
