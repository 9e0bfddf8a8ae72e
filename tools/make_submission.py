"""Waymo Motion Prediction challenge submission (tar.gz of MotionChallengeSubmission protos) from a result.pkl.

    python tools/make_submission.py RESULT_PKL --meta META.yaml --out SUBMISSION.tar.gz
                                    [--infos INFO_PKL] [--ckpt CKPT] [--shard_size 5000]

META.yaml holds the fields the server requires (cfgs/submission_meta_example.yaml); ``num_model_parameters``
is counted from --ckpt when META lacks it. --infos (the split's processed_scenarios_*_infos.pkl) makes it
refuse a submission that misses scenarios or tracks to predict, listing them. A missing, malformed or
unsafe input file ends with exit code 2 and one line on stderr naming it; the pickles are read with the
restricted unpickler (--trust_pickles to lift it for trusted files).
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
    from mtr_kinematic.utils.safe_pickle import add_trust_argument

    add_trust_argument(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from mtr_kinematic.utils.tool_errors import run_reporting_errors

    return run_reporting_errors("tools/make_submission.py", lambda: _submit(args), args.trust_pickles)


def _submit(args: argparse.Namespace) -> int:
    from mtr_kinematic.evaluation import load_meta, load_result_file, write_submission
    from mtr_kinematic.evaluation.submission import count_checkpoint_parameters, format_num_parameters, load_infos
    from mtr_kinematic.utils.tool_errors import InputFileError, about

    with about(args.meta):
        meta = load_meta(args.meta)
    num_params = None
    if args.ckpt is not None:
        with about(args.ckpt):
            count = count_checkpoint_parameters(args.ckpt)
        if "num_model_parameters" not in meta:
            num_params = count
        print(f"{args.ckpt}: {count} parameters ({format_num_parameters(count)})")
    elif "num_model_parameters" not in meta:
        raise InputFileError(
            f"{args.meta}: field 'num_model_parameters' is missing; set it there or give --ckpt to count it"
        )
    infos = None
    if args.infos is not None:
        with about(args.infos):
            infos = load_infos(args.infos)
    with about(args.result_pkl):
        pred_dicts = load_result_file(args.result_pkl)
        out = write_submission(
            pred_dicts, meta, args.out, infos=infos, num_model_parameters=num_params, shard_size=args.shard_size
        )
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
