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
  schedule, 3 seeds, two runs at a time; see :data:`CPU_MINIATURE`), plus, beyond the paper, F2-F4 with the
  ``ekf`` variance propagation instead of the printed one (:data:`VARIANTS`);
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
from typing import Any, Dict, List, Optional, Sequence

from mtr_kinematic.engine.checkpoint import epoch_of, last_epoch_checkpoint

__all__ = ["RunSpec", "SuiteSpec", "SUITES", "METHODS", "VARIANTS", "ALL_METHODS", "CPU_MINIATURE", "build_suite",
           "run_suite", "write_reports", "mean_entry"]

REPO_ROOT = Path(__file__).resolve().parents[1]
METHODS = ("base", "dkm_uniform", "dkm_learnable", "f1", "f2", "f3", "f4")
#: Beyond the paper: ``name -> (method whose config it starts from, extra --set pairs)``. The printed F2/F4
#: variance recursions are over-confident against Monte Carlo (docs/kinematics.md); ``ekf`` propagates the
#: first-order covariance of the same integrator.
VARIANTS: Dict[str, tuple] = {
    f"{m}_ekf": (m, ("MODEL.MOTION_DECODER.KINEMATICS.VARIANCE", "ekf")) for m in ("f2", "f3", "f4")
}
ALL_METHODS = METHODS + tuple(VARIANTS)
NOISE = ["DATA_CONFIG.INPUT_NOISE.ENABLED", "True", "DATA_CONFIG.INPUT_NOISE.STD", "1.0"]

