"""The paper's experiment matrix as suites of runs: (method x data fraction x seed), each evaluated clean and
with input noise, through the engine's launchers, resumable run by run.

A suite is a list of :class:`RunSpec`. :func:`run_suite` trains every run that has no final checkpoint
(an interrupted run resumes from its own ``ckpt/``), evaluates the last checkpoint clean and with
``DATA_CONFIG.INPUT_NOISE`` (``STD`` 1 m, the paper's), skips evaluations whose ``eval_metrics.json``
exists, records a failed run and goes on with the others, and finally writes the tables
(``tables.md`` / ``tables.tex``), the training curves (``curves.png``) and ``results.json`` with every
number. Runs live in the engine's layout under ``OUT/runs/``.

Suites (:data:`SUITES`):

* ``paper``: WOMD, the 7 methods of ``cfgs/waymo`` x ``100pct`` / ``1pct``, seed 0, the configs'
  schedules, on ``--gpus N`` through ``tools/dist_train.sh`` (one process without ``--gpus``);
* ``cpu``: a miniature on synthetic WOMD that fits 2 CPU cores (a smaller model and set, a short
  schedule, 3 seeds; see :data:`CPU_MINIATURE`);
* ``smoke``: two methods for a few iterations on a tiny synthetic set (CI).
"""
from __future__ import annotations

import json
import math
import statistics
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

from mtr_kinematic.engine.checkpoint import epoch_of, last_epoch_checkpoint

__all__ = ["RunSpec", "SuiteSpec", "SUITES", "METHODS", "CPU_MINIATURE", "build_suite", "run_suite"]

REPO_ROOT = Path(__file__).resolve().parents[1]
METHODS = ("base", "dkm_uniform", "dkm_learnable", "f1", "f2", "f3", "f4")
NOISE = ["DATA_CONFIG.INPUT_NOISE.ENABLED", "True", "DATA_CONFIG.INPUT_NOISE.STD", "1.0"]

#: The CPU miniature's model and schedule (the same for every method, so only the head differs).
CPU_MINIATURE = {
    "model": ["MODEL.CONTEXT_ENCODER.D_MODEL", "64", "MODEL.CONTEXT_ENCODER.NUM_ATTN_LAYERS", "1",
              "MODEL.CONTEXT_ENCODER.NUM_CHANNEL_IN_MLP_AGENT", "64", "MODEL.MOTION_DECODER.D_MODEL", "64",
              "MODEL.MOTION_DECODER.NUM_DECODER_LAYERS", "1", "MODEL.MOTION_DECODER.MAP_D_MODEL", "32",
              "DATA_CONFIG.NUM_OF_SRC_POLYLINES", "256", "MODEL.MOTION_DECODER.NUM_BASE_MAP_POLYLINES", "64",
              "MODEL.MOTION_DECODER.NUM_WAYPOINT_MAP_POLYLINES", "32"],
    "scenes": {"train": 96, "val": 24},
    "fractions": {"100pct": 1, "10pct": 10},
    "epochs": 6, "batch": 4, "seeds": (0, 1, 2),
}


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


def _synthetic(out: Path, train: int, val: int, preset: Optional[str]) -> List[str]:
    from mtr_kinematic.data.workspace import build_synthetic_workspace, workspace_overrides

    ws = build_synthetic_workspace(out / "data", num_train=train, num_val=val, seed=0, workers=2, preset=preset,
                                   progress=True)
    return workspace_overrides(ws)


