"""Data loaders for the engine: a training order that is a function of (seed, epoch), and eval shards
that hold every scene exactly once.

:class:`EpochSampler` shuffles with a generator seeded by ``(seed, epoch)``, pads the order (like
``DistributedSampler``) to a multiple of the world size, gives rank ``r`` the items ``r, r + W, ...``
and can start part-way into an epoch (``start_batch``). So a resumed run, even from a mid-epoch
``latest_model.pth``, sees exactly the batches the uninterrupted run would have seen.

:class:`ShardSampler` (evaluation) gives rank ``r`` the items ``r, r + W, ...`` *without* padding, so
gathering every rank's predictions and sorting them by dataset index yields each scene once,
whatever ``W`` is.
"""

from __future__ import annotations

import logging
from typing import Any, Iterator, List, Mapping, Optional, Tuple

import torch
from torch.utils.data import DataLoader, Sampler

from mtr_kinematic.engine.distributed import DistInfo
from mtr_kinematic.engine.preemption import ignore_in_worker

__all__ = ["EpochSampler", "ShardSampler", "IndexedDataset", "build_train_loader", "build_eval_loader", "mix_seed"]


def mix_seed(*parts: int) -> int:
    """A 63-bit seed from integers (SplitMix64-style mixing; deterministic across processes)."""
    x = 0x9E3779B97F4A7C15
    for p in parts:
        x = (x ^ (int(p) & 0xFFFFFFFFFFFFFFFF)) * 0xBF58476D1CE4E5B9 & 0xFFFFFFFFFFFFFFFF
        x ^= x >> 31
    return x & 0x7FFFFFFFFFFFFFFF


class EpochSampler(Sampler[int]):
    """Training order of one rank: a seeded permutation per epoch, padded to the world size.

    Args:
        num_items: dataset length.
        batch_size: per-process batch (scenes), for ``start_batch``.
        rank, world_size: this process and the job size.
        seed: the run seed.
        shuffle: permute (True) or keep the dataset order.
    """

    def __init__(
        self, num_items: int, batch_size: int, rank: int = 0, world_size: int = 1, seed: int = 0, shuffle: bool = True
    ) -> None:
        self.num_items, self.batch_size = int(num_items), int(batch_size)
        self.rank, self.world_size, self.seed, self.shuffle = int(rank), int(world_size), int(seed), shuffle
        self.epoch = 0
        self.start_batch = 0

    def set_epoch(self, epoch: int, start_batch: int = 0) -> None:
        """Select the epoch's order and skip its first ``start_batch`` batches of this rank."""
        self.epoch, self.start_batch = int(epoch), int(start_batch)

    def _per_rank(self) -> int:
        return -(-self.num_items // self.world_size)

    def order(self) -> List[int]:
        """This rank's full order for the current epoch (before ``start_batch`` is applied)."""
        if self.shuffle:
            g = torch.Generator().manual_seed(mix_seed(self.seed, self.epoch))
            order = torch.randperm(self.num_items, generator=g).tolist()
        else:
            order = list(range(self.num_items))
        total = self._per_rank() * self.world_size
        while len(order) < total:  # pad by repeating the beginning, as DistributedSampler does
            order += order[: total - len(order)]
        return order[self.rank : total : self.world_size]

    def __iter__(self) -> Iterator[int]:
        return iter(self.order()[self.start_batch * self.batch_size :])

    def __len__(self) -> int:
        return max(self._per_rank() - self.start_batch * self.batch_size, 0)


class ShardSampler(Sampler[int]):
    """Items ``rank, rank + W, ...`` of ``range(num_items)``, unpadded (evaluation)."""

    def __init__(self, num_items: int, rank: int = 0, world_size: int = 1) -> None:
        self.indices = list(range(int(rank), int(num_items), int(world_size)))

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices)

    def __len__(self) -> int:
        return len(self.indices)


