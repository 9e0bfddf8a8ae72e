"""The paper's experiment matrix as suites of runs: (method x data fraction x seed), each evaluated clean and
under three readings of input noise, through the engine's launchers, resumable run by run.

A suite is a list of :class:`RunSpec`. :func:`run_suite` trains every run that has no final checkpoint
(an interrupted run resumes from its own ``ckpt/``; a folder trained with other settings is refused, see
:data:`SPEC_FILE`), evaluates the last checkpoint clean and under each
reading of ``DATA_CONFIG.INPUT_NOISE`` in :data:`READINGS` (``STD`` 1 m, the paper's: the world frame,
the clean frame, velocities consistent with the noisy positions), and, where the in-training evaluation
found a better epoch (lowest ``eval/minADE``), that epoch's checkpoint the same way; it skips evaluations
whose ``eval_metrics.json`` exists, records a failed run and goes on with the others, and finally writes
the tables (``tables.md``; with the verdicts and how many seeds agree at the best and at the last epoch),
the training curves (``curves.png``) and ``results.json`` with every number. Runs live in the engine's
layout under ``OUT/runs/``.

With a records folder (``records``; ``tools/reproduce.py --records``, by default :data:`DEFAULT_RECORDS` of the
suite: ``docs/results/converged/`` for ``converged``), every finished run also writes a small JSON record there,
``<run name>.json`` (:func:`run_record`: its settings, the per-epoch in-training validation metrics, every
evaluation's metrics, per type, calibration and object counts; no weights, no predictions), and constant velocity
(fitted on the suite's training split, evaluated like the models under every condition) writes
``constant_velocity.json`` (:func:`constant_velocity_record`). A run that has a record is not trained nor evaluated
again, even where its run folder is absent (the suite can be finished across machines: the records hold the suite
folder's path as ``<out>``); a record written for other settings is refused (:class:`RecordError`). The tables,
curves and ``results.json`` are built from the records alone (:func:`write_reports`), with constant velocity as
a row.

Suites (:data:`SUITES`):

* ``paper``: WOMD, the 7 methods of ``cfgs/waymo`` x ``100pct`` / ``1pct``, seed 0, the configs'
  schedules, on ``--gpus N`` through ``tools/dist_train.sh`` (one process without ``--gpus``);
* ``cpu``: a miniature on synthetic WOMD that fits 2 CPU cores (a smaller model and set, a short
  schedule that ends settled, 3 seeds, two runs at a time; see :data:`CPU_MINIATURE`), plus, beyond the
  paper (:data:`VARIANTS`, 100pct): F2-F4 with the ``ekf`` variance propagation instead of the printed
  one, F1 and F3 with ``KINEMATICS.RESIDUAL``, and the per-type head of ``cfgs/waymo/mtr_mixed_*.yaml``;
* ``converged``: the same miniature trained to convergence (:data:`CONVERGED`: ten times the scenes, 12 epochs,
  one run at a time), the 7 methods, seeds 0 and 1, and one more reading (:data:`WINDOWED_READING`);
* ``smoke``: two methods for a few iterations on a tiny synthetic set (CI).
"""
from __future__ import annotations

import json
import math
import os
import statistics
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence

from mtr_kinematic.engine.checkpoint import epoch_checkpoint_name, epoch_of, last_epoch_checkpoint

__all__ = ["RunSpec", "SuiteSpec", "SUITES", "METHODS", "VARIANTS", "REFERENCES", "ALL_METHODS", "READINGS",
           "CPU_MINIATURE", "CONVERGED", "WINDOWED_READING", "READING_LABELS", "DEFAULT_RECORDS", "RECORD_SCHEMA",
           "CONSTANT_VELOCITY", "RecordError", "build_suite", "run_suite", "run_record", "constant_velocity_record",
           "scene_figures",
           "load_record", "records_folder", "write_reports", "mean_entry", "best_epoch", "verdicts"]

REPO_ROOT = Path(__file__).resolve().parents[1]
METHODS = ("base", "dkm_uniform", "dkm_learnable", "f1", "f2", "f3", "f4")
#: Beyond the paper: ``name -> (config cfgs/waymo/mtr_<name>_<fraction>.yaml it starts from, extra --set
#: pairs)``. The printed F2/F4 variance recursions are over-confident against Monte Carlo (docs/kinematics.md);
#: ``ekf`` propagates the first-order covariance of the same integrator. ``*_residual`` predict relative to
#: the current state (``KINEMATICS.RESIDUAL``: they start at constant velocity, as F2 and F4 do); ``mixed``
#: is the per-type head (``KINEMATICS.PER_TYPE``) of ``cfgs/waymo/mtr_mixed_*.yaml``.
_RESIDUAL = ("MODEL.MOTION_DECODER.KINEMATICS.RESIDUAL", "True")
VARIANTS: Dict[str, tuple] = {
    **{f"{m}_ekf": (m, ("MODEL.MOTION_DECODER.KINEMATICS.VARIANCE", "ekf")) for m in ("f2", "f3", "f4")},
    **{f"{m}_residual": (m, _RESIDUAL) for m in ("f1", "f3")},
    "mixed": ("mixed", ()),
}
#: What each variant is compared with, paired by seed (``mixed``: the single formulation F1-F4 with the
#: lowest seed-mean minADE, chosen per fraction and per epoch kind).
REFERENCES: Dict[str, str] = {"f2_ekf": "f2", "f3_ekf": "f3", "f4_ekf": "f4", "f1_residual": "f1",
                              "f3_residual": "f3", "mixed": "best single formulation"}
SINGLE_FORMULATIONS = ("f1", "f2", "f3", "f4")
ALL_METHODS = METHODS + tuple(VARIANTS)
NOISE = ["DATA_CONFIG.INPUT_NOISE.ENABLED", "True", "DATA_CONFIG.INPUT_NOISE.STD", "1.0"]
#: The readings of the input noise every run is evaluated under: eval tag -> (label, extra --set pairs).
#: ``noisy`` (the world frame): the agent frame is built from the noisy current position (the frame, hence
#: every rollout's origin, moves with the noise); ``noisy_clean_frame``: the frame from the clean state;
#: ``noisy_consistent_velocity``: the world frame, and velocities (so the kinematic initial state) as finite
#: differences of the noisy positions (docs/dataset.md). The position noise is the same in all three.
READINGS: Dict[str, tuple] = {
    "noisy": ("world frame", tuple(NOISE)),
    "noisy_clean_frame": ("clean frame", tuple(NOISE) + ("DATA_CONFIG.INPUT_NOISE.KEEP_CLEAN_FRAME", "True")),
    "noisy_consistent_velocity": ("consistent velocity",
                                  tuple(NOISE) + ("DATA_CONFIG.INPUT_NOISE.CONSISTENT_VELOCITY", "True")),
}
CONDITIONS: Dict[str, tuple] = {"clean": (), **{k: v[1] for k, v in READINGS.items()}}

