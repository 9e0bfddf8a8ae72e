"""Running a suite: training and evaluating every run through the engine's launchers, resumable run by run.

:func:`run_suite` trains every run that has no final checkpoint (an interrupted run resumes from its own ``ckpt/``;
a folder trained with other settings is refused, see :data:`SPEC_FILE`), evaluates the last checkpoint clean and
under each reading of ``DATA_CONFIG.INPUT_NOISE`` in :data:`~mtr_kinematic.study.suites.READINGS` (``STD`` 1 m, the
paper's: the world frame, the clean frame, velocities consistent with the noisy positions), and, where the
in-training evaluation found a better epoch (lowest ``eval/minADE``, :func:`best_epoch`), that epoch's checkpoint the
same way; it skips evaluations whose ``eval_metrics.json`` exists, records a failed run and goes on with the others,
and finally writes the reports (:func:`~mtr_kinematic.study.reports.write_reports`). Runs live in the engine's layout
under ``OUT/runs/`` (:func:`~mtr_kinematic.study.suites.run_folder`); each is launched as ``tools/train.py`` /
``tools/test.py`` (``tools/dist_*.sh`` with ``--gpus N``) from the repository root.

With a records folder, a run (and constant velocity) that has a record there is skipped, and every other writes
its record when it finishes (:mod:`~mtr_kinematic.study.records`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Tuple

from mtr_kinematic.engine.checkpoint import epoch_checkpoint_name, epoch_of, last_epoch_checkpoint

from .records import (
    CONSTANT_VELOCITY,
    CONSTANT_VELOCITY_RECORD,
    RecordError,
    constant_velocity_record,
    load_constant_velocity,
    load_run_record,
    run_record,
    write_record,
)
from .reports import write_reports
from .suites import CONDITIONS, REPO_ROOT, RunSpec, SuiteSpec, run_folder

__all__ = ["SPEC_FILE", "best_epoch", "recorded_only", "run_suite"]

_Recorded = Dict[str, Tuple[Path, Dict[str, Any]]]  # run name -> (its record's path, the record)
_Done = Dict[str, Tuple[Dict[str, Any], Optional[Dict[str, Any]]]]  # run name -> (status entry, record or None)


def _launch(script: str, args: List[str], gpus: int, log: Path, threads: Optional[int] = None) -> int:
    if gpus > 1:
        cmd = ["bash", str(REPO_ROOT / "tools" / f"dist_{script}.sh"), str(gpus), *args]
    else:
        cmd = [sys.executable, str(REPO_ROOT / "tools" / f"{script}.py"), *args]
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as f:
        f.write(f"\n$ {' '.join(cmd)}\n")
        f.flush()
        env = dict(os.environ)
        if threads is not None:  # several runs share the CPU: split its cores between them
            env.update(OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
        return subprocess.run(cmd, cwd=REPO_ROOT, stdout=f, stderr=subprocess.STDOUT, env=env).returncode


def _train_done(run: RunSpec, run_dir: Path) -> bool:
    ckpt = last_epoch_checkpoint(run_dir / "ckpt")
    if ckpt is None:
        return False
    if run.epochs is None:
        from mtr_kinematic.config import load_config

        return epoch_of(ckpt) >= load_config(run.cfg_file).OPTIMIZATION.NUM_EPOCHS
    return epoch_of(ckpt) >= run.epochs


def best_epoch(run_dir: Path, key: str = "eval/minADE") -> Optional[int]:
    """The epoch of the lowest in-training ``key`` (``run_dir/tensorboard``; the earliest on a tie), or None
    when the run logged none (evaluations after training write elsewhere and are not read)."""
    from mtr_kinematic.visualization.curves import read_scalars

    board = Path(run_dir) / "tensorboard"
    if not board.is_dir():
        return None
    points = [(v, e) for e, v in read_scalars(board).get(key, []) if math.isfinite(v)]
    return min(points)[1] if points else None


def _evaluate(
    run: RunSpec,
    ckpt: Path,
    run_dir: Path,
    common: List[str],
    gpus: int,
    logfile: Path,
    threads: Optional[int],
    log,
    label: str,
    conditions: Dict[str, tuple],
) -> Dict[str, str]:
    """Evaluate ``ckpt`` under every condition of ``conditions`` (skipping finished ones)."""
    evals = {}
    for cond, extra in conditions.items():
        eval_dir = run_dir / "eval" / f"epoch_{epoch_of(ckpt)}" / cond
        if not (eval_dir / "eval_metrics.json").is_file():
            log(f"{run.name}: evaluating the {label} epoch ({cond})")
            args = [*common, "--ckpt", str(ckpt), "--eval_tag", cond, "--workers", str(run.workers)]
            if run.batch_size is not None:
                args += ["--batch_size", str(run.batch_size)]
            code = _launch("test", [*args, "--set", *run.sets, *extra], gpus, logfile, threads)
            if code != 0:
                raise RuntimeError(
                    f"evaluation ({cond}, epoch {epoch_of(ckpt)}) exited with code {code}; see {logfile}"
                )
        evals[cond] = str(eval_dir / "eval_metrics.json")
    return evals


SPEC_FILE = "study_run.json"
"""Written into each run folder before training: the :class:`RunSpec` it was trained with."""


def _check_spec(run: RunSpec, run_dir: Path) -> None:
    """Refuse a run folder trained with other settings (another suite definition, e.g. another schedule), so that
    an old checkpoint is never reported as this suite's; record the spec in a new folder."""
    path = run_dir / SPEC_FILE
    mine = json.loads(json.dumps(asdict(run)))
    if path.is_file():
        theirs = json.loads(path.read_text())
        if theirs != mine:
            diff = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
            raise RuntimeError(
                f"{run_dir} was trained with other settings ({', '.join(diff)} differ, see {path}); "
                "give the suite a new --out, or delete that folder to retrain it"
            )
        return
    if last_epoch_checkpoint(run_dir / "ckpt") is not None:
        raise RuntimeError(
            f"{run_dir} holds checkpoints but no {SPEC_FILE} (trained by an older definition of the "
            "suite); give the suite a new --out, or delete that folder to retrain it"
        )
    run_dir.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(mine, indent=1))