class IndexedDataset(torch.utils.data.Dataset):
    """Wraps a dataset so that each collated batch also carries the dataset indices it holds.

    Every attribute of the wrapped dataset (``collate_batch``, ``generate_prediction_dicts``, ``infos``,
    ...) stays reachable; the batch gains ``'dataset_index'``: a list of ints, one per scene.
    """

    def __init__(self, dataset: Any) -> None:
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> Tuple[int, Any]:
        return index, self.dataset[index]

    def __getattr__(self, name: str) -> Any:
        if name == "dataset":  # not yet set (unpickling in a worker)
            raise AttributeError(name)
        return getattr(self.dataset, name)

    def collate_batch(self, items: List[Tuple[int, Any]]) -> dict:
        batch = self.dataset.collate_batch([item for _, item in items])
        batch["dataset_index"] = [index for index, _ in items]
        return batch


class _WorkerInit:
    """Every worker ignores the preemption signals (the main process saves and stops the workers itself),
    then runs ``then(worker_id)`` if given. A class, so that it pickles for spawned workers."""

    def __init__(self, then: Any = None) -> None:
        self.then = then

    def __call__(self, worker_id: int) -> None:
        ignore_in_worker(worker_id)
        if self.then is not None:
            self.then(worker_id)


_REAPER_REGISTERED = False


def _reap_workers_at_exit() -> None:
    """At interpreter exit, SIGKILL the daemonic children still alive: data-loader workers of an iterator that an
    exception kept alive.

    They ignore SIGTERM (:func:`~mtr_kinematic.engine.preemption.ignore_in_worker`), so ``multiprocessing``'s own
    exit handler, which terminates daemonic children with SIGTERM and then joins them, would wait for them forever.
    Registered after ``multiprocessing``'s handler, so it runs before it; it does what that handler means to do.
    """
    import multiprocessing
    import signal

    children = [child for child in multiprocessing.active_children() if child.daemon]
    if children:
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)  # torch's SIGCHLD handler would raise for a killed worker
    for child in children:
        child.kill()
        child.join(timeout=5)


def _register_reaper() -> None:
    global _REAPER_REGISTERED
    if not _REAPER_REGISTERED:
        import atexit
        import multiprocessing.util  # noqa: F401 - its exit handler first, so that ours runs before it

        atexit.register(_reap_workers_at_exit)
        _REAPER_REGISTERED = True


def _loader(
    dataset: Any,
    batch_size: int,
    sampler: Sampler,
    workers: int,
    seed: int,
    drop_last: bool,
    worker_init_fn: Any = None,
) -> DataLoader:
    if workers > 0:
        _register_reaper()
    g = torch.Generator().manual_seed(mix_seed(seed, 0x5EED))
    return DataLoader(
        dataset,
        batch_size=batch_size,
        sampler=sampler,
        num_workers=workers,
        collate_fn=dataset.collate_batch,
        pin_memory=torch.cuda.is_available(),
        drop_last=drop_last,
        generator=g,
        worker_init_fn=_WorkerInit(worker_init_fn),
        persistent_workers=False,
    )


def build_train_loader(
    data_cfg: Mapping[str, Any],
    batch_size: int,
    info: DistInfo,
    workers: int,
    seed: int,
    logger: Optional[logging.Logger] = None,
    add_worker_init_fn: bool = False,
) -> Tuple[Any, DataLoader, EpochSampler]:
    """``(dataset, loader, sampler)`` for training; call ``sampler.set_epoch(epoch, start_batch)`` per epoch."""
    from mtr_kinematic.data import build_dataset, seed_numpy_in_worker

    dataset = build_dataset(data_cfg, training=True, logger=logger)
    sampler = EpochSampler(len(dataset), batch_size, info.rank, info.world_size, seed=seed, shuffle=True)
    drop_last = bool(data_cfg.get("DATALOADER_DROP_LAST", False))
    loader = _loader(
        dataset, batch_size, sampler, workers, seed, drop_last, seed_numpy_in_worker if add_worker_init_fn else None
    )
    return dataset, loader, sampler


def build_eval_loader(
    data_cfg: Mapping[str, Any], batch_size: int, info: DistInfo, workers: int, logger: Optional[logging.Logger] = None
) -> Tuple[Any, DataLoader]:
    """``(dataset, loader)`` for evaluation; batches carry ``'dataset_index'`` (see :class:`IndexedDataset`)."""
    from mtr_kinematic.data import build_dataset

    dataset = build_dataset(data_cfg, training=False, logger=logger)
    wrapped = IndexedDataset(dataset)
    sampler = ShardSampler(len(dataset), info.rank, info.world_size)
    return dataset, _loader(wrapped, batch_size, sampler, workers, 0, False)