def build_suite(name: str, out: Path, gpus: int = 0, methods: Sequence[str] = METHODS,
                seeds: Optional[Sequence[int]] = None) -> SuiteSpec:
    """The runs of suite ``name`` (``paper``, ``cpu`` or ``smoke``); builds the synthetic data it needs."""
    if name not in SUITES:
        raise ValueError(f"--suite must be one of {', '.join(SUITES)}; got {name!r}")
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ValueError(f"unknown method(s) {unknown}; allowed: {list(METHODS)}")
    suite = SuiteSpec(name, gpus=gpus)
    if name == "paper":
        for fraction in ("100pct", "1pct"):
            for method in methods:
                for seed in seeds or (0,):
                    suite.runs.append(RunSpec(method, fraction, seed, f"cfgs/waymo/mtr_{method}_{fraction}.yaml"))
        return suite
    if name == "smoke":
        data = _synthetic(out, 4, 2, "simple")
        small = CPU_MINIATURE["model"]
        for method in [m for m in ("base", "f3") if m in methods]:
            for seed in seeds or (0,):
                suite.runs.append(RunSpec(method, "100pct", seed, f"cfgs/waymo/mtr_{method}_100pct.yaml",
                                          tuple(data + small), epochs=1, batch_size=2, max_iters=None))
        return suite
    mini = CPU_MINIATURE
    data = _synthetic(out, mini["scenes"]["train"], mini["scenes"]["val"], None)
    for fraction, interval in mini["fractions"].items():
        for method in methods:
            for seed in seeds or mini["seeds"]:
                sets = tuple(data + mini["model"] + ["DATA_CONFIG.SAMPLE_INTERVAL.train", str(interval)])
                suite.runs.append(RunSpec(method, fraction, seed, f"cfgs/waymo/mtr_{method}_100pct.yaml", sets,
                                          epochs=mini["epochs"], batch_size=mini["batch"]))
    return suite


SUITES = ("paper", "cpu", "smoke")


def _run_dir(out: Path, run: RunSpec) -> Path:
    return out / "runs" / "waymo" / run.tag / run.name


def _launch(script: str, args: List[str], gpus: int, log: Path) -> int:
    if gpus > 1:
        cmd = ["bash", str(REPO_ROOT / "tools" / f"dist_{script}.sh"), str(gpus), *args]
    else:
        cmd = [sys.executable, str(REPO_ROOT / "tools" / f"{script}.py"), *args]
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as f:
        f.write(f"\n$ {' '.join(cmd)}\n")
        f.flush()
        return subprocess.run(cmd, cwd=REPO_ROOT, stdout=f, stderr=subprocess.STDOUT).returncode


def _train_done(run: RunSpec, run_dir: Path) -> bool:
    ckpt = last_epoch_checkpoint(run_dir / "ckpt")
    if ckpt is None:
        return False
    if run.epochs is None:
        from mtr_kinematic.config import load_config

        return epoch_of(ckpt) >= load_config(run.cfg_file).OPTIMIZATION.NUM_EPOCHS
    return epoch_of(ckpt) >= run.epochs


def run_suite(suite: SuiteSpec, out: Path, log=print) -> Dict[str, Any]:
    """Train and evaluate every run of ``suite`` that is not finished; write tables, curves and results.json."""
    out = Path(out)
    status: Dict[str, Dict[str, Any]] = {}
    for i, run in enumerate(suite.runs, 1):
        run_dir = _run_dir(out, run)
        common = ["--cfg_file", run.cfg_file, "--extra_tag", run.name, "--output_root", str(out / "runs")]
        entry: Dict[str, Any] = {"spec": asdict(run), "run_dir": str(run_dir), "status": "ok", "evals": {}}
        t0 = time.monotonic()
        try:
            if _train_done(run, run_dir):
                log(f"[{i}/{len(suite.runs)}] {run.name}: trained (skipped)")
            else:
                log(f"[{i}/{len(suite.runs)}] {run.name}: training")
                args = [*common, "--seed", str(run.seed), "--workers", "2"]  # eval with train: the curves
                if run.epochs is not None:  # the short schedules: evaluate (and save) every epoch
                    args += ["--ckpt_save_interval", "1"]
                if run.epochs is not None:
                    args += ["--epochs", str(run.epochs)]
                if run.batch_size is not None:
                    args += ["--batch_size", str(run.batch_size)]
                if run.max_iters is not None:
                    args += ["--max_iters", str(run.max_iters)]
                code = _launch("train", [*args, "--set", *run.sets], suite.gpus, out / "logs" / f"{run.name}.log")
                if code != 0 or not _train_done(run, run_dir):
                    raise RuntimeError(f"training exited with code {code}; see {out / 'logs' / (run.name + '.log')}")
            ckpt = last_epoch_checkpoint(run_dir / "ckpt")
            for cond, extra in (("clean", []), ("noisy", NOISE)):
                eval_dir = run_dir / "eval" / f"epoch_{epoch_of(ckpt)}" / cond
                if not (eval_dir / "eval_metrics.json").is_file():
                    log(f"    {run.name}: evaluating ({cond})")
                    args = [*common, "--ckpt", str(ckpt), "--eval_tag", cond, "--workers", "2"]
                    if run.batch_size is not None:
                        args += ["--batch_size", str(run.batch_size)]
                    code = _launch("test", [*args, "--set", *run.sets, *extra], suite.gpus,
                                   out / "logs" / f"{run.name}.log")
                    if code != 0:
                        raise RuntimeError(f"evaluation ({cond}) exited with code {code}")
                entry["evals"][cond] = str(eval_dir / "eval_metrics.json")
        except Exception as err:  # noqa: BLE001 - one failed run must not stop the others
            entry["status"] = f"failed: {err}"
            log(f"    {run.name}: FAILED ({err})")
        entry["seconds"] = round(time.monotonic() - t0, 1)
        status[run.name] = entry
    return write_reports(suite, out, status, log)


