"""TFRecord shards of synthetic scenarios, named like WOMD's, byte-identical for any worker count."""

from __future__ import annotations

import multiprocessing as mp
import os
from pathlib import Path
from typing import Any, Iterator, List, Tuple, Union

from mtr_kinematic.data.tfrecord import write_tfrecord

from .generator import check_realism, check_split, generate_scenario


def shard_file_names(split: str, num_shards: int) -> List[str]:
    """WOMD-style shard names, e.g. ``training.tfrecord-00000-of-00004``."""
    check_split(split)
    if num_shards < 1:
        raise ValueError(f"num_shards must be >= 1, got {num_shards}")
    return [f"{split}.tfrecord-{k:05d}-of-{num_shards:05d}" for k in range(num_shards)]


def _shard_ranges(num_scenarios: int, num_shards: int) -> List[Tuple[int, int]]:
    """Contiguous [start, stop) scenario index ranges per shard (sizes differ by at most one)."""
    base, extra = divmod(num_scenarios, num_shards)
    out, start = [], 0
    for k in range(num_shards):
        stop = start + base + (1 if k < extra else 0)
        out.append((start, stop))
        start = stop
    return out


def _serialize(args: Tuple[int, int, str, str, Any]) -> bytes:
    """Deterministic wire bytes of ``generate_scenario(seed, index, split, preset, realism)`` (a pool task)."""
    seed, index, split, preset, realism = args
    return generate_scenario(seed, index, split, preset, realism).SerializeToString(deterministic=True)


def write_synthetic_shards(
    out_dir: Union[str, "os.PathLike[str]"],
    num_scenarios: int,
    num_shards: int = 1,
    seed: int = 0,
    workers: int = 1,
    split: str = "training",
    progress: bool = False,
    preset: str = "womd",
    realism: Any = None,
) -> List[Path]:
    """Generate ``num_scenarios`` scenarios into ``num_shards`` TFRecord shards under ``out_dir``.

    Scenario ``i`` is ``generate_scenario(seed, i, split)``; shard ``k`` holds a contiguous block of
    indices. Files are named like WOMD's (``<split>.tfrecord-00000-of-00004``) and written atomically.
    Output bytes depend only on (num_scenarios, num_shards, seed, split), not on ``workers``.

    Args:
        out_dir: folder for the shards (created).
        num_scenarios: total number of scenarios (>= 0).
        num_shards: number of files (>= 1).
        seed: dataset seed.
        workers: processes used for generation (1: in this process).
        split: ``training``, ``validation`` or ``testing`` (testing: no future states).
        progress: show a tqdm progress bar.
        preset, realism: as in :func:`generate_scenario`.

    Returns:
        The shard paths in order.
    """
    check_split(split)
    realism = check_realism(preset, realism)
    if num_scenarios < 0:
        raise ValueError(f"num_scenarios must be >= 0, got {num_scenarios}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    names = shard_file_names(split, num_shards)
    ranges = _shard_ranges(num_scenarios, num_shards)
    tasks = [(int(seed), i, split, preset, realism) for i in range(num_scenarios)]

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=num_scenarios, desc=f"synthetic {split}", unit="scn")

    def records(stream: Iterator[bytes], count: int) -> Iterator[bytes]:
        """The next ``count`` records of ``stream``, advancing the progress bar."""
        for _ in range(count):
            rec = next(stream)
            if bar is not None:
                bar.update(1)
            yield rec

    paths = []
    pool = None
    try:
        if workers > 1 and num_scenarios > 1:
            ctx = mp.get_context("spawn" if os.name == "nt" else "fork")
            pool = ctx.Pool(workers)
            stream = pool.imap(_serialize, tasks, chunksize=max(1, min(16, num_scenarios // (4 * workers) or 1)))
        else:
            stream = map(_serialize, tasks)
        for name, (start, stop) in zip(names, ranges):
            path = out_dir / name
            write_tfrecord(path, records(stream, stop - start))
            paths.append(path)
    finally:
        if pool is not None:
            pool.close()
            pool.join()
        if bar is not None:
            bar.close()
    return paths
