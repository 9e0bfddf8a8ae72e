"""``tools/train.py``: upstream MTR's training flags and output layout on this package's engine.

Output goes to ``<output_root>/<EXP_GROUP_PATH>/<TAG>/<extra_tag>/`` (see :mod:`~mtr_kinematic.engine.commands`):
``<TAG>.yaml`` (the copied config) and ``config_merged.yaml`` (bases and ``--set`` applied),
``log_train_<time>.txt``, ``tensorboard/``, ``ckpt/{checkpoint_epoch_N,latest_model,best_model}.pth``,
``eval/eval_with_train/{result.pkl,eval_metrics.json,best_eval_record.txt}`` and, after the last epoch,
``eval/eval_with_train/{eval_list_val.txt,tensorboard_val/,epoch_N/}``.

A run resumes from ``--ckpt`` or the run's newest checkpoint; ``SIGTERM`` / ``SIGUSR1`` stop it after the
current iteration with a checkpoint (exit code 75, :mod:`~mtr_kinematic.engine.preemption`); the other exit
codes are :mod:`~mtr_kinematic.engine.commands.runner`'s.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import random
import shutil
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import torch
import yaml
from torch import nn

from mtr_kinematic.backbone import acceleration
from mtr_kinematic.config import BASE_KEY, config_to_yaml
from mtr_kinematic.engine import checkpoint as ck
from mtr_kinematic.engine.backend import build_model
from mtr_kinematic.engine.commands.common import (
    UserError,
    add_common_args,
    amp_tools,
    check_choices,
    config_path,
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
from mtr_kinematic.engine.data import build_eval_loader, build_train_loader
from mtr_kinematic.engine.distributed import DistInfo, init_distributed, shutdown
from mtr_kinematic.engine.eval_loop import default_evaluator, eval_one_epoch, repeat_eval_ckpt
from mtr_kinematic.engine.logging_utils import create_logger
from mtr_kinematic.engine.optimization import build_optimizer, build_scheduler
from mtr_kinematic.engine.preemption import PREEMPTED_EXIT_CODE, PreemptionWatch, restart_count
from mtr_kinematic.engine.preflight import check_inputs
from mtr_kinematic.engine.step_guard import max_nonfinite_steps
from mtr_kinematic.engine.sync_bn import convert_sync_batchnorm
from mtr_kinematic.engine.train_loop import (
    TrainSettings,
    TrainState,
    iterations_per_epoch,
    resume_counters,
    train_model,
)

__all__ = ["build_train_parser", "train_main"]

Hook = Optional[Callable[[TrainState], None]]


def build_train_parser() -> argparse.ArgumentParser:
    """``tools/train.py``'s flags: upstream's (same names, defaults, semantics) plus ours."""
    p = argparse.ArgumentParser(prog="tools/train.py", description="Train MTR / kinematic heads (upstream's flags).")
    add_common_args(p, workers=8)
    p.add_argument("--epochs", type=int, default=None, help="default OPTIMIZATION.NUM_EPOCHS")
    p.add_argument("--pretrained_model", type=str, default=None, help="weights to start from (matching entries)")
    p.add_argument("--without_sync_bn", action="store_true", default=False)
    p.add_argument("--ckpt_save_interval", type=int, default=2)
    p.add_argument("--max_ckpt_save_num", type=int, default=5)
    p.add_argument("--merge_all_iters_to_one_epoch", action="store_true", default=False)
    p.add_argument("--not_eval_with_train", action="store_true", default=False)
    p.add_argument("--logger_iter_interval", type=int, default=50)
    p.add_argument("--ckpt_save_time_interval", type=int, default=300, help="seconds between latest_model.pth saves")
    p.add_argument("--add_worker_init_fn", action="store_true", default=False)
    p.add_argument(
        "--compile", action="store_true", default=False, help="torch.compile the model (or OPTIMIZATION.COMPILE)"
    )
    p.add_argument(
        "--max_iters",
        type=int,
        default=None,
        help="stop after this many iterations in total (saves latest_model.pth); default: all epochs",
    )
    p.add_argument(
        "--max_minutes",
        type=float,
        default=None,
        help="time budget: the epoch that ends after this many minutes becomes the last (saved, evaluated)",
    )
    p.add_argument(
        "--sync_check_interval",
        type=int,
        default=0,
        help="every N iterations check that all ranks hold identical parameters (debugging; 0: off)",
    )
    p.add_argument("--seed", type=int, default=None, help="run seed (default: 666 with --fix_random_seed, else random)")
    p.add_argument("--set", dest="set_cfgs", default=None, nargs=argparse.REMAINDER, help="KEY VALUE ... (last)")
    return p


def train_main(argv: Optional[Sequence[str]] = None, hook: Hook = None) -> int:
    """Entry point of ``tools/train.py``; returns the exit code. ``hook(state)`` runs after every iteration."""
    return run_command(lambda a: _train(a, hook), build_train_parser(), argv)


# ------------------------------------------------------------------------------------------------- the run
def _train(args: argparse.Namespace, hook: Hook = None) -> int:
    with PreemptionWatch() as watch:  # from the start: a signal during set-up stops after the first iteration
        return _train_watched(args, watch, hook)


def _train_watched(args: argparse.Namespace, watch: PreemptionWatch, hook: Hook = None) -> int:
    """One training run (``tools/train.py``) under ``watch``: checks, set-up, resume, the loop, the final evaluation.

    Returns the exit code: 0, or ``PREEMPTED_EXIT_CODE`` after a stop by signal (a checkpoint was written).
    """
    cfg, max_nonfinite = _checked_train_inputs(args)
    info = init_distributed(args.launcher, args.tcp_port, args.local_rank, args.device, dist_timeout(args))
    every_rank_done = False  # set on the paths every rank takes: the process group is then left at a barrier
    try:
        cfg.LOCAL_RANK = info.rank
        maybe_tune_allocator(args, info)
        run = _open_train_run(args, cfg, info)
        resume_path: Optional[Path] = Path(args.ckpt) if args.ckpt else None
        candidates = _resume_candidates(run.ckpt_dir, resume_path, run.logger)
        seed_everything(run.seed)
        model, optimizer = _build_model_and_optimizer(args, cfg, info, run.logger)
        start, resumed = _resume(run, model, optimizer, candidates, resume_path)
        train_loader, sampler, iters, schedule, state = _train_data_and_schedule(run, optimizer, start)
        net, autocast, scaler = _training_net(run, model, state, resumed)
        evaluator, test_set, test_loader, evaluate, evaluated = _eval_with_train(run, model, autocast)
        settings = _train_settings(args, cfg, run.epochs, max_nonfinite)
        run.logger.info(
            "**********************Start training %s/%s(%s)**********************",
            cfg.EXP_GROUP_PATH,
            cfg.TAG,
            args.extra_tag,
        )
        train_model(
            net,
            optimizer,
            train_loader,
            sampler,
            schedule,
            state,
            settings,
            info,
            run.ckpt_dir,
            iters,
            run.tb_log,
            run.logger,
            evaluate if test_loader is not None else None,
            run.eval_dir,
            autocast,
            scaler,
            hook,
            preempt=lambda: watch.requested,
        )
        if state.preempted:
            every_rank_done = True
            return _report_preempted(run, watch, state)
        run.logger.info(
            "**********************End training %s/%s(%s)**********************",
            cfg.EXP_GROUP_PATH,
            cfg.TAG,
            args.extra_tag,
        )
        epochs = settings.total_epochs  # a time budget may have shortened the run
        if test_loader is not None and state.epoch >= epochs:
            _final_evaluation(run, model, test_loader, test_set, evaluator, evaluated, epochs, autocast)
        if run.tb_log is not None:
            run.tb_log.close()
        run.logger.info("outputs: %s", run.output_dir)
        every_rank_done = True
        return 0
    finally:
        shutdown(info, synchronize=every_rank_done)


@dataclasses.dataclass
class _TrainRun:
    """What every step of a training run reads: its inputs, its folders, its logger and its seed."""

    args: argparse.Namespace
    cfg: Any
    info: DistInfo
    batch_size: int  # per process
    epochs: int
    output_dir: Path
    ckpt_dir: Path
    eval_dir: Path
    logger: Any
    tb_log: Any  # tensorboardX SummaryWriter on the main process, else None
    workers: int
    seed: int  # the run's seed; a resumed checkpoint's seed replaces it


# ------------------------------------------------------------------------------------------------- set-up
def _checked_train_inputs(args: argparse.Namespace) -> Tuple[Any, int]:
    """``(cfg, max_nonfinite_steps)`` after the checks that need no process group: flags, config, files, inputs.

    Raises:
        UserError: a bad flag or config value, a missing ``--ckpt`` / ``--pretrained_model``, missing inputs.
    """
    check_choices(args)
    cfg = load_cfg(args)
    if args.ckpt is not None and not Path(args.ckpt).is_file():
        raise UserError(f"--ckpt {args.ckpt} does not exist")
    if args.pretrained_model is not None and not Path(args.pretrained_model).is_file():
        raise UserError(f"--pretrained_model {args.pretrained_model} does not exist")
    check_inputs(cfg, ["train"] if args.not_eval_with_train else ["train", "test"])
    try:
        max_nonfinite = max_nonfinite_steps(cfg.OPTIMIZATION)
    except ValueError as err:
        raise UserError(str(err)) from err
    return cfg, max_nonfinite


def _seed(args: argparse.Namespace) -> int:
    """The run's seed: ``--seed``, else 666 with ``--fix_random_seed``, else a random one."""
    if args.seed is not None:
        return int(args.seed)
    if args.fix_random_seed:
        return 666
    return random.SystemRandom().randrange(2**31)


