#!/usr/bin/env python
"""Write synthetic WOMD Scenario TFRecord shards.

Example::

    python tools/make_synthetic_womd.py data/synthetic_womd/training --num-scenarios 1000 \
        --num-shards 4 --seed 0 --workers 2 --split training [--preset womd|simple] [--realism clean|womd|noisy]

writes ``training.tfrecord-00000-of-00004`` ... into OUT_DIR. Runs from any working directory.
The same arguments give byte-identical files, whatever ``--workers`` is.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from any working directory

from mtr_kinematic.synthetic import PRESETS, REALISM_LEVELS, SPLITS, write_synthetic_shards  # noqa: E402

_DEFAULT_SEED = {"training": 0, "validation": 1, "testing": 2}


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out_dir", type=Path, help="output folder for the shards (created)")
    p.add_argument("--num-scenarios", type=int, default=100, help="total scenarios (default 100)")
    p.add_argument("--num-shards", type=int, default=1, help="number of TFRecord files (default 1)")
    p.add_argument(
        "--seed",
        type=int,
        default=None,
        help="dataset seed (default: 0 training, 1 validation, 2 testing, so splits differ)",
    )
    p.add_argument("--workers", type=int, default=1, help="generator processes (default 1)")
    p.add_argument(
        "--split",
        choices=SPLITS,
        default="training",
        help="shard name prefix; 'testing' keeps only the 11 history steps valid (default training)",
    )
    p.add_argument(
        "--preset",
        choices=PRESETS,
        default="womd",
        help="womd: WOMD-like city scenes (default); simple: one road or intersection, few agents, "
        "bicycle-model vehicles, no noise (small and fast, for tests)",
    )
    p.add_argument(
        "--realism",
        choices=tuple(REALISM_LEVELS),
        default="womd",
        help="motion/observation noise level of the womd preset: clean, womd (default) or noisy",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    for name in ("num_scenarios", "num_shards", "workers"):
        value = getattr(args, name)
        if value < (0 if name == "num_scenarios" else 1):
            p.error(f"--{name.replace('_', '-')} must be >= {0 if name == 'num_scenarios' else 1}, got {value}")
    if args.seed is None:
        args.seed = _DEFAULT_SEED[args.split]
    if args.seed < 0:
        p.error(f"--seed must be >= 0, got {args.seed}")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    t0 = time.perf_counter()
    paths = write_synthetic_shards(
        args.out_dir,
        args.num_scenarios,
        args.num_shards,
        seed=args.seed,
        workers=args.workers,
        split=args.split,
        progress=not args.no_progress,
        preset=args.preset,
        realism=args.realism,
    )
    elapsed = time.perf_counter() - t0
    size = sum(p.stat().st_size for p in paths)
    rate = args.num_scenarios / elapsed if elapsed > 0 else float("inf")
    print(
        f"wrote {args.num_scenarios} {args.split} scenarios (seed {args.seed}, preset {args.preset}) into {len(paths)} shard(s) "
        f"under {args.out_dir.resolve()}: {size / 1e6:.1f} MB in {elapsed:.1f} s "
        f"({rate:.1f} scenarios/s, {args.workers} worker(s))"
    )
    for p in paths:
        print(f"  {p.name}  {p.stat().st_size / 1e6:.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
