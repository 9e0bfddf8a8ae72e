#!/usr/bin/env python
"""Reproduce the paper's experiments: every (method x data fraction x seed) run, evaluated clean and with
N(0, 1 m^2) input noise under three readings (world frame, clean frame, consistent velocities), at the last
and at the best epoch, then the tables with the verdicts and how many seeds agree, the training curves and
one JSON of every number.

    python tools/reproduce.py --suite paper --out output/study_paper --gpus 8     # WOMD, on a GPU box
    python tools/reproduce.py --suite cpu --out output/study_cpu                   # the CPU miniature (2 cores)
    python tools/reproduce.py --suite converged --out output/study_converged       # trained to convergence
    python tools/reproduce.py --suite smoke --out /tmp/smoke                       # CI-sized

Resumable: finished runs and evaluations are skipped, an interrupted run resumes from its checkpoints;
a failed run is reported at the end and does not stop the others. See mtr_kinematic/study/ (runner.py, records.py).

Records (--records DIR; --suite converged: docs/results/converged/ unless given, the other suites none): each
finished run writes DIR/<run name>.json (its settings, per-epoch validation metrics, every evaluation's metrics,
per type, calibration; no weights), and constant velocity, fitted on the suite's training split, writes
DIR/constant_velocity.json. A run with a record in DIR is skipped, even without its run folder, so a suite can be
finished on several machines; the tables, curves and results.json are rebuilt from the records, with constant
velocity as a row. A record written with other settings than the suite's stops the command (exit code 2) with
the file and the fields that differ.

Scene figures (--scenes ID [ID ...]): trains nothing; draws those validation scenes for constant velocity and each
of --methods (default base f2; the 100pct run of the first --seeds, last epoch, clean inputs) side by side into
OUT/scenes/<id>.png, from the finished runs' folders under OUT:

    python tools/reproduce.py --suite converged --out output/study_converged --scenes 8cd55fb21ab3a8e4
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:  # run from a checkout without an install
    sys.path.insert(0, str(REPO_ROOT))


def build_parser() -> argparse.ArgumentParser:
    from mtr_kinematic.study import ALL_METHODS, SUITES

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", required=True, choices=SUITES)
    p.add_argument("--out", type=Path, required=True, help="folder for the runs, logs, tables and results.json")
    p.add_argument("--gpus", type=int, default=0, help="processes per run through tools/dist_train.sh (0/1: one)")
    p.add_argument(
        "--methods",
        nargs="+",
        default=None,
        choices=ALL_METHODS,
        help="default: the suite's (paper: the 7 methods; cpu: those and, at 100pct, f2_ekf f3_ekf f4_ekf "
        "f1_residual f3_residual mixed; smoke: base f3)",
    )
    p.add_argument("--seeds", nargs="+", type=int, default=None, help="default: the suite's")
    p.add_argument(
        "--jobs",
        type=int,
        default=None,
        help="runs at a time, the CPU cores split between them (default: cpu suite 2, others 1)",
    )
    p.add_argument(
        "--records",
        type=Path,
        default=None,
        metavar="DIR",
        help="folder of the per-run records (and constant_velocity.json): runs recorded there are skipped "
        "and the tables are built from the records (default: --suite converged "
        "docs/results/converged/, the other suites none)",
    )
    p.add_argument(
        "--tables-only",
        action="store_true",
        help="rebuild the tables, curves and results.json from the records alone and exit; trains nothing "
        "(the runs without a record are left out)",
    )
    p.add_argument(
        "--scenes",
        nargs="+",
        default=None,
        metavar="ID",
        help="draw these validation scenes from the finished runs (constant velocity and --methods, "
        "default base f2) into OUT/scenes/ and exit; trains nothing",
    )
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.jobs is not None and args.jobs < 1:
        parser.error(f"--jobs must be >= 1, got {args.jobs}")
    if args.jobs is not None and args.jobs > 1 and args.gpus > 1:
        parser.error(f"--jobs {args.jobs} with --gpus {args.gpus}: each run already uses all the GPUs; use --jobs 1")
    from mtr_kinematic.study import RecordError, build_suite, recorded_only, records_folder, run_suite, scene_figures

    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    records = records_folder(args.suite, args.records)
    if args.scenes:
        methods = args.methods or ["base", "f2"]
        seed = (args.seeds or [0])[0]
        suite = build_suite(args.suite, out, gpus=args.gpus, methods=methods, seeds=[seed])
        try:
            paths = scene_figures(suite, out, args.scenes, methods, seed=seed, records=records)
        except (ValueError, FileNotFoundError) as err:
            print(f"reproduce: {err}", file=sys.stderr)
            return 2
        for path in paths:
            print(f"wrote {path}")
        return 0
    suite = build_suite(args.suite, out, gpus=args.gpus, methods=args.methods, seeds=args.seeds)
    if args.tables_only and records is None:
        parser.error(
            f"--tables-only builds the tables from records: give --records DIR (--suite {args.suite} has none)"
        )
    try:
        if args.tables_only:
            suite = recorded_only(suite, out, records.resolve())
        results = run_suite(suite, out, jobs=args.jobs, records=None if records is None else records.resolve())
    except RecordError as err:
        print(f"reproduce: {err}", file=sys.stderr)
        return 2
    failed = [k for k, v in results["runs"].items() if v["status"] != "ok"]
    baseline = results.get("constant_velocity", {}).get("status", "ok")
    return 1 if failed or baseline != "ok" else 0


if __name__ == "__main__":
    sys.exit(main())