def _open_train_run(args: argparse.Namespace, cfg: Any, info: DistInfo) -> _TrainRun:
    """The run's folders (made on the main process), its log file, config copies and TensorBoard writer."""
    batch_size = per_process_batch(args, cfg, info.world_size)
    epochs = cfg.OPTIMIZATION.NUM_EPOCHS if args.epochs is None else args.epochs
    output_dir = run_output_dir(cfg, args)
    ckpt_dir = output_dir / "ckpt"
    eval_dir = output_dir / "eval" / "eval_with_train"
    if info.is_main:
        for d in (ckpt_dir, eval_dir):
            d.mkdir(parents=True, exist_ok=True)
    logger = create_logger(output_dir / f"log_train_{run_stamp()}.txt", rank=info.rank)
    log_args(logger, args, cfg)
    logger.info(
        "processes: %d (backend %s, device %s), batch %d per process, total batch %d",
        info.world_size,
        info.backend or "none",
        info.device,
        batch_size,
        batch_size * info.world_size,
    )
    if info.is_main:
        _write_config_copies(cfg, args, output_dir)
    tb_log = None
    if info.is_main:
        # lazy: tensorboardX (the [train] extra, with protobuf) only on the process that writes the event files
        from tensorboardX import SummaryWriter

        tb_log = SummaryWriter(log_dir=str(output_dir / "tensorboard"))
    workers = worker_count(args.workers, logger)
    return _TrainRun(
        args, cfg, info, batch_size, epochs, output_dir, ckpt_dir, eval_dir, logger, tb_log, workers, _seed(args)
    )