#: The CPU miniature's model and schedule (the same for every method, so only the head differs).
CPU_MINIATURE = {
    "model": ["MODEL.CONTEXT_ENCODER.D_MODEL", "64", "MODEL.CONTEXT_ENCODER.NUM_ATTN_LAYERS", "1",
              "MODEL.CONTEXT_ENCODER.NUM_CHANNEL_IN_MLP_AGENT", "64", "MODEL.MOTION_DECODER.D_MODEL", "64",
              "MODEL.MOTION_DECODER.NUM_DECODER_LAYERS", "1", "MODEL.MOTION_DECODER.MAP_D_MODEL", "32",
              "DATA_CONFIG.NUM_OF_SRC_POLYLINES", "256", "MODEL.MOTION_DECODER.NUM_BASE_MAP_POLYLINES", "64",
              "MODEL.MOTION_DECODER.NUM_WAYPOINT_MAP_POLYLINES", "32"],
    # the configs' 1e-4 barely moves a model this small in a few hundred iterations (minADE stays ~11 m); at a
    # constant 3e-3 the last epoch is luck (F3, seed 0: last 3.03 m, best 2.33 m at epoch 7); decayed linearly
    # to 1e-6 over the run, the last epoch is the best one (F3 2.28 m, base 8.28 m; measured against two step
    # decays, see the commit that set it)
    "schedule": ["OPTIMIZATION.LR", "0.003", "OPTIMIZATION.SCHEDULER", "linearLR", "OPTIMIZATION.LR_CLIP", "0.000001"],
    "scenes": {"train": 96, "val": 48},
    "fractions": {"100pct": 1, "10pct": 10},
    "variant_fractions": ("100pct",),
    "epochs": 8, "batch": 4, "seeds": (0, 1, 2),
    "jobs": 2, "workers": 1,
}

#: The converged miniature (``--suite converged``): the same model and LR schedule as :data:`CPU_MINIATURE` on ten
#: times the training scenes and a four times larger validation split, for 12 epochs (2,880 iterations at batch 4),
#: one run at a time on all cores. Sized by the MTR head's learning curve: on 960 scenes its validation minADE
#: falls below half of constant velocity's by epoch 10 and moves by a few per cent over the last epochs
#: (docs/results.md, "The converged suite"), at most 45 minutes a run on 2 cores.
CONVERGED = {
    "model": CPU_MINIATURE["model"],
    "schedule": CPU_MINIATURE["schedule"],
    "scenes": {"train": 960, "val": 192},
    "fractions": {"100pct": 1, "10pct": 10},
    "variant_fractions": ("100pct",),
    "epochs": 12, "batch": 4, "seeds": (0, 1),
    "jobs": 1, "workers": 1,
}
#: The converged suite's extra reading: velocities consistent with the noisy positions over the whole history
#: (``VELOCITY_WINDOW`` 10 steps, 1 s: sigma sqrt(2) m/s per axis at STD 1 m, a tracker-like smoothing) instead of
#: one step (sigma 14 m/s).
WINDOWED_READING = ("noisy_consistent_velocity_w10",
                    ("consistent velocity over 1 s",
                     tuple(NOISE) + ("DATA_CONFIG.INPUT_NOISE.CONSISTENT_VELOCITY", "True",
                                     "DATA_CONFIG.INPUT_NOISE.VELOCITY_WINDOW", "10")))
#: eval tag -> the label the tables give it, for every reading of the noise (:data:`READINGS` and
#: :data:`WINDOWED_READING`)
READING_LABELS: Dict[str, str] = {**{k: v[0] for k, v in READINGS.items()}, WINDOWED_READING[0]: WINDOWED_READING[1][0]}
#: The records folder ``tools/reproduce.py`` gives a suite without ``--records`` (:func:`records_folder`; the other
#: suites: none). :func:`run_suite` itself writes records only where it is given a folder.
DEFAULT_RECORDS: Dict[str, Path] = {"converged": REPO_ROOT / "docs" / "results" / "converged"}


@dataclass(frozen=True)
class RunSpec:
    """One training run and its evaluations."""

    method: str
    fraction: str
    seed: int
    cfg_file: str
    sets: tuple = ()
    epochs: Optional[int] = None
    batch_size: Optional[int] = None
    max_iters: Optional[int] = None
    workers: int = 2

    @property
    def name(self) -> str:
        return f"{self.method}_{self.fraction}_s{self.seed}"

    @property
    def tag(self) -> str:
        return Path(self.cfg_file).stem


@dataclass
class SuiteSpec:
    """A suite: its runs and where their data comes from."""

    name: str
    runs: List[RunSpec] = field(default_factory=list)
    gpus: int = 0
    jobs: int = 1  # runs at a time (CPU: the cores are split between them)
    #: eval tag -> extra --set pairs of every evaluation (default :data:`CONDITIONS`)
    conditions: Dict[str, tuple] = field(default_factory=lambda: dict(CONDITIONS))
    #: synthetic scenes per split (``{"train": n, "val": n}``; None: a real dataset), recorded with every run
    scenes: Optional[Dict[str, int]] = None


def _synthetic(out: Path, train: int, val: int, preset: Optional[str]) -> List[str]:
    from mtr_kinematic.data.workspace import build_synthetic_workspace, workspace_overrides

    ws = build_synthetic_workspace(out / "data", num_train=train, num_val=val, seed=0, workers=2, preset=preset,
                                   progress=True)
    return workspace_overrides(ws)


def _method_config(method: str, fraction: str) -> tuple:
    """(config file, extra --set pairs) of a method or variant."""
    base, extra = VARIANTS.get(method, (method, ()))
    return f"cfgs/waymo/mtr_{base}_{fraction}.yaml", tuple(extra)


def build_suite(name: str, out: Path, gpus: int = 0, methods: Optional[Sequence[str]] = None,
                seeds: Optional[Sequence[int]] = None) -> SuiteSpec:
    """The runs of suite ``name`` (one of :data:`SUITES`); builds the synthetic data it needs.

    ``methods`` defaults to the suite's own (paper, converged: :data:`METHODS`; cpu: those and :data:`VARIANTS`;
    smoke: base and f3). Runs are ordered seed by seed, so an interrupted suite has whole seeds.
    """
    if name not in SUITES:
        raise ValueError(f"--suite must be one of {', '.join(SUITES)}; got {name!r}")
    if methods is not None:
        unknown = [m for m in methods if m not in ALL_METHODS]
        if unknown:
            raise ValueError(f"unknown method(s) {unknown}; allowed: {list(ALL_METHODS)}")
    suite = SuiteSpec(name, gpus=gpus)
    if name == "paper":
        for seed in seeds or (0,):
            for fraction in ("100pct", "1pct"):
                for method in methods or METHODS:
                    cfg, extra = _method_config(method, fraction)
                    suite.runs.append(RunSpec(method, fraction, seed, cfg, extra))
        return suite
    small = CPU_MINIATURE["model"] + CPU_MINIATURE["schedule"]
    if name == "smoke":
        suite.scenes = {"train": 4, "val": 2}
        data = _synthetic(out, suite.scenes["train"], suite.scenes["val"], "simple")
        for seed in seeds or (0,):
            for method in methods or ("base", "f3"):
                cfg, extra = _method_config(method, "100pct")
                suite.runs.append(RunSpec(method, "100pct", seed, cfg, tuple(data + small) + extra, epochs=1,
                                          batch_size=2, max_iters=None))
        return suite
    mini = CONVERGED if name == "converged" else CPU_MINIATURE
    if name == "converged":
        suite.conditions[WINDOWED_READING[0]] = WINDOWED_READING[1][1]
    suite.jobs = 1 if gpus > 1 else mini["jobs"]
    suite.scenes = dict(mini["scenes"])
    data = _synthetic(out, mini["scenes"]["train"], mini["scenes"]["val"], None)
    for seed in seeds or mini["seeds"]:
        for fraction, interval in mini["fractions"].items():
            for method in methods or (METHODS if name == "converged" else ALL_METHODS):
                if method in VARIANTS and fraction not in mini["variant_fractions"] and methods is None:
                    continue
                cfg, extra = _method_config(method, "100pct")  # the fraction is the sampling interval
                sets = tuple(data + small + ["DATA_CONFIG.SAMPLE_INTERVAL.train", str(interval)]) + extra
                suite.runs.append(RunSpec(method, fraction, seed, cfg, sets, epochs=mini["epochs"],
                                          batch_size=mini["batch"], workers=mini["workers"]))
    return suite


