"""Evaluation throughput and peak memory: ours (batched official op) beside upstream MTR's waymo_eval.py.

    python benchmarks/bench_evaluate.py [--num_scenarios 10000] [--batch_sizes 500 2000] [--with_covs]
                                        [--result PATH] [--keep]

Writes a synthetic result.pkl (ground truth from kinematic paths, predictions by perturbing it; see
mtr_kinematic/testing/results.py), then evaluates it in fresh subprocesses, one per
configuration, each loading the pickle first: ours (``evaluate_predictions``: official metrics plus, with
--with_covs, calibration) at each batch size, and, when MTR_ROOT names an upstream checkout, upstream's
``waymo_evaluation`` (NumPy shims for np.int/np.bool/np.object) on the same file. Prints, per
configuration, the evaluation time (after loading), scenarios per second, the peak RSS and the peak
above the RSS after loading (what the evaluation itself adds), and checks that the final numbers agree.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def child(kind: str, result: str, batch_size: int) -> None:
    """Run one evaluation in this (fresh) process and print one JSON line."""
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    from mtr_kinematic.utils.safe_pickle import load_file

    pred_dicts = load_file(result)
    if kind == "upstream":
        import importlib.util

        import numpy as np

        for name, value in (("int", int), ("bool", bool), ("object", object)):
            setattr(np, name, value)
        path = Path(os.environ["MTR_ROOT"]) / "mtr" / "datasets" / "waymo" / "waymo_eval.py"
        spec = importlib.util.spec_from_file_location("upstream_waymo_eval", path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        import tensorflow  # noqa: F401  (count the import outside the timed part, as for ours)

        run = lambda: module.waymo_evaluation(pred_dicts)  # noqa: E731
    else:
        from mtr_kinematic.evaluation import evaluate_predictions
        from mtr_kinematic.evaluation.official_metrics import _metrics_ops

        _metrics_ops()
        run = lambda: evaluate_predictions(pred_dicts, batch_size=batch_size)  # noqa: E731
    loaded = _rss_mb()
    start = time.perf_counter()
    metrics, _ = run()
    seconds = time.perf_counter() - start
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    scenes = len({o["scenario_id"] for s in pred_dicts for o in (s if isinstance(s, list) else [s])})
    print(
        json.dumps(
            {
                "kind": kind,
                "batch_size": batch_size,
                "seconds": seconds,
                "scenarios": scenes,
                "rss_after_load_mb": loaded,
                "peak_rss_mb": peak,
                "final": {k: metrics[k] for k in ("mAP", "minADE", "minFDE", "MissRate")},
            }
        )
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--num_scenarios", type=int, default=10000)
    p.add_argument("--batch_sizes", type=int, nargs="+", default=[500, 2000])
    p.add_argument("--with_covs", action="store_true", help="include pred_covs (calibration is then measured too)")
    p.add_argument("--result", type=Path, default=None, help="reuse / write the synthetic result.pkl here")
    p.add_argument("--keep", action="store_true", help="keep the synthetic result file")
    p.add_argument("--child", nargs=3, metavar=("KIND", "RESULT", "BATCH"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        child(args.child[0], args.child[1], int(args.child[2]))
        return 0

    from mtr_kinematic.testing import synthetic_result

    tmpdir = None
    path = args.result
    if path is None:
        tmpdir = tempfile.mkdtemp(prefix="bench_evaluate_")
        path = Path(tmpdir) / "result.pkl"
    if not path.is_file():
        t0 = time.perf_counter()
        data = synthetic_result(args.num_scenarios, seed=0, with_covs=args.with_covs)
        with path.open("wb") as f:
            pickle.dump(data, f, protocol=pickle.HIGHEST_PROTOCOL)
        n_obj = sum(len(s) for s in data)
        del data
        print(
            f"synthetic result: {args.num_scenarios} scenarios, {n_obj} objects, {path.stat().st_size / 2**20:.0f} MiB "
            f"({time.perf_counter() - t0:.1f} s to make)"
        )
    runs = [("ours", b) for b in args.batch_sizes]
    if os.environ.get("MTR_ROOT"):
        runs.append(("upstream", 0))
    else:
        print("MTR_ROOT not set: upstream's waymo_eval.py is not measured")
    rows = []
    for kind, batch in runs:
        out = subprocess.run(
            [sys.executable, __file__, "--child", kind, str(path), str(batch)],
            capture_output=True,
            text=True,
            env={**os.environ, "TF_CPP_MIN_LOG_LEVEL": "2"},
        )
        if out.returncode != 0:
            print(out.stderr[-3000:])
            raise SystemExit(f"{kind} (batch {batch}) failed")
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    print(f"\n{'configuration':<22} {'eval s':>8} {'scen/s':>9} {'peak RSS MiB':>13} {'above load':>11}  mAP / minADE")
    for r in rows:
        name = f"{r['kind']}" + (f" batch {r['batch_size']}" if r["kind"] == "ours" else " (one call)")
        print(
            f"{name:<22} {r['seconds']:8.1f} {r['scenarios'] / r['seconds']:9.0f} {r['peak_rss_mb']:13.0f} "
            f"{r['peak_rss_mb'] - r['rss_after_load_mb']:11.0f}  {r['final']['mAP']:.6f} / {r['final']['minADE']:.6f}"
        )
    ref = rows[-1]["final"]
    worst = max(abs(r["final"][k] - ref[k]) for r in rows for k in ref)
    print(f"max |difference| of mAP/minADE/minFDE/MissRate across configurations: {worst:.2e}")
    if tmpdir and not args.keep:
        path.unlink()
        os.rmdir(tmpdir)
    elif args.keep:
        print(f"kept {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