def _write_config_copies(cfg: Any, args: argparse.Namespace, output_dir: Path) -> None:
    """``<TAG>.yaml`` (the config file as given) and ``config_merged.yaml`` (bases and ``--set`` applied)."""
    shutil.copy2(config_path(args.cfg_file), output_dir / Path(args.cfg_file).name)

    def strip(node: Any) -> Any:
        if isinstance(node, dict):
            return {k: strip(v) for k, v in node.items() if k != BASE_KEY}
        return node

    merged = strip(yaml.safe_load(config_to_yaml(cfg)))
    (output_dir / "config_merged.yaml").write_text(yaml.safe_dump(merged, sort_keys=False))


def _build_model_and_optimizer(
    args: argparse.Namespace, cfg: Any, info: DistInfo, logger: Any
) -> Tuple[nn.Module, torch.optim.Optimizer]:
    """``(model, optimizer)``: the model on its device (SyncBatchNorm under a launcher unless
    ``--without_sync_bn``), the optimizer, and ``--pretrained_model``'s weights loaded."""
    model = build_model(cfg.MODEL, args.backend)
    if not args.without_sync_bn and args.launcher != "none":
        model = convert_sync_batchnorm(model, info.device)
    model.to(info.device)
    try:
        optimizer = build_optimizer(model, cfg.OPTIMIZATION)
    except ValueError as err:
        raise UserError(str(err)) from err
    if args.pretrained_model is not None:
        ck.load_params_from_file(model, args.pretrained_model, logger)
    return model, optimizer


