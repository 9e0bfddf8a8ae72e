"""The qualitative figure: per scenario a PNG of the map, agents' history, ground-truth future and the top
predicted modes with 1-sigma ellipses every second (ellipses need pred_covs in the result).

    python tools/plot_predictions.py RESULT_PKL --scenes SCENE_PKL_DIR --out DIR [--num 4] [--modes 3]

SCENE_PKL_DIR is the split's processed folder (``processed_scenarios_<split>/sample_<id>.pkl``); a
scenario without a pickle there is drawn without the map. Writes ``DIR/<scenario_id>.png``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:  # run from a checkout without an install
    sys.path.insert(0, str(REPO_ROOT))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description="Per-scenario prediction figures from a result.pkl")
    p.add_argument("result_pkl", type=Path)
    p.add_argument("--scenes", type=Path, required=True, help="folder of the split's scenario pickles")
    p.add_argument("--out", type=Path, required=True, help="folder for the PNGs")
    p.add_argument("--num", type=int, default=4, help="scenarios to draw (default 4, the first in the file)")
    p.add_argument("--modes", type=int, default=3, help="modes per agent (default 3)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from mtr_kinematic.evaluation import load_result_file
    from mtr_kinematic.visualization.scenario import plot_result_file

    if not args.scenes.is_dir():
        raise SystemExit(f"--scenes {args.scenes} is not a folder")
    for path in plot_result_file(load_result_file(args.result_pkl), args.out, args.scenes, args.num, args.modes):
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