#: The CPU miniature's model and schedule (the same for every method, so only the head differs).
CPU_MINIATURE = {
    "model": ["MODEL.CONTEXT_ENCODER.D_MODEL", "64", "MODEL.CONTEXT_ENCODER.NUM_ATTN_LAYERS", "1",
              "MODEL.CONTEXT_ENCODER.NUM_CHANNEL_IN_MLP_AGENT", "64", "MODEL.MOTION_DECODER.D_MODEL", "64",
              "MODEL.MOTION_DECODER.NUM_DECODER_LAYERS", "1", "MODEL.MOTION_DECODER.MAP_D_MODEL", "32",
              "DATA_CONFIG.NUM_OF_SRC_POLYLINES", "256", "MODEL.MOTION_DECODER.NUM_BASE_MAP_POLYLINES", "64",
              "MODEL.MOTION_DECODER.NUM_WAYPOINT_MAP_POLYLINES", "32"],
    # the configs' 1e-4 barely moves a model this small in a few hundred iterations (minADE stays ~11 m)
    "schedule": ["OPTIMIZATION.LR", "0.003"],
    "scenes": {"train": 96, "val": 48},
    "fractions": {"100pct": 1, "10pct": 10},
    "variant_fractions": ("100pct",),
    "epochs": 8, "batch": 4, "seeds": (0, 1, 2),
    "jobs": 2, "workers": 1,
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
    """The runs of suite ``name`` (``paper``, ``cpu`` or ``smoke``); builds the synthetic data it needs.

    ``methods`` defaults to the suite's own (paper: :data:`METHODS`; cpu: those and :data:`VARIANTS`;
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
        data = _synthetic(out, 4, 2, "simple")
        for seed in seeds or (0,):
            for method in [m for m in (methods or ("base", "f3")) if m in ("base", "f3")]:
                cfg, extra = _method_config(method, "100pct")
                suite.runs.append(RunSpec(method, "100pct", seed, cfg, tuple(data + small) + extra, epochs=1,
                                          batch_size=2, max_iters=None))
        return suite
    mini = CPU_MINIATURE
    suite.jobs = 1 if gpus > 1 else mini["jobs"]
    data = _synthetic(out, mini["scenes"]["train"], mini["scenes"]["val"], None)
    for seed in seeds or mini["seeds"]:
        for fraction, interval in mini["fractions"].items():
            for method in methods or ALL_METHODS:
                if method in VARIANTS and fraction not in mini["variant_fractions"] and methods is None:
                    continue
                cfg, extra = _method_config(method, "100pct")  # the fraction is the sampling interval
                sets = tuple(data + small + ["DATA_CONFIG.SAMPLE_INTERVAL.train", str(interval)]) + extra
                suite.runs.append(RunSpec(method, fraction, seed, cfg, sets, epochs=mini["epochs"],
                                          batch_size=mini["batch"], workers=mini["workers"]))
    return suite


SUITES = ("paper", "cpu", "smoke")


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


def _run_one(run: RunSpec, out: Path, gpus: int, threads: Optional[int], log) -> Dict[str, Any]:
    """Train (unless finished) and evaluate one run clean and noisy; failures are recorded, not raised."""
    run_dir = _run_dir(out, run)
    logfile = out / "logs" / f"{run.name}.log"
    common = ["--cfg_file", run.cfg_file, "--extra_tag", run.name, "--output_root", str(out / "runs")]
    entry: Dict[str, Any] = {"spec": asdict(run), "run_dir": str(run_dir), "status": "ok", "evals": {}}
    t0 = time.monotonic()
    try:
        if _train_done(run, run_dir):
            log(f"{run.name}: trained (skipped)")
        else:
            log(f"{run.name}: training (log: {logfile})")
            args = [*common, "--seed", str(run.seed), "--workers", str(run.workers)]  # eval with train: the curves
            if run.epochs is not None:  # the short schedules: evaluate (and save) every epoch
                args += ["--ckpt_save_interval", "1", "--epochs", str(run.epochs)]
            if run.batch_size is not None:
                args += ["--batch_size", str(run.batch_size)]
            if run.max_iters is not None:
                args += ["--max_iters", str(run.max_iters)]
            code = _launch("train", [*args, "--set", *run.sets], gpus, logfile, threads)
            if code != 0 or not _train_done(run, run_dir):
                raise RuntimeError(f"training exited with code {code}; see {logfile}")
        ckpt = last_epoch_checkpoint(run_dir / "ckpt")
        for cond, extra in (("clean", []), ("noisy", NOISE)):
            eval_dir = run_dir / "eval" / f"epoch_{epoch_of(ckpt)}" / cond
            if not (eval_dir / "eval_metrics.json").is_file():
                log(f"{run.name}: evaluating ({cond})")
                args = [*common, "--ckpt", str(ckpt), "--eval_tag", cond, "--workers", str(run.workers)]
                if run.batch_size is not None:
                    args += ["--batch_size", str(run.batch_size)]
                code = _launch("test", [*args, "--set", *run.sets, *extra], gpus, logfile, threads)
                if code != 0:
                    raise RuntimeError(f"evaluation ({cond}) exited with code {code}; see {logfile}")
            entry["evals"][cond] = str(eval_dir / "eval_metrics.json")
    except Exception as err:  # noqa: BLE001 - one failed run must not stop the others
        entry["status"] = f"failed: {err}"
        log(f"{run.name}: FAILED ({err})")
    entry["seconds"] = round(time.monotonic() - t0, 1)
    return entry


def run_suite(suite: SuiteSpec, out: Path, log=print, jobs: Optional[int] = None) -> Dict[str, Any]:
    """Train and evaluate every run of ``suite`` that is not finished; write tables, curves and results.json.

    ``jobs`` runs go at a time (default ``suite.jobs``); with more than one, each gets
    ``os.cpu_count() // jobs`` threads. The log lines count finished runs as ``[done/total]``.
    """
    out = Path(out)
    jobs = max(1, int(jobs or suite.jobs))
    threads = max(1, (os.cpu_count() or 1) // jobs) if jobs > 1 else None
    lock = threading.Lock()
    finished = [0]
    total = len(suite.runs)

    def say(line: str) -> None:
        with lock:
            log(f"[{finished[0]}/{total} done] {line}")

    def work(run: RunSpec) -> Dict[str, Any]:
        entry = _run_one(run, out, suite.gpus, threads, say)
        with lock:
            finished[0] += 1
        say(f"{run.name}: {entry['status']} ({entry['seconds']:.0f} s)")
        return entry

    if jobs == 1:
        entries = [work(run) for run in suite.runs]
    else:
        with ThreadPoolExecutor(max_workers=jobs) as pool:
            entries = list(pool.map(work, suite.runs))
    status = {run.name: entry for run, entry in zip(suite.runs, entries)}
    return write_reports(suite, out, status, log)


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


def _spread_table(groups: Dict[str, List[Any]], cond: str) -> Any:
    from mtr_kinematic.evaluation.tables import METRICS, Table

    rows = []
    for method, entries in groups.items():
        row = [method, str(len(entries))]
        for m in METRICS:
            s = _mean_spread([e.metric(m) for e in entries])
            row.append("-" if s["mean"] is None else f"{s['mean']:.4f} ± {s['std']:.4f}")
        rows.append(row)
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


def _paired_noise_table(clean: Dict[str, List[Any]], noisy: Dict[str, List[Any]], cls: Optional[str] = None) -> Any:
    """Per run, ``100 * (noisy - clean) / clean``; mean ± std over the seeds of each method."""
    from mtr_kinematic.evaluation.tables import METRICS, Table, percent_change

    rows = []
    for method in clean:
        row = [method]
        for m in METRICS:
            st = _mean_spread([percent_change(n.metric(m, cls), c.metric(m, cls)) for c, n in zip(clean[method], noisy[method])])
            row.append("-" if st["mean"] is None else f"{st['mean']:+.1f}% ± {st['std']:.1f}")
        rows.append(row)
    return Table(f"{cls.capitalize() if cls else 'Average over types'}: degradation under input noise per run "
                 "(noisy vs clean, %, mean ± std over seeds)", ["Method", *METRICS], rows)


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


def write_reports(suite: SuiteSpec, out: Path, status: Dict[str, Dict[str, Any]], log=print) -> Dict[str, Any]:
    """``tables.md`` (per fraction: seed means and spreads, change against base, noise degradation,
    calibration, minADE by epoch; then every run), ``curves.png`` and ``results.json``."""
    from mtr_kinematic.evaluation import tables
    from mtr_kinematic.visualization.curves import DEFAULT_EVAL_KEYS, mean_curves, plot_mean_curves

    done = {k: v for k, v in status.items() if v["status"] == "ok"}
    results: Dict[str, Any] = {"suite": suite.name, "runs": status, "aggregate": {}, "curves_by_epoch": {}}
    md: List[str] = [f"# Suite {suite.name}: {len(done)} of {len(status)} runs finished\n"]
    per_run: List[str] = ["# Every run\n"]
    panels: Dict[str, Dict[str, Any]] = {}  # fraction -> method -> eval key -> curve over the seeds
    order = {m: i for i, m in enumerate(ALL_METHODS)}
    for fraction in sorted({v["spec"]["fraction"] for v in done.values()}):
        names = [k for k, v in done.items() if v["spec"]["fraction"] == fraction]
        methods = sorted({done[k]["spec"]["method"] for k in names}, key=lambda m: order.get(m, len(order)))
        by = {m: [k for k in names if done[k]["spec"]["method"] == m] for m in methods}
        clean = {m: [tables.load_entry(Path(done[k]["evals"]["clean"]), k) for k in ks] for m, ks in by.items()}
        noisy = {m: [tables.load_entry(Path(done[k]["evals"]["noisy"]), k) for k in ks] for m, ks in by.items()}
        seeds = {m: [done[k]["spec"]["seed"] for k in ks] for m, ks in by.items()}
        mean_clean = [mean_entry(clean[m], m) for m in methods]
        mean_noisy = [mean_entry(noisy[m], m) for m in methods]
        md.append(f"## {fraction}\n")
        md.append(_spread_table(clean, "clean").to_markdown())
        md.append(_spread_table(noisy, "noisy").to_markdown())
        if "base" in methods:
            for cls in (None, "VEHICLE"):
                md.append(_paired_change_table(clean, seeds, "base", cls).to_markdown())
            seed_means = tables.change_table(mean_clean, "base")
            seed_means.caption = "Seed means: " + seed_means.caption[0].lower() + seed_means.caption[1:]
            md.append(seed_means.to_markdown())
        variants = {m: VARIANTS[m][0] for m in methods if m in VARIANTS and VARIANTS[m][0] in methods}
        if variants:
            for cls in (None, "VEHICLE"):
                md.append(_paired_change_table(clean, seeds, cls=cls, pairs=variants).to_markdown())
        md.append(tables.noise_table(mean_clean, mean_noisy).to_markdown())
        for cls in (None, "VEHICLE"):
            md.append(_paired_noise_table(clean, noisy, cls).to_markdown())
        if any(e.calibration("nll_mixture") is not None for e in mean_clean):
            md.append(tables.calibration_table(mean_clean).to_markdown())
        panels[fraction] = {m: mean_curves([done[k]["run_dir"] for k in ks], DEFAULT_EVAL_KEYS) for m, ks in by.items()}
        curve_md, curve_json = _curve_table(panels[fraction])
        md.append(curve_md.to_markdown())
        results["curves_by_epoch"][fraction] = curve_json
        flat_clean = [e for m in methods for e in clean[m]]
        per_run.append(f"## {fraction}\n")
        per_run.append(tables.absolute_table(flat_clean).to_markdown())
        if any(e.calibration("nll_mixture") is not None for e in flat_clean):
            per_run.append(tables.calibration_table(flat_clean).to_markdown())
        for m, e_clean, e_noisy in zip(methods, mean_clean, mean_noisy):
            results["aggregate"][f"{m}_{fraction}"] = {
                "seeds": seeds[m],
                "clean": {x: _mean_spread([e.metric(x) for e in clean[m]]) for x in tables.METRICS},
                "noisy": {x: _mean_spread([e.metric(x) for e in noisy[m]]) for x in tables.METRICS},
                "per_type_clean": {cls: {x: e_clean.metric(x, cls) for x in tables.METRICS}
                                   for _, cls in tables.CLASSES if cls},
                "calibration_clean": {key: e_clean.calibration(key) for _, key in tables.CALIBRATION_COLUMNS},
                "calibration_noisy": {key: e_noisy.calibration(key) for _, key in tables.CALIBRATION_COLUMNS},
            }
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
    log(f"\nsuite {suite.name}: {len(done)} of {len(status)} runs finished"
        + (f"; failed: {', '.join(failed)}" if failed else ""))
    log(f"tables: {out / 'tables.md'}\nresults: {out / 'results.json'}" + (f"\ncurves: {curves}" if curves else ""))
    return results