# ------------------------------------------------------------------------------------------------- resume
def _resume_candidates(ckpt_dir: Path, given: Optional[Path], logger: Any) -> List[Path]:
    """Checkpoints to resume from, in order: ``--ckpt`` when given, else the run's newest; a restarted or
    requeued job (torchrun, Slurm) takes the run's newest before ``--ckpt``, which only seeds the first start."""
    own = ck.list_resume_candidates(ckpt_dir)
    restarts = restart_count()
    if restarts:
        logger.info("restart %d of this job: resuming from the newest checkpoint of %s", restarts, ckpt_dir)
    if given is None:
        return own
    return (own + [given]) if restarts and own else [given]


def _resume(
    run: _TrainRun,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    candidates: List[Path],
    resume_path: Optional[Path],
) -> Tuple[Tuple[int, int], Dict[str, Any]]:
    """Load the first candidate checkpoint that loads (model, optimizer; its seed replaces ``run.seed``).

    Returns ``((accumulated_iter, epoch), resumed)`` (``((0, 0), {})`` with no candidate), ``resumed`` the
    checkpoint's counters for :func:`~mtr_kinematic.engine.train_loop.resume_counters`.

    Raises:
        UserError: ``--ckpt`` is the last candidate and does not load.
    """
    it, start_epoch = 0, 0
    resumed: Dict[str, Any] = {}
    for path in candidates:
        try:
            it, start_epoch, ck_seed = ck.load_params_with_optimizer(model, path, optimizer, run.logger, resumed)
        except (RuntimeError, KeyError, EOFError, OSError, ValueError) as err:
            if path == resume_path and path == candidates[-1]:
                raise UserError(f"--ckpt {path}: {err}") from err
            run.logger.warning("cannot resume from %s (%s); trying an older checkpoint", path, err)
            continue
        if ck_seed is not None:
            run.seed = int(ck_seed)
        break
    return (it, start_epoch), resumed


