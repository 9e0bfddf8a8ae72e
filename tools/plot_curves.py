"""The training-curve figure: eval minADE / mAP and the training loss of several runs from their tensorboard logs.

    python tools/plot_curves.py RUN_DIR... --out PNG [--names N...] [--eval_keys eval/minADE eval/mAP]
                                [--train_key train/loss] [--iters_per_epoch N]

Reads every tensorboard event file under each RUN_DIR (``tensorboard/``, ``eval/**/tensorboard_val/``).
Eval scalars are logged per epoch; --iters_per_epoch puts them on the loss's iteration axis.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:  # run from a checkout without an install
    sys.path.insert(0, str(REPO_ROOT))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description="Training curves of several runs")
    p.add_argument("runs", nargs="+", type=Path, help="run folders (output/<group>/<tag>/<extra_tag>)")
    p.add_argument("--out", type=Path, required=True, help="PNG to write")
    p.add_argument("--names", nargs="+", default=None, help="legend names, one per run (default: folder names)")
    p.add_argument("--eval_keys", nargs="+", default=["eval/minADE", "eval/mAP"])
    p.add_argument("--train_key", default="train/loss")
    p.add_argument("--iters_per_epoch", type=int, default=None, help="convert eval epochs to iterations")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from mtr_kinematic.visualization.curves import plot_training_curves

    out = plot_training_curves(
        args.runs,
        args.out,
        names=args.names,
        eval_keys=args.eval_keys,
        train_key=args.train_key,
        iters_per_epoch=args.iters_per_epoch,
    )
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
