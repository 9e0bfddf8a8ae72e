"""``tools/train.py`` and ``tools/test.py``: upstream MTR's flags and output layout on this package's engine.

Both run from any working directory. Output goes to
``<output_root>/<EXP_GROUP_PATH>/<TAG>/<extra_tag>/`` (``output_root`` defaults to ``<repo>/output``;
``EXP_GROUP_PATH`` is the folder below ``cfgs/``, ``TAG`` the config's file stem):

* training: ``<TAG>.yaml`` (the copied config) and ``config_merged.yaml`` (bases and ``--set`` applied),
  ``log_train_<time>.txt``, ``tensorboard/``, ``ckpt/{checkpoint_epoch_N,latest_model,best_model}.pth``,
  ``eval/eval_with_train/{result.pkl,eval_metrics.json,best_eval_record.txt}`` and, after the last epoch,
  ``eval/eval_with_train/{eval_list_val.txt,tensorboard_val/,epoch_N/}``;
* testing: ``eval/epoch_<N>/<eval_tag>/{log_eval_<time>.txt,result.pkl,eval_metrics.json}``, with
  ``--eval_all`` ``eval/eval_all_default/<eval_tag>/...``.

Exit codes: 0 done; 2 an error the user can fix (a missing or malformed file, a bad flag or config
value, a checkpoint of another model, a pickle refused as unsafe), with one line on stderr; 3 (train)
``OPTIMIZATION.MAX_NONFINITE_STEPS`` non-finite steps in a row; 75 (train) stopped by ``SIGTERM`` /
``SIGUSR1`` after writing a checkpoint (restart to resume); 130 interrupted; 1 anything else (traceback).
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import math
import os
import random
import shutil
import sys
import traceback
from pathlib import Path
from typing import Any, Callable, Dict, Optional, Sequence

__all__ = ["build_train_parser", "build_test_parser", "train_main", "test_main", "UserError"]


AMP_MODES = ("off", "bf16", "fp16")


class UserError(RuntimeError):
    """A problem the user can fix; reported as one line."""


def _common_args(p: argparse.ArgumentParser, workers: int) -> None:
    p.add_argument("--cfg_file", type=str, default=None, help="config file, e.g. cfgs/waymo/mtr_f3_100pct.yaml")
    p.add_argument("--batch_size", type=int, default=None,
                   help="TOTAL batch (scenes) over all processes; default OPTIMIZATION.BATCH_SIZE_PER_GPU per process")
    p.add_argument("--workers", type=int, default=workers, help=f"data loader workers per process (default {workers})")
    p.add_argument("--extra_tag", type=str, default="default", help="last folder of the output path")
    p.add_argument("--ckpt", type=str, default=None, help="checkpoint to start from")
    p.add_argument("--launcher", choices=["none", "pytorch", "slurm"], default="none")
    p.add_argument("--tcp_port", type=int, default=18888, help="master port (slurm)")
    p.add_argument("--dist_timeout_min", type=float, default=30.0,
                   help="minutes a collective may wait for the other processes before this one fails (default 30): "
                        "under tools/dist_train.sh a hung process group then restarts from the newest checkpoint")
    p.add_argument("--local_rank", "--local-rank", type=int, default=None,
                   help="local rank (default: $LOCAL_RANK; --local-rank is what torch.distributed.launch passes)")
    p.add_argument("--fix_random_seed", action="store_true", default=False, help="seed 666 (upstream's)")
    p.add_argument("--max_waiting_mins", type=int, default=0)
    p.add_argument("--start_epoch", type=int, default=0)
    p.add_argument("--save_to_file", action="store_true", default=False)
    p.add_argument("--backend", default="portable", help="portable (default) or upstream ($MTR_ROOT or sys.path)")
    p.add_argument("--device", default="auto", help="auto (CUDA when available), cpu or cuda")
    p.add_argument("--amp", default="off", help="mixed precision: off (default), bf16 or fp16")
    p.add_argument("--output_root", type=str, default=None, help="root of the output tree (default <repo>/output)")
    p.set_defaults(tune_cpu_allocator=True)  # on CPU, glibc reuses freed memory (acceleration.tune_cpu_allocator)
    p.add_argument("--tune_cpu_allocator", dest="tune_cpu_allocator", action="store_const", const=True,
                   help=argparse.SUPPRESS)  # the default; accepted for the command lines that spelled it out
    p.add_argument("--no_tune_cpu_allocator", dest="tune_cpu_allocator", action="store_false",
                   help="on CPU, leave glibc's allocator as it is (default: let it reuse freed memory instead of "
                        "faulting fresh pages in every step: acceleration.tune_cpu_allocator)")
    from mtr_kinematic.utils.safe_pickle import add_trust_argument

    add_trust_argument(p)


def _dist_timeout(args: argparse.Namespace) -> float:
    """``--dist_timeout_min``, checked (a positive, finite number of minutes)."""
    value = float(args.dist_timeout_min)
    if not (math.isfinite(value) and value > 0):
        raise UserError(f"--dist_timeout_min must be a positive number of minutes; got {args.dist_timeout_min}")
    return value


def build_train_parser() -> argparse.ArgumentParser:
    """``tools/train.py``'s flags: upstream's (same names, defaults, semantics) plus ours."""
    p = argparse.ArgumentParser(prog="tools/train.py", description="Train MTR / kinematic heads (upstream's flags).")
    _common_args(p, workers=8)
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
    p.add_argument("--compile", action="store_true", default=False, help="torch.compile the model (or OPTIMIZATION.COMPILE)")
    p.add_argument("--max_iters", type=int, default=None,
                   help="stop after this many iterations in total (saves latest_model.pth); default: all epochs")
    p.add_argument("--max_minutes", type=float, default=None,
                   help="time budget: the epoch that ends after this many minutes becomes the last (saved, evaluated)")
    p.add_argument("--sync_check_interval", type=int, default=0,
                   help="every N iterations check that all ranks hold identical parameters (debugging; 0: off)")
    p.add_argument("--seed", type=int, default=None, help="run seed (default: 666 with --fix_random_seed, else random)")
    p.add_argument("--set", dest="set_cfgs", default=None, nargs=argparse.REMAINDER, help="KEY VALUE ... (last)")
    return p


def build_test_parser() -> argparse.ArgumentParser:
    """``tools/test.py``'s flags: upstream's plus ``--submission`` and ours."""
    p = argparse.ArgumentParser(prog="tools/test.py", description="Evaluate MTR / kinematic heads (upstream's flags).")
    _common_args(p, workers=4)
    p.set_defaults(max_waiting_mins=30)
    p.add_argument("--eval_tag", type=str, default="default")
    p.add_argument("--eval_all", action="store_true", default=False, help="evaluate every checkpoint in --ckpt_dir")
    p.add_argument("--ckpt_dir", type=str, default=None)
    p.add_argument("--submission", type=str, default=None, metavar="META.yaml",
                   help="also write a Waymo MotionChallengeSubmission tar.gz next to result.pkl")
    p.add_argument("--set", dest="set_cfgs", default=None, nargs=argparse.REMAINDER, help="KEY VALUE ... (last)")
    return p


# ----------------------------------------------------------------------------------------------- set-up
def _check_kernels(cfg: Any, device: str) -> None:
    """``MODEL.KERNELS`` and ``$MTR_KINEMATIC_KERNELS`` are valid, and the ``cpu`` kernels are not asked for a GPU run
    (one-line errors before anything is built)."""
    from mtr_kinematic.backbone import kernels
    from mtr_kinematic.config import key_description

    try:
        configured = kernels.check_kernels(cfg.MODEL.get("KERNELS", "auto"), where=key_description(cfg.MODEL, "KERNELS"))
        requested = kernels.requested_kernels() if os.environ.get(kernels.ENV_VAR) else configured
    except ValueError as err:
        raise UserError(str(err)) from err
    if requested == "cpu" and device not in ("cpu", "auto"):
        raise UserError(f"MODEL.KERNELS / {kernels.ENV_VAR} = cpu runs CPU tensors only, but --device {device} was "
                        "given; use auto (the device kernels on a GPU), device or reference")


def _load_cfg(args: argparse.Namespace) -> Any:
    from mtr_kinematic.config import ConfigError, experiment_group_and_tag, load_config, require, resolve_path

    if args.cfg_file is None:
        raise UserError("--cfg_file is required, e.g. --cfg_file cfgs/waymo/mtr_f3_100pct.yaml")
    try:
        cfg = load_config(args.cfg_file, args.set_cfgs)
        for key in ("DATA_CONFIG", "MODEL", "OPTIMIZATION"):  # the sections the launchers read
            require(cfg, key, dict)
        for key in ("CONTEXT_ENCODER", "MOTION_DECODER"):
            require(cfg.MODEL, key, dict)
        require(cfg.DATA_CONFIG, "DATA_ROOT", str)
    except ConfigError as err:
        raise UserError(str(err)) from err
    _check_kernels(cfg, getattr(args, "device", "auto"))
    cfg.EXP_GROUP_PATH, cfg.TAG = experiment_group_and_tag(_config_path(args.cfg_file))
    decoder = cfg.MODEL.MOTION_DECODER
    if decoder.get("INTENTION_POINTS_FILE") is not None:  # absolute, for upstream's ROOT_DIR join too
        if not isinstance(decoder.INTENTION_POINTS_FILE, str):
            raise UserError(f"MODEL.MOTION_DECODER.INTENTION_POINTS_FILE must be a path, got "
                            f"{decoder.INTENTION_POINTS_FILE!r}")
        decoder.INTENTION_POINTS_FILE = str(resolve_path(decoder.INTENTION_POINTS_FILE))
    return cfg


def _config_path(cfg_file: str) -> Path:
    from mtr_kinematic.config import ROOT_DIR

    p = Path(cfg_file).expanduser()
    if not p.is_absolute() and not p.is_file() and (ROOT_DIR / p).is_file():
        p = ROOT_DIR / p
    return p.resolve()


def _output_dir(cfg: Any, args: argparse.Namespace) -> Path:
    from mtr_kinematic.config import ROOT_DIR

    root = Path(args.output_root).expanduser().resolve() if args.output_root else ROOT_DIR / "output"
    return root / cfg.EXP_GROUP_PATH / cfg.TAG / args.extra_tag


def _per_process_batch(args: argparse.Namespace, cfg: Any, world_size: int) -> int:
    if args.batch_size is None:
        bs = cfg.OPTIMIZATION.get("BATCH_SIZE_PER_GPU")
        if not isinstance(bs, int) or bs < 1:
            raise UserError(f"OPTIMIZATION.BATCH_SIZE_PER_GPU must be a positive int; got {bs!r}")
        return bs
    if args.batch_size < 1 or args.batch_size % world_size:
        raise UserError(f"--batch_size {args.batch_size} (the total batch) is not divisible by the {world_size} "
                        f"process(es) of this job; use a multiple of {world_size}")
    return args.batch_size // world_size


def _workers(requested: int, logger: Any) -> int:
    cap = os.cpu_count() or 1
    if requested < 0:
        raise UserError(f"--workers must be >= 0; got {requested}")
    if requested > cap:
        logger.info("--workers %d is more than this machine's %d CPUs; using %d", requested, cap, cap)
        return cap
    return requested


def _seed(args: argparse.Namespace) -> int:
    if args.seed is not None:
        return int(args.seed)
    if args.fix_random_seed:
        return 666
    return random.SystemRandom().randrange(2**31)


def _seed_everything(seed: int) -> None:
    import numpy as np
    import torch

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _acceleration() -> Any:
    try:
        from mtr_kinematic.backbone import acceleration
    except ImportError as err:
        raise UserError(f"--compile / --amp need mtr_kinematic.backbone.acceleration ({err})") from err
    return acceleration


def _check_choices(args: argparse.Namespace) -> None:
    """Reject a bad ``--amp`` / ``--backend`` before anything is loaded."""
    from mtr_kinematic.engine.backend import BACKENDS

    if args.amp not in AMP_MODES:
        raise UserError(f"--amp must be one of {', '.join(AMP_MODES)}; got {args.amp!r}")
    if args.backend not in BACKENDS:
        raise UserError(f"--backend must be one of {', '.join(BACKENDS)}; got {args.backend!r}")


def _maybe_tune_allocator(args: argparse.Namespace, info: Any) -> None:
    if args.tune_cpu_allocator and info.device.type == "cpu":
        _acceleration().tune_cpu_allocator()


def _amp_tools(amp: str, device: Any) -> tuple:
    import contextlib

    if amp == "off":
        return contextlib.nullcontext, None
    acc = _acceleration()
    return (lambda: acc.autocast(amp, device)), acc.make_grad_scaler(amp, device)


def _write_config_copies(cfg: Any, args: argparse.Namespace, output_dir: Path) -> None:
    import yaml

    from mtr_kinematic.config import BASE_KEY, config_to_yaml

    shutil.copy2(_config_path(args.cfg_file), output_dir / Path(args.cfg_file).name)

    def strip(node: Any) -> Any:
        if isinstance(node, dict):
            return {k: strip(v) for k, v in node.items() if k != BASE_KEY}
        return node

    merged = strip(yaml.safe_load(config_to_yaml(cfg)))
    (output_dir / "config_merged.yaml").write_text(yaml.safe_dump(merged, sort_keys=False))


def _record_meta(cfg: Any, args: argparse.Namespace) -> Dict[str, Any]:
    """``name`` and ``input_noise`` of the evaluation JSON (``tools/make_tables.py`` groups runs by them)."""
    from mtr_kinematic.evaluation.report import input_noise_of

    return {"name": f"{cfg.TAG}/{args.extra_tag}", "input_noise": input_noise_of(cfg.DATA_CONFIG)}


def _log_args(logger: Any, args: argparse.Namespace, cfg: Any) -> None:
    from mtr_kinematic.config import log_config_to_file

    logger.info("**********************Start logging**********************")
    logger.info("CUDA_VISIBLE_DEVICES=%s", os.environ.get("CUDA_VISIBLE_DEVICES", "ALL"))
    for key, val in vars(args).items():
        logger.info("%-16s %s", key, val)
    log_config_to_file(cfg, logger=logger)


_USER_ERROR_NAMES = ("DataFileError", "UnsafePickleError", "CorruptPickleError", "FileNotFoundError")


def _worker_error(err: BaseException) -> Optional[tuple]:
    """``(class name, message)`` of the original error when ``err`` was re-raised from a data-loader worker
    (its message then carries the worker's traceback, the original error on the last line), else None."""
    text = str(err).strip()
    if "Original Traceback" not in text:
        return None
    cls, _, message = text.splitlines()[-1].partition(": ")
    return cls.rsplit(".", 1)[-1], message


def _one_line(err: BaseException) -> str:
    """The message of ``err`` on one line (for a data-loader worker's error, the original one's)."""
    original = _worker_error(err)
    return " ".join((original[1] if original else str(err)).split())


def _run(main: Callable[[argparse.Namespace], int], parser: argparse.ArgumentParser,
         argv: Optional[Sequence[str]]) -> int:
    from mtr_kinematic.config import ConfigError
    from mtr_kinematic.data.file_check import DataFileError
    from mtr_kinematic.engine.backend import BackendError
    from mtr_kinematic.engine.checkpoint import CheckpointMismatch
    from mtr_kinematic.engine.distributed import LaunchError
    from mtr_kinematic.engine.preflight import PreflightError
    from mtr_kinematic.engine.step_guard import NONFINITE_EXIT_CODE, NonFiniteStepsError
    from mtr_kinematic.heads.config import KinematicsConfigError
    from mtr_kinematic.utils.safe_pickle import PickleLoadError, set_trust

    args = parser.parse_args(argv)
    if getattr(args, "trust_pickles", False):
        set_trust(True)  # the environment, so that data-loader workers and torchrun's other ranks see it too
    try:
        return main(args)
    except (UserError, ConfigError, PreflightError, LaunchError, BackendError, CheckpointMismatch,
            KinematicsConfigError, PickleLoadError, DataFileError, FileNotFoundError) as err:
        print(f"{parser.prog}: error: {_one_line(err)}", file=sys.stderr)
        return 2
    except NonFiniteStepsError as err:
        print(f"{parser.prog}: error: {_one_line(err)}", file=sys.stderr)
        return NONFINITE_EXIT_CODE
    except KeyboardInterrupt:
        print(f"{parser.prog}: interrupted", file=sys.stderr)
        return 130
    except Exception as err:  # noqa: BLE001 - the last resort: a traceback
        original = _worker_error(err)  # a worker's error whose class could not be rebuilt from its message
        if original is not None and original[0] in _USER_ERROR_NAMES:
            print(f"{parser.prog}: error: {_one_line(err)}", file=sys.stderr)
            return 2
        traceback.print_exc()
        return 1


# -------------------------------------------------------------------------------------------- training
def _train(args: argparse.Namespace, hook: Any = None) -> int:
    from mtr_kinematic.engine.preemption import PreemptionWatch

    with PreemptionWatch() as watch:  # from the start: a signal during set-up stops after the first iteration
        return _train_watched(args, watch, hook)


def _resume_candidates(ckpt_dir: Path, given: Optional[Path], logger: Any) -> list:
    """Checkpoints to resume from, in order: ``--ckpt`` when given, else the run's newest; a restarted or
    requeued job (torchrun, Slurm) takes the run's newest before ``--ckpt``, which only seeds the first start."""
    from mtr_kinematic.engine import checkpoint as ck
    from mtr_kinematic.engine.preemption import restart_count

    own = ck.list_resume_candidates(ckpt_dir)
    restarts = restart_count()
    if restarts:
        logger.info("restart %d of this job: resuming from the newest checkpoint of %s", restarts, ckpt_dir)
    if given is None:
        return own
    return (own + [given]) if restarts and own else [given]


def _train_watched(args: argparse.Namespace, watch: Any, hook: Any = None) -> int:
    """One training run (``tools/train.py``) under ``watch``: checks, set-up, resume, the loop, the final evaluation.

    Returns the exit code: 0, or ``PREEMPTED_EXIT_CODE`` after a stop by signal (a checkpoint was written).
    """
    from mtr_kinematic.engine.distributed import init_distributed, shutdown
    from mtr_kinematic.engine.train_loop import train_model

    cfg, max_nonfinite = _checked_train_inputs(args)
    info = init_distributed(args.launcher, args.tcp_port, args.local_rank, args.device, _dist_timeout(args))
    every_rank_done = False  # set on the paths every rank takes: the process group is then left at a barrier
    try:
        cfg.LOCAL_RANK = info.rank
        _maybe_tune_allocator(args, info)
        run = _open_train_run(args, cfg, info)
        resume_path: Optional[Path] = Path(args.ckpt) if args.ckpt else None
        candidates = _resume_candidates(run.ckpt_dir, resume_path, run.logger)
        _seed_everything(run.seed)
        model, optimizer = _build_model_and_optimizer(args, cfg, info, run.logger)
        start, resumed = _resume(run, model, optimizer, candidates, resume_path)
        train_loader, sampler, iters, schedule, state = _train_data_and_schedule(run, optimizer, start)
        net, autocast, scaler = _training_net(run, model, state, resumed)
        evaluator, test_set, test_loader, evaluate, evaluated = _eval_with_train(run, model, autocast)
        settings = _train_settings(args, cfg, run.epochs, max_nonfinite)
        run.logger.info("**********************Start training %s/%s(%s)**********************", cfg.EXP_GROUP_PATH,
                        cfg.TAG, args.extra_tag)
        train_model(net, optimizer, train_loader, sampler, schedule, state, settings, info, run.ckpt_dir, iters,
                    run.tb_log, run.logger, evaluate if test_loader is not None else None, run.eval_dir, autocast,
                    scaler, hook, preempt=lambda: watch.requested)
        if state.preempted:
            every_rank_done = True
            return _report_preempted(run, watch, state)
        run.logger.info("**********************End training %s/%s(%s)**********************", cfg.EXP_GROUP_PATH,
                        cfg.TAG, args.extra_tag)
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
    info: Any  # engine.distributed.DistInfo
    batch_size: int  # per process
    epochs: int
    output_dir: Path
    ckpt_dir: Path
    eval_dir: Path
    logger: Any
    tb_log: Any  # tensorboardX SummaryWriter on the main process, else None
    workers: int
    seed: int  # the run's seed; a resumed checkpoint's seed replaces it


def _checked_train_inputs(args: argparse.Namespace) -> tuple:
    """``(cfg, max_nonfinite_steps)`` after the checks that need no process group: flags, config, files, inputs.

    Raises:
        UserError: a bad flag or config value, a missing ``--ckpt`` / ``--pretrained_model``, missing inputs.
    """
    from mtr_kinematic.engine.preflight import check_inputs
    from mtr_kinematic.engine.step_guard import max_nonfinite_steps

    _check_choices(args)
    cfg = _load_cfg(args)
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


def _open_train_run(args: argparse.Namespace, cfg: Any, info: Any) -> _TrainRun:
    """The run's folders (made on the main process), its log file, config copies and TensorBoard writer."""
    from mtr_kinematic.engine.logging_utils import create_logger

    batch_size = _per_process_batch(args, cfg, info.world_size)
    epochs = cfg.OPTIMIZATION.NUM_EPOCHS if args.epochs is None else args.epochs
    output_dir = _output_dir(cfg, args)
    ckpt_dir = output_dir / "ckpt"
    eval_dir = output_dir / "eval" / "eval_with_train"
    if info.is_main:
        for d in (ckpt_dir, eval_dir):
            d.mkdir(parents=True, exist_ok=True)
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    logger = create_logger(output_dir / f"log_train_{stamp}.txt", rank=info.rank)
    _log_args(logger, args, cfg)
    logger.info("processes: %d (backend %s, device %s), batch %d per process, total batch %d",
                info.world_size, info.backend or "none", info.device, batch_size, batch_size * info.world_size)
    if info.is_main:
        _write_config_copies(cfg, args, output_dir)
    tb_log = None
    if info.is_main:
        from tensorboardX import SummaryWriter

        tb_log = SummaryWriter(log_dir=str(output_dir / "tensorboard"))
    workers = _workers(args.workers, logger)
    return _TrainRun(args, cfg, info, batch_size, epochs, output_dir, ckpt_dir, eval_dir, logger, tb_log, workers,
                     _seed(args))


def _build_model_and_optimizer(args: argparse.Namespace, cfg: Any, info: Any, logger: Any) -> tuple:
    """``(model, optimizer)``: the model on its device (SyncBatchNorm under a launcher unless
    ``--without_sync_bn``), the optimizer, and ``--pretrained_model``'s weights loaded."""
    from mtr_kinematic.engine import checkpoint as ck
    from mtr_kinematic.engine.backend import build_model
    from mtr_kinematic.engine.optimization import build_optimizer
    from mtr_kinematic.engine.sync_bn import convert_sync_batchnorm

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


def _resume(run: _TrainRun, model: Any, optimizer: Any, candidates: list, resume_path: Optional[Path]) -> tuple:
    """Load the first candidate checkpoint that loads (model, optimizer; its seed replaces ``run.seed``).

    Returns ``((accumulated_iter, epoch), resumed)`` (``((0, 0), {})`` with no candidate), ``resumed`` the
    checkpoint's counters for :func:`~mtr_kinematic.engine.train_loop.resume_counters`.

    Raises:
        UserError: ``--ckpt`` is the last candidate and does not load.
    """
    from mtr_kinematic.engine import checkpoint as ck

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


def _train_data_and_schedule(run: _TrainRun, optimizer: Any, start: tuple) -> tuple:
    """``(train_loader, sampler, iterations per epoch, schedule, TrainState)`` from the resumed ``start``
    ``(accumulated_iter, epoch)``; a checkpoint written at an epoch's end starts the next epoch."""
    from mtr_kinematic.engine.data import build_train_loader
    from mtr_kinematic.engine.optimization import build_scheduler
    from mtr_kinematic.engine.train_loop import TrainState, iterations_per_epoch

    cfg, logger = run.cfg, run.logger
    it, start_epoch = start
    train_set, train_loader, sampler = build_train_loader(
        cfg.DATA_CONFIG, run.batch_size, run.info, run.workers, run.seed, logger, run.args.add_worker_init_fn)
    drop_last = bool(cfg.DATA_CONFIG.get("DATALOADER_DROP_LAST", False))
    iters = iterations_per_epoch(sampler, drop_last)
    try:
        schedule = build_scheduler(optimizer, cfg.OPTIMIZATION, iters, run.epochs)
    except ValueError as err:
        raise UserError(str(err)) from err
    state = TrainState(seed=run.seed, accumulated_iter=int(it), epoch=max(int(start_epoch), 0))
    if state.accumulated_iter == (state.epoch + 1) * iters:  # a latest_model.pth written at an epoch's end
        state.epoch += 1
    logger.info("run seed %d; starting at epoch %d, iteration %d (%d iterations per epoch)", run.seed, state.epoch,
                state.accumulated_iter, iters)
    return train_loader, sampler, iters, schedule, state


def _training_net(run: _TrainRun, model: Any, state: Any, resumed: Dict[str, Any]) -> tuple:
    """``(net, autocast, scaler)``: the module the loop calls (compiled with ``--compile`` /
    ``OPTIMIZATION.COMPILE``, wrapped in DistributedDataParallel when distributed), the autocast context
    factory and the fp16 GradScaler (or None); the checkpoint's skipped-step counters and scaler state restored."""
    import torch

    from mtr_kinematic.engine.train_loop import resume_counters

    args, info, logger = run.args, run.info, run.logger
    try:
        compiled = _acceleration().compile_requested(run.cfg, args.compile or None)
    except TypeError as err:
        raise UserError(str(err)) from err
    autocast, scaler = _amp_tools(args.amp, info.device)
    resume_counters(state, resumed, scaler)
    if state.skipped_steps:
        logger.info("%d non-finite steps were skipped before (%d in a row at the checkpoint)",
                    state.skipped_steps, state.nonfinite_streak)
    model.train()
    net: Any = model
    if compiled:
        net = _acceleration().compile_model(model, enabled=True)
    if info.distributed:
        device_ids = [info.device.index] if info.device.type == "cuda" else None
        net = torch.nn.parallel.DistributedDataParallel(net, device_ids=device_ids, find_unused_parameters=True)
    logger.info("Total number of parameters: %d", sum(p.numel() for p in model.parameters()))
    return net, autocast, scaler


def _eval_with_train(run: _TrainRun, model: Any, autocast: Any) -> tuple:
    """``(evaluator, test_set, test_loader, evaluate, evaluated)`` for the evaluations during training.

    ``test_set`` / ``test_loader`` are None with ``--not_eval_with_train``. ``evaluate(trained_epoch)`` evaluates
    ``model`` into ``run.eval_dir`` and records the metrics in ``evaluated[trained_epoch]`` (dropped again if the
    result could not be written, so that the final evaluation runs instead of reusing it).
    """
    from mtr_kinematic.engine.data import build_eval_loader
    from mtr_kinematic.engine.eval_loop import default_evaluator, eval_one_epoch

    cfg, args, info = run.cfg, run.args, run.info
    test_set = test_loader = None
    evaluator = default_evaluator()
    evaluated: Dict[int, Dict[str, Any]] = {}

    def evaluate(trained_epoch: int) -> Dict[str, Any]:
        metrics = eval_one_epoch(model, test_loader, test_set, info, run.eval_dir, trained_epoch, run.logger,
                                 evaluator, autocast=autocast, record_meta=_record_meta(cfg, args))
        if metrics.write_error is None:  # else the final evaluation runs again instead of reusing it
            evaluated[trained_epoch] = dict(metrics)
        else:
            evaluated.pop(trained_epoch, None)
        return metrics

    if not args.not_eval_with_train:
        test_set, test_loader = build_eval_loader(cfg.DATA_CONFIG, run.batch_size, info, run.workers, run.logger)
    return evaluator, test_set, test_loader, evaluate, evaluated


def _train_settings(args: argparse.Namespace, cfg: Any, epochs: int, max_nonfinite: int) -> Any:
    """The loop's :class:`~mtr_kinematic.engine.train_loop.TrainSettings` from the flags and ``OPTIMIZATION``."""
    from mtr_kinematic.engine.train_loop import TrainSettings

    return TrainSettings(
        total_epochs=epochs, ckpt_save_interval=args.ckpt_save_interval, max_ckpt_save_num=args.max_ckpt_save_num,
        ckpt_save_time_interval=args.ckpt_save_time_interval, logger_iter_interval=args.logger_iter_interval,
        grad_norm_clip=float(cfg.OPTIMIZATION.get("GRAD_NORM_CLIP", 1000.0)), max_iterations=args.max_iters,
        sync_check_interval=args.sync_check_interval, max_nonfinite_steps=max_nonfinite,
        time_budget_s=None if args.max_minutes is None else 60.0 * args.max_minutes)


def _report_preempted(run: _TrainRun, watch: Any, state: Any) -> int:
    """Log the stop by signal (the checkpoint is written by the loop), close TensorBoard, return the exit code."""
    from mtr_kinematic.engine.preemption import PREEMPTED_EXIT_CODE

    run.logger.warning("stopped by %s after iteration %d with a checkpoint in %s; exit code %d: restart the same "
                       "command to resume", watch.received.name if watch.received else "a signal on another rank",
                       state.accumulated_iter, run.ckpt_dir, PREEMPTED_EXIT_CODE)
    if run.tb_log is not None:
        run.tb_log.close()
    return PREEMPTED_EXIT_CODE


def _final_evaluation(run: _TrainRun, model: Any, test_loader: Any, test_set: Any, evaluator: Any,
                      evaluated: Dict[int, Dict[str, Any]], epochs: int, autocast: Any) -> None:
    """After the last epoch: file the last in-training evaluation as ``epoch_N``, then evaluate every
    checkpoint from ``epochs`` on that has no result yet (upstream's ``repeat_eval_ckpt``)."""
    from mtr_kinematic.engine.eval_loop import repeat_eval_ckpt

    cfg, args = run.cfg, run.args
    run.logger.info("**********************Start evaluation %s/%s(%s)**********************",
                    cfg.EXP_GROUP_PATH, cfg.TAG, args.extra_tag)
    _reuse_in_training_eval(evaluated, run.eval_dir, run.info)
    repeat_eval_ckpt(model, test_loader, test_set, run.info, run.eval_dir, run.ckpt_dir, start_epoch=epochs,
                     logger=run.logger, evaluator=evaluator, wait_for_new=False, autocast=autocast,
                     record_meta=_record_meta(cfg, args))


def _reuse_in_training_eval(evaluated: Dict[int, Dict[str, Any]], eval_dir: Path, info: Any) -> None:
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
    from tensorboardX import SummaryWriter

    with SummaryWriter(log_dir=str(eval_dir / "tensorboard_val")) as tb:
        for key, val in evaluated[epoch].items():
            if isinstance(val, (int, float)) and math.isfinite(float(val)):
                tb.add_scalar("eval/" + key, float(val), epoch)


def train_main(argv: Optional[Sequence[str]] = None, hook: Any = None) -> int:
    """Entry point of ``tools/train.py``; returns the exit code. ``hook(state)`` runs after every iteration."""
    return _run(lambda a: _train(a, hook), build_train_parser(), argv)


# --------------------------------------------------------------------------------------------- testing
def _test(args: argparse.Namespace) -> int:
    from mtr_kinematic.engine import checkpoint as ck
    from mtr_kinematic.engine.backend import build_model
    from mtr_kinematic.engine.data import build_eval_loader
    from mtr_kinematic.engine.distributed import init_distributed, shutdown
    from mtr_kinematic.engine.eval_loop import default_evaluator, eval_one_epoch, repeat_eval_ckpt
    from mtr_kinematic.engine.logging_utils import create_logger
    from mtr_kinematic.engine.preflight import check_inputs

    _check_choices(args)
    cfg = _load_cfg(args)
    if not args.eval_all and args.ckpt is None:
        raise UserError("give --ckpt CHECKPOINT (or --eval_all to evaluate every checkpoint of the run)")
    if args.ckpt is not None and not Path(args.ckpt).is_file():
        raise UserError(f"--ckpt {args.ckpt} does not exist")
    meta = None
    if args.submission is not None:
        if not Path(args.submission).is_file():
            raise UserError(f"--submission {args.submission} does not exist (a META yaml, see "
                            "cfgs/submission_meta_example.yaml)")
        from mtr_kinematic.evaluation import load_meta

        try:
            meta = load_meta(args.submission)
        except (ValueError, KeyError, TypeError) as err:
            raise UserError(f"--submission {args.submission}: {err}") from err
    check_inputs(cfg, ["test"])
    info = init_distributed(args.launcher, args.tcp_port, args.local_rank, args.device, _dist_timeout(args))
    every_rank_done = False  # set on the paths every rank takes: the process group is then left at a barrier
    try:
        cfg.LOCAL_RANK = info.rank
        _maybe_tune_allocator(args, info)
        batch_size = _per_process_batch(args, cfg, info.world_size)
        output_dir = _output_dir(cfg, args)
        if args.eval_all:
            eval_dir = output_dir / "eval" / "eval_all_default"
        else:
            eval_dir = output_dir / "eval" / f"epoch_{ck.epoch_id_from_path(args.ckpt)}"
        if args.eval_tag is not None:
            eval_dir = eval_dir / args.eval_tag
        if info.is_main:
            eval_dir.mkdir(parents=True, exist_ok=True)
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        logger = create_logger(eval_dir / f"log_eval_{stamp}.txt", rank=info.rank)
        _log_args(logger, args, cfg)
        _seed_everything(666 if args.fix_random_seed else 1024)
        workers = _workers(args.workers, logger)
        test_set, test_loader = build_eval_loader(cfg.DATA_CONFIG, batch_size, info, workers, logger)
        model = build_model(cfg.MODEL, args.backend)
        model.to(info.device)
        autocast, _ = _amp_tools(args.amp, info.device)
        evaluator = default_evaluator()
        if args.eval_all:
            ckpt_dir = Path(args.ckpt_dir) if args.ckpt_dir else output_dir / "ckpt"
            repeat_eval_ckpt(model, test_loader, test_set, info, eval_dir, ckpt_dir, start_epoch=args.start_epoch,
                             max_waiting_mins=args.max_waiting_mins, logger=logger, evaluator=evaluator,
                             autocast=autocast, record_meta=_record_meta(cfg, args))
            every_rank_done = True
            return 0
        ckpt = ck.read_checkpoint(args.ckpt)
        ck.load_model_state(model, ckpt["model_state"], args.ckpt)
        logger.info("*************** LOAD MODEL (epoch=%s, iter=%s) for EVALUATION *****************",
                    ckpt.get("epoch"), ckpt.get("it"))
        result = eval_one_epoch(model, test_loader, test_set, info, eval_dir, ck.epoch_id_from_path(args.ckpt), logger,
                                evaluator, autocast=autocast, record_meta=_record_meta(cfg, args))
        if result.write_error is not None:
            raise UserError(result.write_error)
        if info.is_main and args.submission is not None:
            from mtr_kinematic.evaluation import load_result_file, write_submission

            pred_dicts = load_result_file(result.result_path)
            # the split's whole info file: scenes left out by SAMPLE_INTERVAL or INFO_FILTER_DICT count as missing
            count = None if meta.get("num_model_parameters") else sum(p.numel() for p in model.parameters())
            try:
                out = write_submission(pred_dicts, meta, eval_dir / "submission.tar.gz",
                                       infos=getattr(test_set, "info_path", None), num_model_parameters=count)
            except ValueError as err:
                raise UserError(f"submission not written: {err}") from err
            logger.info("submission written to %s", out)
        every_rank_done = True
        return 0
    finally:
        shutdown(info, synchronize=every_rank_done)


def test_main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of ``tools/test.py``; returns the exit code."""
    return _run(_test, build_test_parser(), argv)