SUITES = ("paper", "cpu", "converged", "smoke")


def _run_dir(out: Path, run: RunSpec) -> Path:
    return out / "runs" / "waymo" / run.tag / run.name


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


def _evaluate(run: RunSpec, ckpt: Path, run_dir: Path, common: List[str], gpus: int, logfile: Path,
              threads: Optional[int], log, label: str, conditions: Dict[str, tuple]) -> Dict[str, str]:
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
                raise RuntimeError(f"evaluation ({cond}, epoch {epoch_of(ckpt)}) exited with code {code}; see {logfile}")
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
            raise RuntimeError(f"{run_dir} was trained with other settings ({', '.join(diff)} differ, see {path}); "
                               "give the suite a new --out, or delete that folder to retrain it")
        return
    if last_epoch_checkpoint(run_dir / "ckpt") is not None:
        raise RuntimeError(f"{run_dir} holds checkpoints but no {SPEC_FILE} (trained by an older definition of the "
                           "suite); give the suite a new --out, or delete that folder to retrain it")
    run_dir.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(mine, indent=1))


def _run_one(run: RunSpec, out: Path, gpus: int, threads: Optional[int], log,
             conditions: Optional[Dict[str, tuple]] = None) -> Dict[str, Any]:
    """Train (unless finished) and evaluate one run under every condition, at the last and at the best epoch;
    failures are recorded, not raised."""
    run_dir = _run_dir(out, run)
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
                args += ["--ckpt_save_interval", "1", "--epochs", str(run.epochs),
                         "--max_ckpt_save_num", str(run.epochs)]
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
            entry["evals_best"] = _evaluate(run, best_ckpt, run_dir, common, gpus, logfile, threads, log, "best",
                                            conditions)
        if "evals_best" not in entry:
            entry["evals_best"] = dict(entry["evals"])
    except Exception as err:  # noqa: BLE001 - one failed run must not stop the others
        entry["status"] = f"failed: {err}"
        log(f"{run.name}: FAILED ({err})")
    entry["seconds"] = round(time.monotonic() - t0, 1)
    return entry


RECORD_SCHEMA = "mtr_kinematic.study_record/1"
"""``schema`` of the records :func:`run_record` and :func:`constant_velocity_record` write."""
CONSTANT_VELOCITY = "constant velocity"
"""The name of the constant-velocity baseline in the records and the tables."""
CONSTANT_VELOCITY_RECORD = "constant_velocity.json"
OUT_PLACEHOLDER = "<out>"
"""How a record writes the suite folder (``--out``) in the paths of its settings."""
EVAL_RECORD_KEYS = ("name", "eval_second", "num_modes_for_eval", "has_ground_truth", "input_noise", "num_scenarios",
                    "num_objects", "metrics", "per_type", "object_counts", "calibration")
"""What a record keeps of each ``eval_metrics.json`` (:mod:`mtr_kinematic.evaluation.report`): everything the tables
read; not the flat ``result_dict``, the per-horizon breakdown or the path of the predictions."""


class RecordError(ValueError):
    """A record in the records folder that does not belong to this suite (the message names the file and fields)."""


def records_folder(suite: str, records: Optional[Path] = None) -> Optional[Path]:
    """``records`` if given, else the suite's :data:`DEFAULT_RECORDS` folder (None: no records)."""
    return Path(records) if records is not None else DEFAULT_RECORDS.get(suite)


def _portable(value: Any, out: Path) -> Any:
    """``value`` as JSON (lists for tuples), the suite folder's path in its strings written as
    :data:`OUT_PLACEHOLDER`."""
    value = json.loads(json.dumps(value, default=str))

    def walk(v: Any) -> Any:
        if isinstance(v, str):
            return OUT_PLACEHOLDER if v == str(out) else v.replace(str(out) + os.sep, OUT_PLACEHOLDER + "/")
        if isinstance(v, list):
            return [walk(x) for x in v]
        if isinstance(v, dict):
            return {k: walk(x) for k, x in v.items()}
        return v

    return walk(value)


def _run_settings(suite: SuiteSpec, run: RunSpec, out: Path) -> Dict[str, Any]:
    """What a run was trained with, resolved: config file, ``--set`` pairs, epochs and batch size (the config's where
    the run does not set them), seed, iteration cap, synthetic scenes per split."""
    from mtr_kinematic.config import load_config

    optim = load_config(run.cfg_file, list(run.sets)).OPTIMIZATION
    return _portable({"cfg_file": run.cfg_file, "sets": run.sets, "seed": run.seed,
                      "epochs": optim.NUM_EPOCHS if run.epochs is None else run.epochs,
                      "batch_size": optim.BATCH_SIZE_PER_GPU if run.batch_size is None else run.batch_size,
                      "max_iters": run.max_iters, "scenes": suite.scenes}, out)


def _eval_content(path: Path) -> Dict[str, Any]:
    """The :data:`EVAL_RECORD_KEYS` of the evaluation record at ``path``."""
    record = json.loads(Path(path).read_text())
    return {k: record.get(k) for k in EVAL_RECORD_KEYS}


def _eval_scalars(run_dir: Path) -> Dict[str, List[List[float]]]:
    """Every in-training ``eval/*`` scalar of ``run_dir/tensorboard``: ``tag -> [[epoch, value], ...]`` (7
    significant digits, tensorboard's float32)."""
    from mtr_kinematic.visualization.curves import read_scalars

    board = Path(run_dir) / "tensorboard"
    if not board.is_dir():
        return {}
    return {tag: [[int(e), float(f"{v:.7g}")] for e, v in points] for tag, points in read_scalars(board).items()
            if tag.startswith("eval/")}


def run_record(suite: SuiteSpec, run: RunSpec, out: Path, entry: Mapping[str, Any]) -> Dict[str, Any]:
    """The record of a finished run (``entry``: :func:`_run_one`'s, status ok), as :func:`load_record` reads it::

        {"schema": RECORD_SCHEMA, "kind": "run", "suite": str, "name": run name,
         "spec": the RunSpec (asdict; the suite folder as "<out>"),
         "settings": {cfg_file, sets, seed, epochs, batch_size, max_iters, scenes} (resolved),
         "epochs": {"last": int, "best": int},      # best: the lowest in-training eval/minADE
         "curves": {"eval/<key>": [[epoch, value], ...], ...},   # every in-training validation scalar
         "evals": {condition: eval record},         # the last epoch, every condition of the suite
         "evals_best": {condition: eval record},    # the best epoch; absent where it is the last
         "seconds": float, "gpus": int, "created": ISO-8601 UTC}

    An eval record is the :data:`EVAL_RECORD_KEYS` of that evaluation's ``eval_metrics.json``.
    """
    record: Dict[str, Any] = {
        "schema": RECORD_SCHEMA, "kind": "run", "suite": suite.name, "name": run.name,
        "spec": _portable(asdict(run), out), "settings": _run_settings(suite, run, out), "epochs": entry["epochs"],
        "curves": _eval_scalars(Path(entry["run_dir"])),
        "evals": {c: _eval_content(p) for c, p in entry["evals"].items()},
    }
    if entry["epochs"]["best"] != entry["epochs"]["last"]:
        record["evals_best"] = {c: _eval_content(p) for c, p in entry["evals_best"].items()}
    record.update(seconds=entry.get("seconds"), gpus=suite.gpus, created=_now())
    return json.loads(json.dumps(record))


