"""Official Waymo motion metrics and uncertainty calibration of a result.pkl (ours, upstream MTR's or a fork's).

    python tools/evaluate.py RESULT_PKL [--out JSON] [--num_modes_for_eval 6] [--eval_second 8]
                             [--batch_size 2000] [--name NAME] [--input_noise VALUE]

Prints upstream's table, the ``mAP: / minADE: / minFDE: / MissRate:`` lines and the calibration, and
writes the evaluation JSON (default: ``eval_metrics.json`` beside RESULT_PKL; schema in
mtr_kinematic/evaluation/report.py), which tools/make_tables.py reads. A missing, malformed or unsafe
RESULT_PKL (or an unwritable JSON) ends with exit code 2 and one line on stderr naming the file and the
field; result.pkl is read with the restricted unpickler (--trust_pickles to lift it for a trusted file).
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:  # run from a checkout without an install
    sys.path.insert(0, str(REPO_ROOT))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description="Waymo motion metrics + calibration of a result.pkl")
    p.add_argument("result_pkl", type=Path, help="result.pkl (list over scenes of lists of prediction dicts)")
    p.add_argument(
        "--out", type=Path, default=None, help="evaluation JSON to write (default: eval_metrics.json beside RESULT_PKL)"
    )
    p.add_argument("--num_modes_for_eval", type=int, default=6, help="modes per object evaluated (default: 6)")
    p.add_argument("--eval_second", type=int, default=8, choices=[3, 5, 8], help="horizon in seconds (default: 8)")
    p.add_argument(
        "--batch_size", type=int, default=2000, help="scenarios per metrics-op call (memory bound; default 2000)"
    )
    p.add_argument("--name", default=None, help="method name for the tables (default: derived from the path)")
    p.add_argument(
        "--input_noise",
        default=None,
        help="DATA_CONFIG.INPUT_NOISE the predictions were made with (recorded for the noise table)",
    )
    from mtr_kinematic.utils.safe_pickle import add_trust_argument

    add_trust_argument(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from mtr_kinematic.utils.tool_errors import run_reporting_errors

    return run_reporting_errors("tools/evaluate.py", lambda: _evaluate(args), args.trust_pickles)


def _evaluate(args: argparse.Namespace) -> int:
    from mtr_kinematic.evaluation import evaluate_predictions, load_result_file, write_eval_json
    from mtr_kinematic.utils.tool_errors import about

    with about(args.result_pkl):
        pred_dicts = load_result_file(args.result_pkl)
        result, text = evaluate_predictions(
            pred_dicts,
            num_modes_for_eval=args.num_modes_for_eval,
            eval_second=args.eval_second,
            batch_size=args.batch_size,
        )
    print(text)
    noise = args.input_noise
    if noise is not None:
        try:
            noise = ast.literal_eval(noise)
        except (ValueError, SyntaxError):
            pass
    out = args.out or args.result_pkl.with_name("eval_metrics.json")
    write_eval_json(
        out,
        result,
        name=args.name,
        result_pkl=args.result_pkl.resolve(),
        eval_second=args.eval_second,
        num_modes_for_eval=args.num_modes_for_eval,
        input_noise=noise,
    )
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
