#!/usr/bin/env python
"""Preprocessing throughput (scenarios per second) on synthetic WOMD shards.

Generates ``--num-scenarios`` synthetic scenarios (``mtr_kinematic.synthetic``) into
``--num-shards`` TFRecord shards under ``--work-dir``, then times ``mtr_kinematic``'s preprocessing
from scratch. With ``MTR_ROOT`` set (an upstream MTR work tree, and TensorFlow installed) it also
times upstream's ``data_preprocess.get_infos_from_protos`` on the same files with the same worker count
(in a subprocess, with protobuf 4's ``bytes`` fix applied in memory), reports both side by side and
checks that both wrote identical samples. Prints figures only; it asserts nothing about speed.

Example::

    python benchmarks/bench_preprocess.py --num-scenarios 200 --num-shards 8 --workers 2
    MTR_ROOT=/path/to/MTR python benchmarks/bench_preprocess.py
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

try:
    from mtr_kinematic.data import preprocess
except ImportError:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from mtr_kinematic.data import preprocess
from mtr_kinematic.utils.safe_pickle import load_file  # noqa: E402

_UPSTREAM = textwrap.dedent(
    """
    import os, sys, time, json
    os.environ["TF_CPP_MIN_LOG_LEVEL"] = "2"
    t_import = time.perf_counter()
    sys.path.insert(0, sys.argv[1])
    import data_preprocess
    data_preprocess.bytearray = bytes  # protobuf >= 4 needs bytes
    t0 = time.perf_counter()
    infos = data_preprocess.get_infos_from_protos(sys.argv[2], output_path=sys.argv[3], num_workers=int(sys.argv[4]))
    t1 = time.perf_counter()
    print(json.dumps({"seconds": t1 - t0, "import_seconds": t0 - t_import, "scenarios": len(infos)}))
    """
)


def _load(path: Path):
    return load_file(path)


def _same(a, b) -> bool:
    import numpy as np

    if type(a) is not type(b):
        return False
    if isinstance(a, dict):
        return list(a) == list(b) and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
    return a == b


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--num-scenarios", type=int, default=200)
    parser.add_argument("--num-shards", type=int, default=8)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--work-dir", type=Path, default=Path(tempfile.gettempdir()) / "mtr_kinematic_bench_preprocess")
    parser.add_argument("--repeat", type=int, default=1, help="timed runs of our tool (best is reported)")
    parser.add_argument(
        "--preset",
        default="simple",
        help="synthetic preset (default simple: upstream's data_preprocess.py rejects the driveways of "
        "the womd preset, so the comparison needs simple scenes)",
    )
    args = parser.parse_args()

    from mtr_kinematic.synthetic import write_synthetic_shards

    raw = args.work_dir / f"raw_{args.preset}_n{args.num_scenarios}_s{args.num_shards}_seed{args.seed}" / "training"
    if not raw.is_dir() or len(preprocess.list_sources(raw)) != args.num_shards:
        t0 = time.perf_counter()
        write_synthetic_shards(
            raw,
            num_scenarios=args.num_scenarios,
            num_shards=args.num_shards,
            seed=args.seed,
            workers=args.workers,
            preset=args.preset,
        )
        print(
            f"generated {args.num_scenarios} synthetic scenarios in {args.num_shards} shards: "
            f"{time.perf_counter() - t0:.1f} s -> {raw}"
        )
    size_mb = sum(p.stat().st_size for p in preprocess.list_sources(raw)) / 1e6
    print(
        f"input: {args.num_scenarios} scenarios, {args.num_shards} shards, {size_mb:.1f} MB; workers={args.workers}; "
        f"{os.cpu_count()} CPUs visible"
    )

    ours_out = args.work_dir / "out_ours"
    best = float("inf")
    for _ in range(max(1, args.repeat)):
        shutil.rmtree(ours_out, ignore_errors=True)
        t0 = time.perf_counter()
        report = preprocess.preprocess_split(raw, ours_out, "training", workers=args.workers, progress=False)
        best = min(best, time.perf_counter() - t0)
        if report.errors:
            print("\n".join(report.errors))
            return 1
    n = report.num_scenarios
    t0 = time.perf_counter()
    resumed = preprocess.preprocess_split(raw, ours_out, "training", workers=args.workers, progress=False)
    t_resume = time.perf_counter() - t0
    rows = [("mtr_kinematic (fresh)", n, best), ("mtr_kinematic (resume, all done)", resumed.num_scenarios, t_resume)]

    mtr_root = os.environ.get("MTR_ROOT")
    if mtr_root:
        up_out = args.work_dir / "out_upstream"
        shutil.rmtree(up_out, ignore_errors=True)
        proc = subprocess.run(
            [
                sys.executable,
                "-c",
                _UPSTREAM,
                str(Path(mtr_root) / "mtr" / "datasets" / "waymo"),
                str(raw),
                str(up_out),
                str(args.workers),
            ],
            capture_output=True,
            text=True,
            env={**os.environ, "CUDA_VISIBLE_DEVICES": ""},
        )
        if proc.returncode != 0:
            print("upstream preprocessing failed:\n" + proc.stderr[-3000:])
        else:
            import json

            res = json.loads(proc.stdout.strip().splitlines()[-1])
            rows.append(("upstream data_preprocess.py", res["scenarios"], res["seconds"]))
            ours_files = sorted((ours_out / "processed_scenarios_training").glob("sample_*.pkl"))
            names = [p.name for p in ours_files]
            same_names = names == sorted(p.name for p in up_out.glob("sample_*.pkl"))
            identical = same_names and all(_same(_load(p), _load(up_out / p.name)) for p in ours_files)
            print(
                f"upstream TensorFlow import: {res['import_seconds']:.1f} s (not counted); "
                f"identical samples: {identical} ({len(names)} files)"
            )
    else:
        print("MTR_ROOT not set: upstream's preprocessing not run")

    print(f"{'tool':36s} {'scenarios':>9s} {'seconds':>8s} {'scen/s':>8s}")
    for name, count, secs in rows:
        print(f"{name:36s} {count:9d} {secs:8.2f} {count / secs:8.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