# ------------------------------------------------------------------------------------------- the loop's inputs
def _train_data_and_schedule(run: _TrainRun, optimizer: torch.optim.Optimizer, start: Tuple[int, int]) -> tuple:
    """``(train_loader, sampler, iterations per epoch, schedule, TrainState)`` from the resumed ``start``
    ``(accumulated_iter, epoch)``; a checkpoint written at an epoch's end starts the next epoch."""
    cfg, logger = run.cfg, run.logger
    it, start_epoch = start
    train_set, train_loader, sampler = build_train_loader(
        cfg.DATA_CONFIG, run.batch_size, run.info, run.workers, run.seed, logger, run.args.add_worker_init_fn
    )
    drop_last = bool(cfg.DATA_CONFIG.get("DATALOADER_DROP_LAST", False))
    iters = iterations_per_epoch(sampler, drop_last)
    try:
        schedule = build_scheduler(optimizer, cfg.OPTIMIZATION, iters, run.epochs)
    except ValueError as err:
        raise UserError(str(err)) from err
    state = TrainState(seed=run.seed, accumulated_iter=int(it), epoch=max(int(start_epoch), 0))
    if state.accumulated_iter == (state.epoch + 1) * iters:  # a latest_model.pth written at an epoch's end
        state.epoch += 1
    logger.info(
        "run seed %d; starting at epoch %d, iteration %d (%d iterations per epoch)",
        run.seed,
        state.epoch,
        state.accumulated_iter,
        iters,
    )
    return train_loader, sampler, iters, schedule, state


def _training_net(run: _TrainRun, model: nn.Module, state: TrainState, resumed: Dict[str, Any]) -> tuple:
    """``(net, autocast, scaler)``: the module the loop calls (compiled with ``--compile`` /
    ``OPTIMIZATION.COMPILE``, wrapped in DistributedDataParallel when distributed), the autocast context
    factory and the fp16 GradScaler (or None); the checkpoint's skipped-step counters and scaler state restored."""
    args, info, logger = run.args, run.info, run.logger
    try:
        compiled = acceleration.compile_requested(run.cfg, args.compile or None)
    except TypeError as err:
        raise UserError(str(err)) from err
    autocast, scaler = amp_tools(args.amp, info.device)
    resume_counters(state, resumed, scaler)
    if state.skipped_steps:
        logger.info(
            "%d non-finite steps were skipped before (%d in a row at the checkpoint)",
            state.skipped_steps,
            state.nonfinite_streak,
        )
    model.train()
    net: Any = model
    if compiled:
        net = acceleration.compile_model(model, enabled=True)
    if info.distributed:
        device_ids = [info.device.index] if info.device.type == "cuda" else None
        net = torch.nn.parallel.DistributedDataParallel(net, device_ids=device_ids, find_unused_parameters=True)
    logger.info("Total number of parameters: %d", sum(p.numel() for p in model.parameters()))
    return net, autocast, scaler


def _train_settings(args: argparse.Namespace, cfg: Any, epochs: int, max_nonfinite: int) -> TrainSettings:
    """The loop's :class:`~mtr_kinematic.engine.train_loop.TrainSettings` from the flags and ``OPTIMIZATION``."""
    return TrainSettings(
        total_epochs=epochs,
        ckpt_save_interval=args.ckpt_save_interval,
        max_ckpt_save_num=args.max_ckpt_save_num,
        ckpt_save_time_interval=args.ckpt_save_time_interval,
        logger_iter_interval=args.logger_iter_interval,
        grad_norm_clip=float(cfg.OPTIMIZATION.get("GRAD_NORM_CLIP", 1000.0)),
        max_iterations=args.max_iters,
        sync_check_interval=args.sync_check_interval,
        max_nonfinite_steps=max_nonfinite,
        time_budget_s=None if args.max_minutes is None else 60.0 * args.max_minutes,
    )


