"""The paper's tables (Markdown and LaTeX) from several runs' evaluation JSONs.

    python tools/make_tables.py RUN_DIR_OR_JSON... [--names N...] [--baseline NAME]
                                [--noisy RUN_DIR_OR_JSON...] [--out-md F] [--out-tex F]

Each positional argument is an ``eval_metrics.json`` (tools/evaluate.py, tools/test.py) or a run folder
(its newest ``eval_metrics.json``). Tables: absolute metrics; with --baseline, the % change of every
other method per class (avg, vehicle, pedestrian, cyclist); with --noisy (one perturbed evaluation per
positional argument, same order), the noise-degradation table; the calibration table when any run has
calibration. Prints the Markdown; --out-md / --out-tex write the files.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:  # run from a checkout without an install
    sys.path.insert(0, str(REPO_ROOT))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description="Paper tables from evaluation JSONs")
    p.add_argument("runs", nargs="+", type=Path, help="eval_metrics.json files or run folders")
    p.add_argument(
        "--names", nargs="+", default=None, help="method names, one per run (default: from the JSON or path)"
    )
    p.add_argument("--baseline", default=None, help="method name to compare against (percentage-change table)")
    p.add_argument(
        "--noisy",
        nargs="+",
        type=Path,
        default=None,
        help="perturbed-input evaluations, one per run in the same order (noise-degradation table)",
    )
    p.add_argument("--out-md", type=Path, default=None, help="Markdown file to write")
    p.add_argument("--out-tex", type=Path, default=None, help="LaTeX file to write")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from mtr_kinematic.evaluation import tables

    if args.names is not None and len(args.names) != len(args.runs):
        raise SystemExit(f"--names: {len(args.names)} names for {len(args.runs)} runs")
    names = args.names or [None] * len(args.runs)
    entries = [tables.load_entry(p, n) for p, n in zip(args.runs, names)]
    out = [tables.absolute_table(entries)]
    if args.baseline:
        out.append(tables.change_table(entries, args.baseline))
    if args.noisy:
        noisy = [tables.load_entry(p, e.name) for p, e in zip(args.noisy, entries)]
        out.append(tables.noise_table(entries, noisy))
    if any(e.calibration("nll_mixture") is not None for e in entries):
        out.append(tables.calibration_table(entries))
    md = "\n".join(t.to_markdown() for t in out)
    print(md)
    if args.out_md:
        args.out_md.parent.mkdir(parents=True, exist_ok=True)
        args.out_md.write_text(md)
        print(f"wrote {args.out_md}")
    if args.out_tex:
        args.out_tex.parent.mkdir(parents=True, exist_ok=True)
        args.out_tex.write_text("\n".join(t.to_latex() for t in out))
        print(f"wrote {args.out_tex}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