def _now() -> str:
    import datetime

    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def _constant_velocity_source(suite: SuiteSpec) -> RunSpec:
    """The run whose data settings constant velocity uses: the first on the whole training split (100pct)."""
    return next((r for r in suite.runs if r.fraction == "100pct"), suite.runs[0])


def _constant_velocity_settings(suite: SuiteSpec, out: Path) -> Dict[str, Any]:
    from mtr_kinematic.config import load_config

    run = _constant_velocity_source(suite)
    return _portable({"data_config": load_config(run.cfg_file, list(run.sets)).DATA_CONFIG, "scenes": suite.scenes,
                      "sigma": "isotropic, per type and future step, ML fit on the training split (clean inputs)",
                      "num_modes_for_eval": 1}, out)


def constant_velocity_record(suite: SuiteSpec, out: Path, log=print) -> Dict[str, Any]:
    """Constant velocity on the suite's validation split (:func:`~mtr_kinematic.evaluation.baselines.
    evaluate_constant_velocity`: its sigma fitted on the suite's whole training split, evaluated under every
    condition of the suite, as the models are), as a record::

        {"schema": RECORD_SCHEMA, "kind": "constant_velocity", "suite": str, "name": CONSTANT_VELOCITY,
         "settings": {"data_config": DATA_CONFIG (the suite folder as "<out>"), "scenes", "sigma",
                      "num_modes_for_eval"},
         "sigma": {"ALL" | "TYPE_...": [80 sigma in m, steps 1..80]},
         "evals": {condition: eval record (EVAL_RECORD_KEYS)}, "seconds": float, "created": ISO-8601 UTC}
    """
    from mtr_kinematic.config import load_config
    from mtr_kinematic.evaluation.baselines import evaluate_constant_velocity, sigma_to_json

    t0 = time.monotonic()
    run = _constant_velocity_source(suite)
    log(f"{CONSTANT_VELOCITY}: fitting on the training split, evaluating ({', '.join(suite.conditions)})")
    sigma, evals = evaluate_constant_velocity(
        load_config(run.cfg_file, list(run.sets)).DATA_CONFIG,
        {c: load_config(run.cfg_file, [*run.sets, *extra]).DATA_CONFIG for c, extra in suite.conditions.items()},
        CONSTANT_VELOCITY)
    record = {"schema": RECORD_SCHEMA, "kind": "constant_velocity", "suite": suite.name, "name": CONSTANT_VELOCITY,
              "settings": _constant_velocity_settings(suite, out), "sigma": sigma_to_json(sigma),
              "evals": {c: {k: rec.get(k) for k in EVAL_RECORD_KEYS} for c, rec in evals.items()},
              "seconds": round(time.monotonic() - t0, 1), "created": _now()}
    return json.loads(json.dumps(record))


def _dumps(value: Any, indent: int = 0) -> str:
    """JSON with one key a line and every list on one line (a record stays small and diffs line by line)."""
    if isinstance(value, dict) and value:
        pad = " " * (indent + 1)
        items = [f"{pad}{json.dumps(str(k))}: {_dumps(v, indent + 1)}" for k, v in value.items()]
        return "{\n" + ",\n".join(items) + "\n" + " " * indent + "}"
    return json.dumps(value, allow_nan=False)


def _write_record(path: Path, record: Mapping[str, Any]) -> None:
    from mtr_kinematic.utils.atomic import atomic_open

    with atomic_open(path) as f:
        f.write((_dumps(record) + "\n").encode())


_ABSENT = "(absent)"


def _differences(theirs: Any, mine: Any, where: str = "") -> List[str]:
    """The fields (dotted paths) in which a record's ``theirs`` differs from ``mine``, each with both values."""
    if isinstance(theirs, dict) and isinstance(mine, dict):
        return [d for k in sorted(set(theirs) | set(mine), key=str)
                for d in _differences(theirs.get(k, _ABSENT), mine.get(k, _ABSENT), f"{where}{k}.")]
    if theirs == mine:
        return []

    def short(v: Any) -> str:
        text = v if v is _ABSENT else json.dumps(v)
        return text if len(text) <= 80 else text[:77] + "..."

    return [f"{where[:-1]} ({short(theirs)} in the record, {short(mine)} in this suite)"]


def load_record(path: Path, expected: Mapping[str, Any], conditions: Sequence[str]) -> Dict[str, Any]:
    """The record at ``path``, checked: each key of ``expected`` (e.g. ``spec``, ``settings``) must hold the same
    value, and ``evals`` (and ``evals_best``, where present) an evaluation for every one of ``conditions``.

    Raises :class:`RecordError` naming the file and every field that differs or is missing.
    """
    path = Path(path)
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise RecordError(f"{path}: not a readable study record ({err})") from err
    if not isinstance(record, dict):
        raise RecordError(f"{path}: not a study record (a JSON object with schema {RECORD_SCHEMA!r})")
    wrong = _differences({k: record.get(k, _ABSENT) for k in expected}, dict(expected))
    for key in ("evals", "evals_best"):
        if key in record or key == "evals":
            evals = record.get(key) if isinstance(record.get(key), dict) else {}
            wrong += [f"{key}.{c} (absent in the record, evaluated in this suite)" for c in conditions
                      if c not in evals]
    if wrong:
        raise RecordError(f"{path} was written for other settings than this suite's: {'; '.join(wrong)}. Delete it "
                          "to run it again with this suite's settings, or give the suite the settings it was written "
                          "with (another --records folder keeps both)")
    return record


def _load_run_record(suite: SuiteSpec, run: RunSpec, out: Path, path: Path) -> Dict[str, Any]:
    expected = {"schema": RECORD_SCHEMA, "kind": "run", "name": run.name, "spec": _portable(asdict(run), out),
                "settings": _run_settings(suite, run, out)}
    return load_record(path, expected, list(suite.conditions))


def _load_constant_velocity(suite: SuiteSpec, out: Path, path: Path) -> Dict[str, Any]:
    expected = {"schema": RECORD_SCHEMA, "kind": "constant_velocity", "name": CONSTANT_VELOCITY,
                "settings": _constant_velocity_settings(suite, out)}
    return load_record(path, expected, list(suite.conditions))


def _status_from_record(run: RunSpec, out: Path, path: Path, record: Mapping[str, Any]) -> Dict[str, Any]:
    """The status entry of a run skipped for its record (no evaluation paths: the record holds them)."""
    return {"spec": asdict(run), "run_dir": str(_run_dir(out, run)), "status": "ok", "epochs": record["epochs"],
            "record": str(path), "skipped": "record", "seconds": 0.0}


