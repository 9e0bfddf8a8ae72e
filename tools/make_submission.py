"""Waymo Motion Prediction challenge submission (tar.gz of MotionChallengeSubmission protos) from a result.pkl.

    python tools/make_submission.py RESULT_PKL --meta META.yaml --out SUBMISSION.tar.gz
                                    [--infos INFO_PKL] [--ckpt CKPT] [--shard_size 5000]

META.yaml holds the fields the server requires (cfgs/submission_meta_example.yaml); ``num_model_parameters``
is counted from --ckpt when META lacks it. --infos (the split's processed_scenarios_*_infos.pkl) makes it
refuse a submission that misses scenarios or tracks to predict, listing them.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:  # run from a checkout without an install
    sys.path.insert(0, str(REPO_ROOT))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description="Write a WOMD motion-prediction challenge submission from a result.pkl")
    p.add_argument("result_pkl", type=Path)
    p.add_argument("--meta", type=Path, required=True, help="META YAML (see cfgs/submission_meta_example.yaml)")
    p.add_argument("--out", type=Path, required=True, help="SUBMISSION.tar.gz to write")
    p.add_argument("--infos", type=Path, default=None, help="the split's info pkl: refuse missing scenarios / tracks")
    p.add_argument("--ckpt", type=Path, default=None, help="checkpoint to count num_model_parameters from")
    p.add_argument("--shard_size", type=int, default=5000, help="scenarios per serialized shard (default 5000)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from mtr_kinematic.evaluation import load_meta, load_result_file, write_submission
    from mtr_kinematic.evaluation.submission import count_checkpoint_parameters, format_num_parameters

    meta = load_meta(args.meta)
    num_params = None
    if args.ckpt is not None:
        count = count_checkpoint_parameters(args.ckpt)
        if "num_model_parameters" not in meta:
            num_params = count
        print(f"{args.ckpt}: {count} parameters ({format_num_parameters(count)})")
    out = write_submission(load_result_file(args.result_pkl), meta, args.out, infos=args.infos,
                           num_model_parameters=num_params, shard_size=args.shard_size)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