def _run_one(
    run: RunSpec, out: Path, gpus: int, threads: Optional[int], log, conditions: Optional[Dict[str, tuple]] = None
) -> Dict[str, Any]:
    """Train (unless finished) and evaluate one run under every condition, at the last and at the best epoch;
    failures are recorded, not raised."""
    run_dir = run_folder(out, run)
    logfile = out / "logs" / f"{run.name}.log"
    common = ["--cfg_file", run.cfg_file, "--extra_tag", run.name, "--output_root", str(out / "runs")]
    conditions = CONDITIONS if conditions is None else conditions
    entry: Dict[str, Any] = {"spec": asdict(run), "run_dir": str(run_dir), "status": "ok", "evals": {}}
    t0 = time.monotonic()
    try:
        _check_spec(run, run_dir)
        if _train_done(run, run_dir):
            log(f"{run.name}: trained (skipped)")
        else:
            log(f"{run.name}: training (log: {logfile})")
            args = [*common, "--seed", str(run.seed), "--workers", str(run.workers)]  # eval with train: the curves
            if run.epochs is not None:  # the short schedules: evaluate (and keep) every epoch
                args += [
                    "--ckpt_save_interval",
                    "1",
                    "--epochs",
                    str(run.epochs),
                    "--max_ckpt_save_num",
                    str(run.epochs),
                ]
            if run.batch_size is not None:
                args += ["--batch_size", str(run.batch_size)]
            if run.max_iters is not None:
                args += ["--max_iters", str(run.max_iters)]
            code = _launch("train", [*args, "--set", *run.sets], gpus, logfile, threads)
            if code != 0 or not _train_done(run, run_dir):
                raise RuntimeError(f"training exited with code {code}; see {logfile}")
        ckpt = last_epoch_checkpoint(run_dir / "ckpt")
        entry["evals"] = _evaluate(run, ckpt, run_dir, common, gpus, logfile, threads, log, "last", conditions)
        last, best = epoch_of(ckpt), best_epoch(run_dir)
        entry["epochs"] = {"last": last, "best": last if best is None else best}
        best_ckpt = epoch_checkpoint_name(run_dir / "ckpt", best) if best is not None else None
        if best is not None and best != last and not best_ckpt.is_file():
            log(f"{run.name}: the best epoch {best} has no checkpoint left; its verdicts use the last epoch")
            entry["epochs"]["best"] = last
        elif best is not None and best != last:
            entry["evals_best"] = _evaluate(
                run, best_ckpt, run_dir, common, gpus, logfile, threads, log, "best", conditions
            )
        if "evals_best" not in entry:
            entry["evals_best"] = dict(entry["evals"])
    except Exception as err:  # noqa: BLE001 - one failed run must not stop the others
        entry["status"] = f"failed: {err}"
        log(f"{run.name}: FAILED ({err})")
    entry["seconds"] = round(time.monotonic() - t0, 1)
    return entry


