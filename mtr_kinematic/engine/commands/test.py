"""``tools/test.py``: upstream MTR's evaluation flags and output layout on this package's engine.

Writes ``<output_root>/<EXP_GROUP_PATH>/<TAG>/<extra_tag>/eval/epoch_<N>/<eval_tag>/{log_eval_<time>.txt,
result.pkl,eval_metrics.json}`` (with ``--submission`` also ``submission.tar.gz``), with ``--eval_all``
``eval/eval_all_default/<eval_tag>/...``. Exit codes: :mod:`~mtr_kinematic.engine.commands.runner`'s.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, Dict, Optional, Sequence

from torch import nn

from mtr_kinematic.engine import checkpoint as ck
from mtr_kinematic.engine.backend import build_model
from mtr_kinematic.engine.commands.common import (
    UserError,
    add_common_args,
    amp_tools,
    check_choices,
    dist_timeout,
    load_cfg,
    log_args,
    maybe_tune_allocator,
    per_process_batch,
    record_meta,
    run_output_dir,
    run_stamp,
    seed_everything,
    worker_count,
)
from mtr_kinematic.engine.commands.runner import run_command
from mtr_kinematic.engine.data import build_eval_loader
from mtr_kinematic.engine.distributed import init_distributed, shutdown
from mtr_kinematic.engine.eval_loop import EvalResult, default_evaluator, eval_one_epoch, repeat_eval_ckpt
from mtr_kinematic.engine.logging_utils import create_logger
from mtr_kinematic.engine.preflight import check_inputs
from mtr_kinematic.evaluation.predictions import load_result_file
from mtr_kinematic.evaluation.submission import load_meta, write_submission

__all__ = ["build_test_parser", "test_main"]


def build_test_parser() -> argparse.ArgumentParser:
    """``tools/test.py``'s flags: upstream's plus ``--submission`` and ours."""
    p = argparse.ArgumentParser(prog="tools/test.py", description="Evaluate MTR / kinematic heads (upstream's flags).")
    add_common_args(p, workers=4)
    p.set_defaults(max_waiting_mins=30)
    p.add_argument("--eval_tag", type=str, default="default")
    p.add_argument("--eval_all", action="store_true", default=False, help="evaluate every checkpoint in --ckpt_dir")
    p.add_argument("--ckpt_dir", type=str, default=None)
    p.add_argument(
        "--submission",
        type=str,
        default=None,
        metavar="META.yaml",
        help="also write a Waymo MotionChallengeSubmission tar.gz next to result.pkl",
    )
    p.add_argument("--set", dest="set_cfgs", default=None, nargs=argparse.REMAINDER, help="KEY VALUE ... (last)")
    return p


def test_main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of ``tools/test.py``; returns the exit code."""
    return run_command(_test, build_test_parser(), argv)


