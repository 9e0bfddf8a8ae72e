#!/usr/bin/env python
"""Compute MTR intention points (k-means over ground-truth endpoints) from a preprocessed training split.

    python tools/compute_intention_points.py DATA_ROOT --out FILE.pkl [--num-points 64] [--seed 0]

DATA_ROOT is the folder written by tools/preprocess_waymo.py (or upstream's data_preprocess.py): it holds
``processed_scenarios_training/`` and ``processed_scenarios_training_infos.pkl``. The output has
upstream's ``cluster_64_center_dict.pkl`` format: ``{TYPE_VEHICLE|TYPE_PEDESTRIAN|TYPE_CYCLIST: float64
(64, 2)}``, agent frame, metres. Point a config at it with
``MODEL.MOTION_DECODER.INTENTION_POINTS_FILE``.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

try:
    import mtr_kinematic  # noqa: F401
except ImportError:  # run from a checkout without installing
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("data_root", type=Path, help="preprocessed data folder (holds the split folder and the info file)")
    p.add_argument("--out", type=Path, required=True, help="output pickle, e.g. data/waymo/cluster_64_center_dict.pkl")
    p.add_argument("--split-dir", default="processed_scenarios_training", help="scene folder under DATA_ROOT")
    p.add_argument("--info-file", default="processed_scenarios_training_infos.pkl", help="info list under DATA_ROOT")
    p.add_argument("--num-points", type=int, default=64, help="intention points per type (default 64)")
    p.add_argument("--seed", type=int, default=0, help="k-means seed (default 0)")
    p.add_argument(
        "--max-endpoints",
        type=int,
        default=None,
        help="cluster at most N endpoints per type (random subset drawn with --seed); default: all",
    )
    p.add_argument("--sample-interval", type=int, default=1, help="use every N-th scenario of the info list")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    from mtr_kinematic.data.intention_points import (
        INTENTION_TYPES,
        compute_intention_points,
        endpoints_by_type,
        iter_scenes_from_infos,
        save_intention_points,
    )
    from mtr_kinematic.utils.safe_pickle import load_file

    root = args.data_root.expanduser().resolve()
    info_path, data_path = root / args.info_file, root / args.split_dir
    for what, path, is_dir in (("--info-file", info_path, False), ("--split-dir", data_path, True)):
        if not (path.is_dir() if is_dir else path.is_file()):
            print(
                f"error: {what}: {path} does not exist; run tools/preprocess_waymo.py RAW_ROOT {root} first",
                file=sys.stderr,
            )
            return 2
    if args.num_points < 1 or args.sample_interval < 1:
        print("error: --num-points and --sample-interval must be >= 1", file=sys.stderr)
        return 2
    infos = load_file(info_path)[:: args.sample_interval]
    t0 = time.time()
    endpoints = endpoints_by_type(iter_scenes_from_infos(data_path, infos))
    points = compute_intention_points(
        endpoints, num_points=args.num_points, seed=args.seed, max_points=args.max_endpoints
    )
    out = save_intention_points(points, args.out)
    print(f"{len(infos)} scenes, endpoints per type: " + ", ".join(f"{t}={len(endpoints[t])}" for t in INTENTION_TYPES))
    for t in INTENTION_TYPES:
        pts = points[t]
        print(
            f"  {t}: x [{pts[:, 0].min():.1f}, {pts[:, 0].max():.1f}] m, y [{pts[:, 1].min():.1f}, {pts[:, 1].max():.1f}] m"
        )
    print(f"wrote {out} ({time.time() - t0:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
