#!/usr/bin/env python
"""Statistics of preprocessed WOMD-style scenarios (real or synthetic), as a table, JSON and histograms.

Usage::

    python tools/womd_stats.py PREPROCESSED_ROOT [--split training] [--json OUT.json] [--hist-dir DIR]
                               [--hist-only NAME ...] [--compare OTHER_ROOT] [--compare-split SPLIT]
                               [--names A B] [--max-scenes N] [--workers W]

PREPROCESSED_ROOT is a folder written by ``tools/preprocess_waymo.py`` (or upstream MTR's
``data_preprocess.py``): it holds ``processed_scenarios_<split>/sample_*.pkl``. The table lists every
statistic of :mod:`mtr_kinematic.data.stats`: per-scene rows as ``median [p5, p95] (min-max)`` over
scenes, pooled rows (speeds, accelerations, yaw rates, curvatures, jitter, lane distances of the
moving tracks) as ``median [p5, p95] p99``. ``--compare`` adds a second root as a second column.
Runs from any working directory.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from any working directory

from mtr_kinematic.data import stats as st  # noqa: E402


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("root", type=Path, help="preprocessed root (holds processed_scenarios_<split>/)")
    p.add_argument("--split", default="training", help="split to read (default training)")
    p.add_argument("--compare", type=Path, default=None, help="a second preprocessed root, shown side by side")
    p.add_argument("--compare-split", default=None, help="split of --compare (default: --split)")
    p.add_argument("--json", type=Path, default=None, help="write the summaries to this JSON file")
    p.add_argument("--hist-dir", type=Path, default=None, help="write one histogram PNG per statistic here")
    p.add_argument(
        "--hist-only",
        nargs="+",
        default=None,
        metavar="NAME",
        help="with --hist-dir: plot only these statistics (names as in the table)",
    )
    p.add_argument("--max-scenes", type=int, default=None, help="read only the first N scenes of each root")
    p.add_argument("--workers", type=int, default=1, help="processes reading the pickles (default 1)")
    p.add_argument(
        "--names", nargs=2, default=None, metavar=("NAME", "OTHER"), help="column names (default: the folder names)"
    )
    args = p.parse_args(argv)
    if args.workers < 1:
        p.error(f"--workers must be >= 1, got {args.workers}")
    if args.max_scenes is not None and args.max_scenes < 1:
        p.error(f"--max-scenes must be >= 1, got {args.max_scenes}")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    roots = [(args.root, args.split)]
    if args.compare is not None:
        roots.append((args.compare, args.compare_split or args.split))
    names = list(args.names) if args.names else [r.resolve().name or str(r) for r, _ in roots]
    names = names[: len(roots)]
    sets = []
    try:
        for root, split in roots:
            sets.append(st.collect_stats(root, split, max_scenes=args.max_scenes, workers=args.workers))
    except (FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    summaries = [st.summarize(s) for s in sets]
    print(st.format_table(summaries, names))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({n: s for n, s in zip(names, summaries)}, indent=1))
        print(f"wrote {args.json}")
    if args.hist_dir is not None:
        try:
            paths = st.save_histograms(sets, names, args.hist_dir, only=args.hist_only)
        except ValueError as err:
            print(f"error: --hist-only: {err}", file=sys.stderr)
            return 2
        print(f"wrote {len(paths)} histograms into {args.hist_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