def _status_from_record(run: RunSpec, out: Path, path: Path, record: Mapping[str, Any]) -> Dict[str, Any]:
    """The status entry of a run skipped for its record (no evaluation paths: the record holds them)."""
    return {
        "spec": asdict(run),
        "run_dir": str(run_folder(out, run)),
        "status": "ok",
        "epochs": record["epochs"],
        "record": str(path),
        "skipped": "record",
        "seconds": 0.0,
    }


def _recorded_runs(suite: SuiteSpec, out: Path, folder: Path) -> _Recorded:
    """The runs of ``suite`` that have a record in ``folder``, each checked
    (:class:`~mtr_kinematic.study.records.RecordError`, raised, for a record written with other settings)."""
    recorded: _Recorded = {}
    for run in suite.runs:
        path = folder / f"{run.name}.json"
        if path.is_file():
            recorded[run.name] = (path, load_run_record(suite, run, out, path))
    return recorded


def recorded_only(suite: SuiteSpec, out: Path, folder: Path) -> SuiteSpec:
    """``suite`` with only the runs that have a (checked) record in ``folder``: what ``--tables-only`` tables.

    Raises:
        RecordError: a record was written with other settings, or ``folder`` holds no record of the suite's runs.
    """
    recorded = _recorded_runs(suite, out, folder)
    if not recorded:
        raise RecordError(f"{folder} holds no record of the {suite.name} suite's runs ({len(suite.runs)} asked for)")
    return dataclasses.replace(suite, runs=[run for run in suite.runs if run.name in recorded])


def _recorded_constant_velocity(suite: SuiteSpec, out: Path, folder: Path) -> Optional[Dict[str, Any]]:
    """Constant velocity's status entry from its record in ``folder`` (checked as the runs' are); None without one."""
    cv_path = folder / CONSTANT_VELOCITY_RECORD
    if not cv_path.is_file():
        return None
    return {"status": "ok", "record": str(cv_path), "content": load_constant_velocity(suite, out, cv_path)}


def _record_constant_velocity(suite: SuiteSpec, out: Path, folder: Path, log) -> Dict[str, Any]:
    """Constant velocity fitted, evaluated and recorded in ``folder``: its status entry (``status``, ``record``,
    ``content``); a failure is in the entry, not raised (the baseline must not stop the runs)."""
    cv: Dict[str, Any] = {"record": str(folder / CONSTANT_VELOCITY_RECORD)}
    try:
        cv["content"] = constant_velocity_record(suite, out, log)
        write_record(folder / CONSTANT_VELOCITY_RECORD, cv["content"])
        cv["status"] = "ok"
    except Exception as err:  # noqa: BLE001 - the baseline must not stop the runs
        cv = {"status": f"failed: {err}", "record": None}
        log(f"{CONSTANT_VELOCITY}: FAILED ({err})")
    return cv