def run_suite(suite: SuiteSpec, out: Path, log=print, jobs: Optional[int] = None,
              records: Optional[Path] = None) -> Dict[str, Any]:
    """Train and evaluate every run of ``suite`` that is not finished; write tables, curves and results.json.

    ``jobs`` runs go at a time (default ``suite.jobs``); with more than one, each gets
    ``os.cpu_count() // jobs`` threads. The log lines count finished runs as ``[done/total]``.

    ``records``: a folder of records (module docstring; None: none). A run with a record there is skipped
    (``<name>: recorded (skipped)``), any other writes its record when it finishes; constant velocity is recorded
    first unless it has a record. Every record there for this suite's runs is checked before anything runs
    (:class:`RecordError`, raised, for a record written with other settings).
    """
    out = Path(out)
    folder = None if records is None else Path(records)
    recorded: Dict[str, tuple] = {}  # run name -> (path, record)
    cv: Optional[Dict[str, Any]] = None
    if folder is not None:
        for run in suite.runs:
            path = folder / f"{run.name}.json"
            if path.is_file():
                recorded[run.name] = (path, _load_run_record(suite, run, out, path))
        cv_path = folder / CONSTANT_VELOCITY_RECORD
        if cv_path.is_file():
            cv = {"status": "ok", "record": str(cv_path), "content": _load_constant_velocity(suite, out, cv_path)}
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
        cv = {"record": str(folder / CONSTANT_VELOCITY_RECORD)}
        try:
            cv["content"] = constant_velocity_record(suite, out, say)
            _write_record(folder / CONSTANT_VELOCITY_RECORD, cv["content"])
            cv["status"] = "ok"
        except Exception as err:  # noqa: BLE001 - the baseline must not stop the runs
            cv = {"status": f"failed: {err}", "record": None}
            say(f"{CONSTANT_VELOCITY}: FAILED ({err})")

    def work(run: RunSpec) -> tuple:
        entry, record = _run_one(run, out, suite.gpus, threads, say, suite.conditions), None
        if entry["status"] == "ok":
            try:
                record = run_record(suite, run, out, entry)
                if folder is not None:
                    _write_record(folder / f"{run.name}.json", record)
                    entry["record"] = str(folder / f"{run.name}.json")
            except Exception as err:  # noqa: BLE001 - as a failed run
                entry["status"] = f"failed: writing its record: {err}"
                say(f"{run.name}: FAILED (writing its record: {err})")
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
    done = {run.name: result for run, result in zip(todo, results)}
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
    return write_reports(suite, out, status, run_records, log, constant_velocity=cv)


def _mean_spread(values: List[float]) -> Dict[str, Optional[float]]:
    vals = [v for v in values if v is not None and math.isfinite(v)]
    if not vals:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": statistics.mean(vals), "std": statistics.stdev(vals) if len(vals) > 1 else 0.0, "n": len(vals)}


def _mean_tree(values: List[Any]) -> Any:
    """Element-wise mean of equally shaped JSON trees: numbers are averaged (NaN/None skipped), dicts by key,
    anything else is taken from the first."""
    first = values[0]
    if isinstance(first, dict):
        keys = [k for k in first if all(isinstance(v, dict) and k in v for v in values)]
        return {k: _mean_tree([v[k] for v in values]) for k in keys}
    if isinstance(first, (int, float)) and not isinstance(first, bool):
        nums = [float(v) for v in values if isinstance(v, (int, float)) and math.isfinite(v)]
        return statistics.mean(nums) if nums else float("nan")
    return first


def mean_entry(entries: Sequence[Any], name: str) -> Any:
    """One :class:`~mtr_kinematic.evaluation.tables.EvalEntry` whose metrics, per-type metrics and
    calibration are the means over ``entries`` (e.g. the seeds of a method), so every table applies to it."""
    from mtr_kinematic.evaluation.tables import EvalEntry

    if not entries:
        raise ValueError(f"no evaluations to average for {name!r}")
    record = dict(entries[0].record)
    for key in ("metrics", "per_type", "calibration"):
        parts = [e.record.get(key) for e in entries]
        if all(isinstance(p, dict) for p in parts):
            record[key] = _mean_tree(parts)
    if isinstance(record.get("calibration"), dict):
        record["calibration"]["available"] = all((e.record.get("calibration") or {}).get("available") for e in entries)
    record["name"], record["seeds"] = name, len(entries)
    return EvalEntry(name, record)


def _spread_table(groups: Dict[str, List[Any]], cond: str, fixed: Optional[Mapping[str, Any]] = None) -> Any:
    """Seed means and spreads per method; ``fixed``: ``name -> EvalEntry`` of a baseline without seeds, one row each
    (its value alone)."""
    from mtr_kinematic.evaluation.tables import METRICS, Table

    rows = []
    for method, entries in groups.items():
        row = [method, str(len(entries))]
        for m in METRICS:
            s = _mean_spread([e.metric(m) for e in entries])
            row.append("-" if s["mean"] is None else f"{s['mean']:.4f} ± {s['std']:.4f}")
        rows.append(row)
    for name, entry in (fixed or {}).items():
        rows.append([name, "-"] + ["-" if entry.metric(m) is None else f"{entry.metric(m):.4f}" for m in METRICS])
    return Table(f"Mean ± standard deviation over seeds ({cond} inputs; average over the three types)",
                 ["Method", "seeds", *METRICS], rows)


def _paired_change_table(groups: Dict[str, List[Any]], seeds: Dict[str, List[int]], baseline: str = "base",
                         cls: Optional[str] = None, pairs: Optional[Dict[str, str]] = None) -> Any:
    """Per seed, each method against ``baseline`` (or, with ``pairs``, ``method -> its baseline``) of the same
    seed (same data order): the change in %, mean ± std over seeds and in how many seeds the method was better."""
    from mtr_kinematic.evaluation.tables import METRICS, Table, percent_change

    pairs = pairs or {m: baseline for m in groups if m != baseline}
    rows = []
    for method, ref in pairs.items():
        if method not in groups or ref not in groups:
            continue
        base = dict(zip(seeds[ref], groups[ref]))
        row = [method if ref == baseline else f"{method} vs {ref}"]
        for m in METRICS:
            changes = [percent_change(e.metric(m, cls), base[s].metric(m, cls))
                       for s, e in zip(seeds[method], groups[method]) if s in base]
            changes = [c for c in changes if c is not None]
            st = _mean_spread(changes)
            better = sum((c > 0) == (m == "mAP") and c != 0 for c in changes)
            row.append("-" if st["mean"] is None else f"{st['mean']:+.1f}% ± {st['std']:.1f} ({better}/{st['n']} better)")
        rows.append(row)
    who = "its own" if len(set(pairs.values())) > 1 else baseline
    return Table(f"{cls.capitalize() if cls else 'Average over types'}: change against {who} paired by seed "
                 "(%, mean ± std over seeds; mAP higher is better, the others lower)", ["Method", *METRICS], rows)


_COUNTS = {1: "one", 2: "two", 3: "three", 4: "four", 5: "five", 6: "six"}