def _test(args: argparse.Namespace) -> int:
    """Evaluate ``--ckpt`` (or, with ``--eval_all``, every checkpoint of the run as it appears); returns 0."""
    check_choices(args)
    cfg = load_cfg(args)
    if not args.eval_all and args.ckpt is None:
        raise UserError("give --ckpt CHECKPOINT (or --eval_all to evaluate every checkpoint of the run)")
    if args.ckpt is not None and not Path(args.ckpt).is_file():
        raise UserError(f"--ckpt {args.ckpt} does not exist")
    meta = _submission_meta(args)
    check_inputs(cfg, ["test"])
    info = init_distributed(args.launcher, args.tcp_port, args.local_rank, args.device, dist_timeout(args))
    every_rank_done = False  # set on the paths every rank takes: the process group is then left at a barrier
    try:
        cfg.LOCAL_RANK = info.rank
        maybe_tune_allocator(args, info)
        batch_size = per_process_batch(args, cfg, info.world_size)
        output_dir = run_output_dir(cfg, args)
        eval_dir = _eval_dir(args, output_dir)
        if info.is_main:
            eval_dir.mkdir(parents=True, exist_ok=True)
        logger = create_logger(eval_dir / f"log_eval_{run_stamp()}.txt", rank=info.rank)
        log_args(logger, args, cfg)
        seed_everything(666 if args.fix_random_seed else 1024)
        workers = worker_count(args.workers, logger)
        test_set, test_loader = build_eval_loader(cfg.DATA_CONFIG, batch_size, info, workers, logger)
        model = build_model(cfg.MODEL, args.backend)
        model.to(info.device)
        autocast, _ = amp_tools(args.amp, info.device)
        evaluator = default_evaluator()
        if args.eval_all:
            ckpt_dir = Path(args.ckpt_dir) if args.ckpt_dir else output_dir / "ckpt"
            repeat_eval_ckpt(
                model,
                test_loader,
                test_set,
                info,
                eval_dir,
                ckpt_dir,
                start_epoch=args.start_epoch,
                max_waiting_mins=args.max_waiting_mins,
                logger=logger,
                evaluator=evaluator,
                autocast=autocast,
                record_meta=record_meta(cfg, args),
            )
            every_rank_done = True
            return 0
        ckpt = ck.read_checkpoint(args.ckpt)
        ck.load_model_state(model, ckpt["model_state"], args.ckpt)
        logger.info(
            "*************** LOAD MODEL (epoch=%s, iter=%s) for EVALUATION *****************",
            ckpt.get("epoch"),
            ckpt.get("it"),
        )
        result = eval_one_epoch(
            model,
            test_loader,
            test_set,
            info,
            eval_dir,
            ck.epoch_id_from_path(args.ckpt),
            logger,
            evaluator,
            autocast=autocast,
            record_meta=record_meta(cfg, args),
        )
        if result.write_error is not None:
            raise UserError(result.write_error)
        if info.is_main and args.submission is not None:
            _write_submission(result, meta, model, test_set, eval_dir, logger)
        every_rank_done = True
        return 0
    finally:
        shutdown(info, synchronize=every_rank_done)


def _submission_meta(args: argparse.Namespace) -> Optional[Dict[str, Any]]:
    """``--submission``'s META yaml, loaded and checked (None without the flag)."""
    if args.submission is None:
        return None
    if not Path(args.submission).is_file():
        raise UserError(
            f"--submission {args.submission} does not exist (a META yaml, see cfgs/submission_meta_example.yaml)"
        )
    try:
        return load_meta(args.submission)
    except (ValueError, KeyError, TypeError) as err:
        raise UserError(f"--submission {args.submission}: {err}") from err


def _eval_dir(args: argparse.Namespace, output_dir: Path) -> Path:
    """``eval/epoch_<N>/<eval_tag>`` (``eval/eval_all_default/<eval_tag>`` with ``--eval_all``) under the run."""
    if args.eval_all:
        eval_dir = output_dir / "eval" / "eval_all_default"
    else:
        eval_dir = output_dir / "eval" / f"epoch_{ck.epoch_id_from_path(args.ckpt)}"
    if args.eval_tag is not None:
        eval_dir = eval_dir / args.eval_tag
    return eval_dir


def _write_submission(
    result: EvalResult, meta: Dict[str, Any], model: nn.Module, test_set: Any, eval_dir: Path, logger: Any
) -> None:
    """``submission.tar.gz`` in ``eval_dir`` from the evaluation's ``result.pkl`` (on the main process)."""
    pred_dicts = load_result_file(result.result_path)
    # the split's whole info file: scenes left out by SAMPLE_INTERVAL or INFO_FILTER_DICT count as missing
    count = None if meta.get("num_model_parameters") else sum(p.numel() for p in model.parameters())
    try:
        out = write_submission(
            pred_dicts,
            meta,
            eval_dir / "submission.tar.gz",
            infos=getattr(test_set, "info_path", None),
            num_model_parameters=count,
        )
    except ValueError as err:
        raise UserError(f"submission not written: {err}") from err
    logger.info("submission written to %s", out)