def _record_run(
    suite: SuiteSpec, run: RunSpec, out: Path, folder: Optional[Path], entry: Dict[str, Any], log
) -> Optional[Dict[str, Any]]:
    """The record of a run that finished (``entry``: :func:`_run_one`'s, status ok), written into ``folder`` (None:
    kept in memory only); where it cannot be made or written, the run is marked failed in ``entry``."""
    record = None
    try:
        record = run_record(suite, run, out, entry)
        if folder is not None:
            write_record(folder / f"{run.name}.json", record)
            entry["record"] = str(folder / f"{run.name}.json")
    except Exception as err:  # noqa: BLE001 - as a failed run
        entry["status"] = f"failed: writing its record: {err}"
        log(f"{run.name}: FAILED (writing its record: {err})")
    return record


def _statuses(
    suite: SuiteSpec, out: Path, recorded: _Recorded, done: _Done
) -> Tuple[Dict[str, Dict[str, Any]], Dict[str, Dict[str, Any]]]:
    """``(run name -> status entry, run name -> record)`` in the suite's order, from the runs skipped for their
    record (``recorded``) and the runs run now (``done``)."""
    status: Dict[str, Dict[str, Any]] = {}
    run_records: Dict[str, Dict[str, Any]] = {}
    for run in suite.runs:
        if run.name in recorded:
            path, record = recorded[run.name]
            status[run.name] = _status_from_record(run, out, path, record)
        else:
            status[run.name], record = done[run.name]
        if record is not None:
            run_records[run.name] = record
    return status, run_records


def run_suite(
    suite: SuiteSpec, out: Path, log=print, jobs: Optional[int] = None, records: Optional[Path] = None
) -> Dict[str, Any]:
    """Train and evaluate every run of ``suite`` that is not finished; write tables, curves and results.json.

    ``jobs`` runs go at a time (default ``suite.jobs``); with more than one, each gets
    ``os.cpu_count() // jobs`` threads. The log lines count finished runs as ``[done/total]``.

    ``records``: a folder of records (:mod:`~mtr_kinematic.study.records`; None: none). A run with a record there is
    skipped (``<name>: recorded (skipped)``), any other writes its record when it finishes; constant velocity is
    recorded first unless it has a record. Every record there for this suite's runs is checked before anything runs
    (:class:`~mtr_kinematic.study.records.RecordError`, raised, for a record written with other settings).
    """
    out = Path(out)
    folder = None if records is None else Path(records)
    recorded: _Recorded = {} if folder is None else _recorded_runs(suite, out, folder)
    cv = None if folder is None else _recorded_constant_velocity(suite, out, folder)
    jobs = max(1, int(jobs or suite.jobs))
    threads = max(1, (os.cpu_count() or 1) // jobs) if jobs > 1 else None
    lock = threading.Lock()
    finished = [len(recorded)]
    total = len(suite.runs)

    def say(line: str) -> None:
        with lock:
            log(f"[{finished[0]}/{total} done] {line}")

    for run in suite.runs:
        if run.name in recorded:
            say(f"{run.name}: recorded (skipped; {recorded[run.name][0]})")
    if cv is not None:
        say(f"{CONSTANT_VELOCITY}: recorded (skipped; {cv['record']})")
    elif folder is not None:
        cv = _record_constant_velocity(suite, out, folder, say)

    def work(run: RunSpec) -> tuple:
        entry = _run_one(run, out, suite.gpus, threads, say, suite.conditions)
        record = _record_run(suite, run, out, folder, entry, say) if entry["status"] == "ok" else None
        with lock:
            finished[0] += 1
        say(f"{run.name}: {entry['status']} ({entry['seconds']:.0f} s)")
        return entry, record

    todo = [run for run in suite.runs if run.name not in recorded]
    if jobs == 1:
        results = [work(run) for run in todo]
    else:
        with ThreadPoolExecutor(max_workers=jobs) as pool:
            results = list(pool.map(work, todo))
    status, run_records = _statuses(suite, out, recorded, {run.name: result for run, result in zip(todo, results)})
    return write_reports(suite, out, status, run_records, log, constant_velocity=cv)