def _readings_table(clean: Dict[str, List[Any]], noisy: Dict[str, Dict[str, List[Any]]], cls: Optional[str] = None,
                    epoch: str = "last") -> Any:
    """Per run, ``100 * (noisy - clean) / clean`` under each reading of ``noisy`` (``reading -> method ->
    [EvalEntry]``) side by side; mean ± std over the seeds."""
    from mtr_kinematic.evaluation.tables import METRICS, Table, percent_change

    rows = []
    for method in clean:
        row = [method]
        for m in METRICS:
            for cond in noisy:
                pairs = zip(clean[method], noisy[cond].get(method, []))
                st = _mean_spread([percent_change(n.metric(m, cls), c.metric(m, cls)) for c, n in pairs])
                row.append("-" if st["mean"] is None else f"{st['mean']:+.1f}% ± {st['std']:.1f}")
        rows.append(row)
    labels = [READING_LABELS.get(c, c) for c in noisy]
    return Table(f"{cls.capitalize() if cls else 'Average over types'}: degradation under input noise per run at the "
                 f"{epoch} epoch, {_COUNTS.get(len(labels), len(labels))} readings side by side ({', '.join(labels)}; "
                 "noisy vs clean, %, mean ± std over seeds)", ["Method"] + [lab for _ in METRICS for lab in labels],
                 rows, groups=[(m, len(labels)) for m in METRICS])


def _readings_metres_table(clean: Dict[str, List[Any]], noisy: Dict[str, Dict[str, List[Any]]]) -> Any:
    """minADE in metres, seed means: clean and under each reading of ``noisy``."""
    from mtr_kinematic.evaluation.tables import Table

    def mean(entries):
        st = _mean_spread([e.metric("minADE") for e in entries])
        return "-" if st["mean"] is None else f"{st['mean']:.3f}"

    rows = [[m, mean(clean[m])] + [mean(noisy[c].get(m, [])) for c in noisy] for m in clean]
    return Table("minADE (m, seed means; average over types) clean and under each reading of the noise",
                 ["Method", "clean"] + [READING_LABELS.get(c, c) for c in noisy], rows)


def _better(metric: str, value: Optional[float], ref: Optional[float]) -> Optional[bool]:
    if value is None or ref is None:
        return None
    return value > ref if metric == "mAP" else value < ref


def _agreement(method: List[Any], ref: List[Any], seeds_m: List[int], seeds_r: List[int], metric: str,
               cls: Optional[str] = None) -> tuple:
    """(seeds where ``method`` beats ``ref`` in ``metric``, paired seeds)."""
    base = dict(zip(seeds_r, ref))
    outcomes = [_better(metric, e.metric(metric, cls), base[s].metric(metric, cls)) for s, e in zip(seeds_m, method)
                if s in base]
    outcomes = [o for o in outcomes if o is not None]
    return sum(outcomes), len(outcomes)


def _noise_agreement(clean_m, noisy_m, clean_r, noisy_r, seeds_m, seeds_r, metric: str = "minADE") -> tuple:
    """(seeds where ``method`` degrades less than ``ref`` in ``metric`` under a reading, paired seeds)."""
    from mtr_kinematic.evaluation.tables import percent_change

    ref = {s: percent_change(n.metric(metric), c.metric(metric)) for s, c, n in zip(seeds_r, clean_r, noisy_r)}
    outcomes = []
    for s, c, n in zip(seeds_m, clean_m, noisy_m):
        mine = percent_change(n.metric(metric), c.metric(metric))
        if s in ref and mine is not None and ref[s] is not None:
            outcomes.append(mine < ref[s])
    return sum(outcomes), len(outcomes)


def _verdict(last: tuple, best: tuple) -> str:
    (a, n), (b, m) = last, best
    if n == 0 or m == 0:
        return "not measured"
    if a == n and b == m:
        return "holds (every seed, best and last epoch)"
    if a == n:
        return "last epoch only"
    if b == m:
        return "best epoch only"
    if a == 0 and b == 0:
        return "reversed (no seed, either epoch)"
    if 2 * a > n and 2 * b > m:
        return "most seeds, not all"
    return "does not hold"


def _best_single(groups: Dict[str, List[Any]]) -> Optional[str]:
    means = {m: _mean_spread([e.metric("minADE") for e in groups[m]])["mean"] for m in SINGLE_FORMULATIONS
             if m in groups}
    means = {m: v for m, v in means.items() if v is not None}
    return min(means, key=means.get) if means else None


def verdicts(last: Dict[str, Dict[str, List[Any]]], best: Dict[str, Dict[str, List[Any]]],
             seeds: Dict[str, List[int]]) -> List[Dict[str, Any]]:
    """The claims a suite tests, each with how many seeds agree at the last and at the best epoch.

    ``last`` / ``best``: ``condition -> method -> [EvalEntry per seed]`` (``clean`` and readings of the noise),
    ``seeds``: ``method -> [seed per entry]``. Claims: every method against ``base`` (minADE lower, mAP
    higher; clean inputs), every variant against its :data:`REFERENCES` entry (``mixed``: the best single
    formulation, chosen per epoch kind), and every method degrading less than ``base`` in minADE under each
    reading of the noise in ``last`` (labels :data:`READING_LABELS`). Returns rows ``{claim, reading, metric,
    last: [agree, n], best: [agree, n], verdict}``.
    """
    rows: List[Dict[str, Any]] = []
    methods = list(last["clean"])

    def add(claim, reading, metric, a, b):
        rows.append({"claim": claim, "reading": reading, "metric": metric, "last": list(a), "best": list(b),
                     "verdict": _verdict(a, b)})

    pairs = [(m, "base") for m in methods if m != "base" and "base" in methods]
    for m, ref in REFERENCES.items():
        if m not in methods:
            continue
        if m == "mixed":
            ref_last, ref_best = _best_single(last["clean"]), _best_single(best["clean"])
            if ref_last is None:
                continue
            for metric in ("minADE", "mAP"):
                a = _agreement(last["clean"][m], last["clean"][ref_last], seeds[m], seeds[ref_last], metric)
                b = _agreement(best["clean"][m], best["clean"][ref_best], seeds[m], seeds[ref_best], metric)
                name = ref_last if ref_last == ref_best else f"{ref_last} (last) / {ref_best} (best)"
                add(f"mixed better than the best single formulation, {name}", "clean", metric, a, b)
        elif ref in methods:
            pairs.append((m, ref))
    for m, ref in pairs:
        for metric in ("minADE", "mAP"):
            a = _agreement(last["clean"][m], last["clean"][ref], seeds[m], seeds[ref], metric)
            b = _agreement(best["clean"][m], best["clean"][ref], seeds[m], seeds[ref], metric)
            add(f"{m} better than {ref}", "clean", metric, a, b)
    if "base" in methods:
        for cond in [c for c in last if c != "clean"]:
            label = READING_LABELS.get(cond, cond)
            for m in methods:
                if m == "base" or m not in last[cond]:
                    continue
                a = _noise_agreement(last["clean"][m], last[cond][m], last["clean"]["base"], last[cond]["base"],
                                     seeds[m], seeds["base"])
                b = _noise_agreement(best["clean"][m], best[cond][m], best["clean"]["base"], best[cond]["base"],
                                     seeds[m], seeds["base"])
                add(f"{m} degrades less than base", label, "minADE", a, b)
    return rows