def _mean_spread(values: List[float]) -> Dict[str, Optional[float]]:
    vals = [v for v in values if v is not None and math.isfinite(v)]
    if not vals:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": statistics.mean(vals), "std": statistics.stdev(vals) if len(vals) > 1 else 0.0, "n": len(vals)}


def write_reports(suite: SuiteSpec, out: Path, status: Dict[str, Dict[str, Any]], log=print) -> Dict[str, Any]:
    """Tables (per run and, over seeds, mean and spread), curves and ``results.json``."""
    from mtr_kinematic.evaluation import tables

    done = {k: v for k, v in status.items() if v["status"] == "ok"}
    results: Dict[str, Any] = {"suite": suite.name, "runs": status, "aggregate": {}}
    md: List[str] = []
    for fraction in sorted({v["spec"]["fraction"] for v in done.values()}):
        names = [k for k, v in done.items() if v["spec"]["fraction"] == fraction]
        clean = [tables.load_entry(Path(done[k]["evals"]["clean"]), k) for k in names]
        noisy = [tables.load_entry(Path(done[k]["evals"]["noisy"]), k) for k in names]
        md.append(f"## {fraction}\n")
        md.append(tables.absolute_table(clean).to_markdown())
        base = [k for k in names if done[k]["spec"]["method"] == "base"]
        if base:
            md.append(tables.change_table(clean, base[0]).to_markdown())
        md.append(tables.noise_table(clean, noisy).to_markdown())
        if any(e.calibration("nll_mixture") is not None for e in clean):
            md.append(tables.calibration_table(clean).to_markdown())
        for method in sorted({done[k]["spec"]["method"] for k in names}):
            per_seed = [json.loads(Path(done[k]["evals"]["clean"]).read_text())["metrics"] for k in names
                        if done[k]["spec"]["method"] == method]
            results["aggregate"][f"{method}_{fraction}"] = {
                m: _mean_spread([p.get(m) for p in per_seed]) for m in ("mAP", "minADE", "minFDE", "MissRate")}
    (out / "tables.md").write_text("\n".join(md))
    curves = None
    if done:
        from mtr_kinematic.visualization.curves import plot_training_curves

        try:
            curves = plot_training_curves([Path(v["run_dir"]) for v in done.values()], out / "curves.png",
                                          names=list(done))
        except ValueError as err:  # no eval scalars (runs trained without evaluation): loss curves only
            log(f"curves: {err}")
    results["tables"] = str(out / "tables.md")
    results["curves"] = None if curves is None else str(curves)
    (out / "results.json").write_text(json.dumps(results, indent=1, default=str))
    failed = [k for k, v in status.items() if v["status"] != "ok"]
    log(f"\nsuite {suite.name}: {len(done)} of {len(status)} runs finished"
        + (f"; failed: {', '.join(failed)}" if failed else ""))
    log(f"tables: {out / 'tables.md'}\nresults: {out / 'results.json'}" + (f"\ncurves: {curves}" if curves else ""))
    return results