# ------------------------------------------------------------------------------------------------ evaluation
def _eval_with_train(run: _TrainRun, model: nn.Module, autocast: Callable[[], Any]) -> tuple:
    """``(evaluator, test_set, test_loader, evaluate, evaluated)`` for the evaluations during training.

    ``test_set`` / ``test_loader`` are None with ``--not_eval_with_train``. ``evaluate(trained_epoch)`` evaluates
    ``model`` into ``run.eval_dir`` and records the metrics in ``evaluated[trained_epoch]`` (dropped again if the
    result could not be written, so that the final evaluation runs instead of reusing it).
    """
    cfg, args, info = run.cfg, run.args, run.info
    test_set = test_loader = None
    evaluator = default_evaluator()
    evaluated: Dict[int, Dict[str, Any]] = {}

    def evaluate(trained_epoch: int) -> Dict[str, Any]:
        metrics = eval_one_epoch(
            model,
            test_loader,
            test_set,
            info,
            run.eval_dir,
            trained_epoch,
            run.logger,
            evaluator,
            autocast=autocast,
            record_meta=record_meta(cfg, args),
        )
        if metrics.write_error is None:  # else the final evaluation runs again instead of reusing it
            evaluated[trained_epoch] = dict(metrics)
        else:
            evaluated.pop(trained_epoch, None)
        return metrics

    if not args.not_eval_with_train:
        test_set, test_loader = build_eval_loader(cfg.DATA_CONFIG, run.batch_size, info, run.workers, run.logger)
    return evaluator, test_set, test_loader, evaluate, evaluated


def _final_evaluation(
    run: _TrainRun,
    model: nn.Module,
    test_loader: Any,
    test_set: Any,
    evaluator: Any,
    evaluated: Dict[int, Dict[str, Any]],
    epochs: int,
    autocast: Callable[[], Any],
) -> None:
    """After the last epoch: file the last in-training evaluation as ``epoch_N``, then evaluate every
    checkpoint from ``epochs`` on that has no result yet (upstream's ``repeat_eval_ckpt``)."""
    cfg, args = run.cfg, run.args
    run.logger.info(
        "**********************Start evaluation %s/%s(%s)**********************",
        cfg.EXP_GROUP_PATH,
        cfg.TAG,
        args.extra_tag,
    )
    _reuse_in_training_eval(evaluated, run.eval_dir, run.info)
    repeat_eval_ckpt(
        model,
        test_loader,
        test_set,
        run.info,
        run.eval_dir,
        run.ckpt_dir,
        start_epoch=epochs,
        logger=run.logger,
        evaluator=evaluator,
        wait_for_new=False,
        autocast=autocast,
        record_meta=record_meta(cfg, args),
    )


def _reuse_in_training_eval(evaluated: Dict[int, Dict[str, Any]], eval_dir: Path, info: DistInfo) -> None:
    """The last epoch was just evaluated during training: file that result as ``epoch_N`` (no second pass)."""
    if not info.is_main or not evaluated:
        return
    epoch = max(evaluated)
    src = eval_dir / "result.pkl"
    if not src.is_file():
        return
    dst = eval_dir / f"epoch_{epoch}"
    dst.mkdir(parents=True, exist_ok=True)
    for name in ("result.pkl", "eval_metrics.json"):
        if (eval_dir / name).is_file():
            shutil.copy2(eval_dir / name, dst / name)
    record = eval_dir / "eval_list_val.txt"
    with open(record, "a") as f:
        print(epoch, file=f)
    # lazy: tensorboardX (the [train] extra, with protobuf) only on the process that writes the event files
    from tensorboardX import SummaryWriter

    with SummaryWriter(log_dir=str(eval_dir / "tensorboard_val")) as tb:
        for key, val in evaluated[epoch].items():
            if isinstance(val, (int, float)) and math.isfinite(float(val)):
                tb.add_scalar("eval/" + key, float(val), epoch)


def _report_preempted(run: _TrainRun, watch: PreemptionWatch, state: TrainState) -> int:
    """Log the stop by signal (the checkpoint is written by the loop), close TensorBoard, return the exit code."""
    run.logger.warning(
        "stopped by %s after iteration %d with a checkpoint in %s; exit code %d: restart the same command to resume",
        watch.received.name if watch.received else "a signal on another rank",
        state.accumulated_iter,
        run.ckpt_dir,
        PREEMPTED_EXIT_CODE,
    )
    if run.tb_log is not None:
        run.tb_log.close()
    return PREEMPTED_EXIT_CODE