def _verdict_table(rows: List[Dict[str, Any]], noise: bool) -> Any:
    from mtr_kinematic.evaluation.tables import Table

    sel = [r for r in rows if (r["reading"] != "clean") == noise]
    body = [[r["claim"], r["reading"], r["metric"], f"{r['last'][0]}/{r['last'][1]}", f"{r['best'][0]}/{r['best'][1]}",
             r["verdict"]] for r in sel]
    what = "robustness to input noise (minADE degradation against base's, per reading)" if noise else \
        "accuracy (clean inputs)"
    return Table(f"Verdicts, {what}: seeds in which the claim holds, at the last epoch and at each run's best epoch "
                 "(lowest in-training minADE)", ["Claim", "reading", "metric", "last epoch", "best epoch", "verdict"],
                 body)


def _curve_table(curves: Dict[str, Dict[str, Any]], key: str = "eval/minADE") -> tuple:
    """``curves``: ``method -> {key -> Curve}`` (:func:`~mtr_kinematic.visualization.curves.mean_curves`)."""
    from mtr_kinematic.evaluation.tables import Table

    per_method = {m: c.get(key, []) for m, c in curves.items()}
    epochs = sorted({p[0] for c in per_method.values() for p in c})
    rows = [[m] + [next((f"{p[1]:.2f}" for p in c if p[0] == ep), "-") for ep in epochs]
            + [f"{statistics.mean(p[1] for p in c):.2f}" if c else "-"] for m, c in per_method.items()]
    table = Table(f"{key} during training, mean over seeds, by epoch (last column: mean over the epochs, lower is "
                  "faster convergence)", ["Method"] + [f"ep {e}" for e in epochs] + ["mean"], rows)
    return table, {m: [{"epoch": p[0], "mean": p[1], "min": p[2], "max": p[3], "n": p[4]} for p in c]
                   for m, c in per_method.items()}


def _method_title(method: str) -> str:
    """How figures name a method: ``base`` is the MTR head, ``f2`` the F2 head; others as they are spelled."""
    return "MTR head" if method == "base" else f"{method.upper()} head" if method in ("f1", "f2", "f3", "f4") else method


def scene_figures(suite: SuiteSpec, out: Path, ids: Sequence[str], methods: Sequence[str] = ("base", "f2"),
                  fraction: str = "100pct", seed: int = 0, records: Optional[Path] = None,
                  fig_dir: Optional[Path] = None) -> List[Path]:
    """The validation scenes ``ids`` drawn side by side for constant velocity and each of ``methods`` (the
    ``fraction`` / ``seed`` run, its last epoch, clean inputs): ``<fig_dir or out/scenes>/<id>.png``, world frame.

    The runs' clean predictions are read from their folders under ``out`` (a run known only by its record has none);
    constant velocity predicts the same split with the sigma of its record in ``records`` (fitted again without one).

    Raises:
        ValueError: a method or fraction the suite has no run of, or a scenario not in the validation split.
        FileNotFoundError: a run without its last epoch's clean predictions (names the file and the command).
    """
    from mtr_kinematic.config import load_config
    from mtr_kinematic.evaluation import load_result_file
    from mtr_kinematic.evaluation.baselines import (constant_velocity_predictions, dataset_scene_samples,
                                                    fit_isotropic_sigma, sigma_from_json)
    from mtr_kinematic.visualization.scenario import plot_side_by_side

    models = []  # every run's predictions are found before constant velocity predicts the split
    for method in methods:
        run = next((r for r in suite.runs if (r.method, r.fraction, r.seed) == (method, fraction, seed)), None)
        if run is None:
            raise ValueError(f"suite {suite.name} has no run of method {method!r} at {fraction}, seed {seed}; "
                             f"its runs: {sorted(r.name for r in suite.runs)}")
        run_dir = _run_dir(out, run)
        ckpt = last_epoch_checkpoint(run_dir / "ckpt") if (run_dir / "ckpt").is_dir() else None
        result = None if ckpt is None else run_dir / "eval" / f"epoch_{epoch_of(ckpt)}" / "clean" / "result.pkl"
        if result is None or not result.is_file():
            raise FileNotFoundError(
                f"{run.name}: no clean predictions of its last epoch under {run_dir}; train and evaluate it first "
                f"(python tools/reproduce.py --suite {suite.name} --out {out} --methods {method} --seeds {seed})")
        models.append((f"{_method_title(method)}, {epoch_of(ckpt)} epochs ({suite.name} suite)", result))
    source = _constant_velocity_source(suite)
    data_cfg = load_config(source.cfg_file, list(source.sets)).DATA_CONFIG
    cv_path = None if records is None else Path(records) / CONSTANT_VELOCITY_RECORD
    sigma = (sigma_from_json(json.loads(cv_path.read_text())["sigma"]) if cv_path is not None and cv_path.is_file()
             else fit_isotropic_sigma(dataset_scene_samples(data_cfg, training=True)))
    panels = [("constant velocity (sigma fitted on training)",
               constant_velocity_predictions(dataset_scene_samples(data_cfg, training=False), sigma)),
              *[(title, load_result_file(path)) for title, path in models]]
    scenes_dir = Path(data_cfg.DATA_ROOT) / data_cfg.SPLIT_DIR["test"]
    return plot_side_by_side(panels, fig_dir or out / "scenes", scenes_dir, ids=ids)


