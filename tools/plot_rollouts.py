"""Rollout plot: a PNG of the F1-F4 kinematic rollouts with 1-sigma / 2-sigma ellipses every second.

    python tools/plot_rollouts.py [--out PATH] [--variance paper|independent|ekf]

Default output: ``output/rollouts/rollout_demo.png`` under the repository root (from any working directory).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:  # run from a checkout without an install
    sys.path.insert(0, str(REPO_ROOT))

DEFAULT_OUT = REPO_ROOT / "output" / "rollouts" / "rollout_demo.png"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description="Rollout demo: F1-F4 mean trajectories with uncertainty ellipses.")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"PNG to write (default: {DEFAULT_OUT})")
    p.add_argument(
        "--variance",
        default="ekf",
        choices=["paper", "independent", "ekf"],
        help="variance mode of the filled ellipses (default: ekf)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from mtr_kinematic.visualization.rollout_demo import run_rollout_demo

    out = run_rollout_demo(args.out, variance=args.variance)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