def write_reports(suite: SuiteSpec, out: Path, status: Dict[str, Dict[str, Any]], records: Mapping[str, Mapping],
                  log=print, constant_velocity: Optional[Mapping[str, Any]] = None) -> Dict[str, Any]:
    """``tables.md`` (per fraction: seed means and spreads at the last and at the best epoch, change against
    base, the variants against their references, the noise degradation under each reading, calibration,
    minADE by epoch, the verdicts with how many seeds agree; then every run), ``curves.png`` and
    ``results.json``, from the records alone.

    ``status``: run name -> :func:`run_suite`'s status entry; ``records``: run name -> :func:`run_record` of every
    finished run (status ok); ``constant_velocity``: ``{"status", "record" (path), "content"
    (:func:`constant_velocity_record`)}`` or None: with a content, constant velocity is a row of the tables of
    absolute numbers, readings and calibration, and each method's seed mean is compared with it.
    """
    from mtr_kinematic.evaluation import tables
    from mtr_kinematic.evaluation.tables import EvalEntry
    from mtr_kinematic.visualization.curves import DEFAULT_EVAL_KEYS, mean_scalar_curves, plot_mean_curves

    done = {k: v for k, v in status.items() if v["status"] == "ok"}
    missing = [k for k in done if k not in records]
    if missing:
        raise ValueError(f"write_reports: no record of the finished run(s) {missing}")
    cv_record = (constant_velocity or {}).get("content")
    cv = {c: EvalEntry(CONSTANT_VELOCITY, rec) for c, rec in cv_record["evals"].items()} if cv_record else {}
    results: Dict[str, Any] = {"suite": suite.name, "runs": status, "aggregate": {}, "curves_by_epoch": {},
                               "verdicts": {}, "readings": {c: READING_LABELS.get(c, c) for c in suite.conditions
                                                            if c != "clean"}}
    if constant_velocity is not None:
        results["constant_velocity"] = {
            "status": constant_velocity.get("status"), "record": constant_velocity.get("record"),
            **{c: {x: e.metric(x) for x in tables.METRICS} for c, e in cv.items()},
            **({"calibration_clean": {key: cv["clean"].calibration(key) for _, key in tables.CALIBRATION_COLUMNS}}
               if "clean" in cv else {})}
    md: List[str] = [f"# Suite {suite.name}: {len(done)} of {len(status)} runs finished\n"]
    per_run: List[str] = ["# Every run\n"]
    panels: Dict[str, Dict[str, Any]] = {}  # fraction -> method -> eval key -> curve over the seeds
    order = {m: i for i, m in enumerate(ALL_METHODS)}

    def entries(names: List[str], cond: str, epoch: str) -> List[Any]:
        return [EvalEntry(k, records[k].get("evals_best", records[k]["evals"])[cond] if epoch == "best"
                          else records[k]["evals"][cond]) for k in names]

    def with_cv(groups: Dict[str, List[Any]], cond: str) -> Dict[str, List[Any]]:
        return {**groups, CONSTANT_VELOCITY: [cv[cond]]} if cond in cv else groups

    for fraction in sorted({v["spec"]["fraction"] for v in done.values()}):
        names = [k for k, v in done.items() if v["spec"]["fraction"] == fraction]
        methods = sorted({done[k]["spec"]["method"] for k in names}, key=lambda m: order.get(m, len(order)))
        by = {m: [k for k in names if done[k]["spec"]["method"] == m] for m in methods}
        conds = [c for c in suite.conditions if all(c in records[k]["evals"] for k in names)]
        last = {c: {m: entries(ks, c, "last") for m, ks in by.items()} for c in conds}
        best = {c: {m: entries(ks, c, "best") for m, ks in by.items()} for c in conds}
        clean, noisy = last["clean"], last.get("noisy")
        readings = {c: last[c] for c in conds if c != "clean"}
        seeds = {m: [done[k]["spec"]["seed"] for k in ks] for m, ks in by.items()}
        mean_clean = [mean_entry(clean[m], m) for m in methods]
        fixed = {CONSTANT_VELOCITY: cv["clean"]} if "clean" in cv else None
        md.append(f"## {fraction}\n")
        md.append(_spread_table(clean, "clean", fixed).to_markdown())
        best_epochs = {m: [done[k].get("epochs", {}).get("best") for k in ks] for m, ks in by.items()}
        spread_best = _spread_table(best["clean"], "clean", fixed)
        spread_best.caption = spread_best.caption.replace("over seeds", "over seeds at each run's best epoch")
        spread_best.columns.insert(2, "best epochs")
        for row in spread_best.rows:
            row.insert(2, ", ".join(str(e) for e in best_epochs[row[0]]) if row[0] in best_epochs else "-")
        md.append(spread_best.to_markdown())
        if noisy is not None:
            md.append(_spread_table(noisy, "noisy (world frame)",
                                    {CONSTANT_VELOCITY: cv["noisy"]} if "noisy" in cv else None).to_markdown())
        if "base" in methods:
            for cls in (None, "VEHICLE"):
                md.append(_paired_change_table(clean, seeds, "base", cls).to_markdown())
            seed_means = tables.change_table(mean_clean, "base")
            seed_means.caption = "Seed means: " + seed_means.caption[0].lower() + seed_means.caption[1:]
            md.append(seed_means.to_markdown())
        if "clean" in cv:
            against = tables.change_table([*mean_clean, cv["clean"]], CONSTANT_VELOCITY)
            against.caption = ("Seed means against constant velocity on the same validation split: "
                               + against.caption[0].lower() + against.caption[1:])
            md.append(against.to_markdown())
        variants = {m: REFERENCES[m] for m in methods if m in REFERENCES and REFERENCES[m] in methods}
        single = _best_single(clean)
        if "mixed" in methods and single is not None:
            variants["mixed"] = single
        if variants:
            for cls in (None, "VEHICLE"):
                md.append(_paired_change_table(clean, seeds, cls=cls, pairs=variants).to_markdown())
        if readings:
            shown = {c: with_cv(r, c) for c, r in readings.items()}
            md.append(_readings_metres_table(with_cv(clean, "clean"), shown).to_markdown())
            for cls in (None, "VEHICLE"):
                md.append(_readings_table(with_cv(clean, "clean"), shown, cls).to_markdown())
            md.append(_readings_table(with_cv(best["clean"], "clean"), {c: with_cv(best[c], c) for c in readings},
                                      None, "best").to_markdown())
        with_baseline = [*mean_clean, *([cv["clean"]] if "clean" in cv else [])]
        if any(e.calibration("nll_mixture") is not None for e in with_baseline):
            md.append(tables.calibration_table(with_baseline).to_markdown())
        panels[fraction] = {m: mean_scalar_curves([records[k]["curves"] for k in ks], DEFAULT_EVAL_KEYS)
                            for m, ks in by.items()}
        curve_md, curve_json = _curve_table(panels[fraction])
        md.append(curve_md.to_markdown())
        results["curves_by_epoch"][fraction] = curve_json
        rows = verdicts(last, best, seeds)
        results["verdicts"][fraction] = rows
        for noise_rows in (False, True):
            if any((r["reading"] != "clean") == noise_rows for r in rows):
                md.append(_verdict_table(rows, noise_rows).to_markdown())
        flat_clean = [e for m in methods for e in clean[m]] + ([cv["clean"]] if "clean" in cv else [])
        per_run.append(f"## {fraction}\n")
        per_run.append(tables.absolute_table(flat_clean).to_markdown())
        if any(e.calibration("nll_mixture") is not None for e in flat_clean):
            per_run.append(tables.calibration_table(flat_clean).to_markdown())
        for m, e_clean in zip(methods, mean_clean):
            agg = {
                "seeds": seeds[m],
                "epochs": [done[k].get("epochs") for k in by[m]],
                **{c: {x: _mean_spread([e.metric(x) for e in last[c][m]]) for x in tables.METRICS} for c in conds},
                "best_epoch": {c: {x: _mean_spread([e.metric(x) for e in best[c][m]]) for x in tables.METRICS}
                               for c in conds},
                "per_type_clean": {cls: {x: e_clean.metric(x, cls) for x in tables.METRICS}
                                   for _, cls in tables.CLASSES if cls},
                "calibration_clean": {key: e_clean.calibration(key) for _, key in tables.CALIBRATION_COLUMNS},
            }
            if noisy is not None:
                e_noisy = mean_entry(noisy[m], m)
                agg["calibration_noisy"] = {key: e_noisy.calibration(key) for _, key in tables.CALIBRATION_COLUMNS}
            results["aggregate"][f"{m}_{fraction}"] = agg
    (out / "tables.md").write_text("\n".join(md + per_run))
    curves = None
    if panels:
        try:
            curves = plot_mean_curves(panels, out / "curves.png")
        except ValueError as err:  # no eval scalars (runs trained without evaluation)
            log(f"curves: {err}")
    results["tables"] = str(out / "tables.md")
    results["curves"] = None if curves is None else str(curves)
    (out / "results.json").write_text(json.dumps(results, indent=1, default=str))
    failed = [k for k, v in status.items() if v["status"] != "ok"]
    if constant_velocity is not None and constant_velocity.get("status") != "ok":
        failed.append(CONSTANT_VELOCITY)
    log(f"\nsuite {suite.name}: {len(done)} of {len(status)} runs finished"
        + (f"; failed: {', '.join(failed)}" if failed else ""))
    log(f"tables: {out / 'tables.md'}\nresults: {out / 'results.json'}" + (f"\ncurves: {curves}" if curves else ""))
    return results
