"""A suite's reports, built from the run records alone: ``tables.md``, ``curves.png`` and ``results.json``.

:func:`write_reports` groups the finished runs by data fraction and method and writes, per fraction, the seed means
and spreads at the last and at the best epoch, the changes against base and of the variants against their
references, the degradation under each reading of the noise, calibration, minADE by epoch and the verdicts
(:mod:`~mtr_kinematic.study.tables`), then every run's own rows; constant velocity, where recorded, is a row of the
tables of absolute numbers, readings and calibration.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence

from .figures import plot_suite_curves
from .records import CONSTANT_VELOCITY
from .suites import ALL_METHODS, READING_LABELS, REFERENCES, SuiteSpec
from .tables import (
    best_single,
    curve_table,
    mean_entry,
    mean_spread,
    paired_change_table,
    readings_metres_table,
    readings_table,
    spread_table,
    verdict_table,
    verdicts,
)

__all__ = ["write_reports"]

_Groups = Dict[str, List[Any]]  # method -> [EvalEntry per run (seed)]


@dataclass
class _Fraction:
    """The finished runs of one data fraction, grouped by method (in :data:`~.suites.ALL_METHODS` order)."""

    by: Dict[str, List[str]]  # method -> its run names
    seeds: Dict[str, List[int]]  # method -> the seed of each of its runs
    conds: List[str]  # the suite's conditions every run of the fraction was evaluated under
    last: Dict[str, _Groups]  # condition -> the evaluations of the last epoch
    best: Dict[str, _Groups]  # condition -> the evaluations of each run's best epoch
    best_epochs: Dict[str, List[Optional[int]]]  # method -> each run's best epoch
    mean_clean: List[Any]  # per method, the seed mean of the last epoch on clean inputs (mean_entry)


def _group(
    fraction: str, done: Mapping[str, Mapping[str, Any]], records: Mapping[str, Mapping], conditions: Sequence[str]
) -> _Fraction:
    """The runs of ``done`` (run name -> status entry) at ``fraction``, with their evaluations from ``records``."""
    from mtr_kinematic.evaluation.tables import EvalEntry

    names = [k for k, v in done.items() if v["spec"]["fraction"] == fraction]
    order = {m: i for i, m in enumerate(ALL_METHODS)}
    methods = sorted({done[k]["spec"]["method"] for k in names}, key=lambda m: order.get(m, len(order)))
    by = {m: [k for k in names if done[k]["spec"]["method"] == m] for m in methods}
    conds = [c for c in conditions if all(c in records[k]["evals"] for k in names)]

    def entries(runs: List[str], cond: str, epoch: str) -> List[Any]:
        return [
            EvalEntry(
                k,
                records[k].get("evals_best", records[k]["evals"])[cond]
                if epoch == "best"
                else records[k]["evals"][cond],
            )
            for k in runs
        ]

    last = {c: {m: entries(ks, c, "last") for m, ks in by.items()} for c in conds}
    best = {c: {m: entries(ks, c, "best") for m, ks in by.items()} for c in conds}
    return _Fraction(
        by=by,
        seeds={m: [done[k]["spec"]["seed"] for k in ks] for m, ks in by.items()},
        conds=conds,
        last=last,
        best=best,
        best_epochs={m: [done[k].get("epochs", {}).get("best") for k in ks] for m, ks in by.items()},
        mean_clean=[mean_entry(last["clean"][m], m) for m in methods],
    )


def _with_cv(groups: _Groups, cv: Mapping[str, Any], cond: str) -> _Groups:
    """``groups`` with constant velocity's evaluation under ``cond`` as one more method, where it has one."""
    return {**groups, CONSTANT_VELOCITY: [cv[cond]]} if cond in cv else groups


def _spread_tables(f: _Fraction, cv: Mapping[str, Any]) -> List[str]:
    """Seed means and spreads: clean at the last and at the best epoch (with each run's best epoch), noisy."""
    fixed = {CONSTANT_VELOCITY: cv["clean"]} if "clean" in cv else None
    md = [spread_table(f.last["clean"], "clean", fixed).to_markdown()]
    spread_best = spread_table(f.best["clean"], "clean", fixed)
    spread_best.caption = spread_best.caption.replace("over seeds", "over seeds at each run's best epoch")
    spread_best.columns.insert(2, "best epochs")
    for row in spread_best.rows:
        row.insert(2, ", ".join(str(e) for e in f.best_epochs[row[0]]) if row[0] in f.best_epochs else "-")
    md.append(spread_best.to_markdown())
    noisy = f.last.get("noisy")
    if noisy is not None:
        md.append(
            spread_table(
                noisy, "noisy (world frame)", {CONSTANT_VELOCITY: cv["noisy"]} if "noisy" in cv else None
            ).to_markdown()
        )
    return md


def _change_tables(f: _Fraction, cv: Mapping[str, Any]) -> List[str]:
    """Clean changes: against base paired by seed and in seed means, the seed means against constant velocity, and
    each variant against its reference (``mixed``: the best single formulation) paired by seed."""
    from mtr_kinematic.evaluation import tables as eval_tables

    clean, methods = f.last["clean"], list(f.by)
    md = []
    if "base" in methods:
        for cls in (None, "VEHICLE"):
            md.append(paired_change_table(clean, f.seeds, "base", cls).to_markdown())
        seed_means = eval_tables.change_table(f.mean_clean, "base")
        seed_means.caption = "Seed means: " + seed_means.caption[0].lower() + seed_means.caption[1:]
        md.append(seed_means.to_markdown())
    if "clean" in cv:
        against = eval_tables.change_table([*f.mean_clean, cv["clean"]], CONSTANT_VELOCITY)
        against.caption = (
            "Seed means against constant velocity on the same validation split: "
            + against.caption[0].lower()
            + against.caption[1:]
        )
        md.append(against.to_markdown())
    variants = {m: REFERENCES[m] for m in methods if m in REFERENCES and REFERENCES[m] in methods}
    single = best_single(clean)
    if "mixed" in methods and single is not None:
        variants["mixed"] = single
    if variants:
        for cls in (None, "VEHICLE"):
            md.append(paired_change_table(clean, f.seeds, cls=cls, pairs=variants).to_markdown())
    return md


def _readings_tables(f: _Fraction, cv: Mapping[str, Any]) -> List[str]:
    """minADE clean and under each reading of the noise, and the degradation per run (last epoch: all types and
    vehicles; best epoch: all types); none without a reading."""
    readings = {c: f.last[c] for c in f.conds if c != "clean"}
    if not readings:
        return []
    clean = _with_cv(f.last["clean"], cv, "clean")
    shown = {c: _with_cv(r, cv, c) for c, r in readings.items()}
    md = [readings_metres_table(clean, shown).to_markdown()]
    for cls in (None, "VEHICLE"):
        md.append(readings_table(clean, shown, cls).to_markdown())
    md.append(
        readings_table(
            _with_cv(f.best["clean"], cv, "clean"), {c: _with_cv(f.best[c], cv, c) for c in readings}, None, "best"
        ).to_markdown()
    )
    return md


def _calibration_tables(entries: List[Any]) -> List[str]:
    """The calibration table of ``entries``, where any of them has calibration metrics."""
    from mtr_kinematic.evaluation import tables as eval_tables

    if any(e.calibration("nll_mixture") is not None for e in entries):
        return [eval_tables.calibration_table(entries).to_markdown()]
    return []


def _per_run_tables(fraction: str, f: _Fraction, cv: Mapping[str, Any]) -> List[str]:
    """Every run's own row (clean, last epoch) and its calibration, constant velocity last."""
    from mtr_kinematic.evaluation import tables as eval_tables

    flat_clean = [e for m in f.by for e in f.last["clean"][m]] + ([cv["clean"]] if "clean" in cv else [])
    return [f"## {fraction}\n", eval_tables.absolute_table(flat_clean).to_markdown(), *_calibration_tables(flat_clean)]


def _aggregates(fraction: str, f: _Fraction, done: Mapping[str, Mapping[str, Any]]) -> Dict[str, Any]:
    """``results.json``'s ``aggregate`` entries of the fraction: ``<method>_<fraction> ->`` seeds, epochs, mean and
    spread of every metric under every condition (last and best epoch), per type and calibration of the seed mean."""
    from mtr_kinematic.evaluation import tables as eval_tables

    noisy = f.last.get("noisy")
    out: Dict[str, Any] = {}
    for m, e_clean in zip(f.by, f.mean_clean):
        agg = {
            "seeds": f.seeds[m],
            "epochs": [done[k].get("epochs") for k in f.by[m]],
            **{c: {x: mean_spread([e.metric(x) for e in f.last[c][m]]) for x in eval_tables.METRICS} for c in f.conds},
            "best_epoch": {
                c: {x: mean_spread([e.metric(x) for e in f.best[c][m]]) for x in eval_tables.METRICS} for c in f.conds
            },
            "per_type_clean": {
                cls: {x: e_clean.metric(x, cls) for x in eval_tables.METRICS} for _, cls in eval_tables.CLASSES if cls
            },
            "calibration_clean": {key: e_clean.calibration(key) for _, key in eval_tables.CALIBRATION_COLUMNS},
        }
        if noisy is not None:
            e_noisy = mean_entry(noisy[m], m)
            agg["calibration_noisy"] = {key: e_noisy.calibration(key) for _, key in eval_tables.CALIBRATION_COLUMNS}
        out[f"{m}_{fraction}"] = agg
    return out


def _constant_velocity_results(constant_velocity: Mapping[str, Any], cv: Mapping[str, Any]) -> Dict[str, Any]:
    """``results.json``'s ``constant_velocity``: its status, record, metrics per condition and clean calibration."""
    from mtr_kinematic.evaluation import tables as eval_tables

    return {
        "status": constant_velocity.get("status"),
        "record": constant_velocity.get("record"),
        **{c: {x: e.metric(x) for x in eval_tables.METRICS} for c, e in cv.items()},
        **(
            {"calibration_clean": {key: cv["clean"].calibration(key) for _, key in eval_tables.CALIBRATION_COLUMNS}}
            if "clean" in cv
            else {}
        ),
    }


def write_reports(
    suite: SuiteSpec,
    out: Path,
    status: Dict[str, Dict[str, Any]],
    records: Mapping[str, Mapping],
    log=print,
    constant_velocity: Optional[Mapping[str, Any]] = None,
) -> Dict[str, Any]:
    """``tables.md`` (per fraction: seed means and spreads at the last and at the best epoch, change against
    base, the variants against their references, the noise degradation under each reading, calibration,
    minADE by epoch, the verdicts with how many seeds agree; then every run), ``curves.png`` and
    ``results.json``, from the records alone.

    ``status``: run name -> :func:`~mtr_kinematic.study.runner.run_suite`'s status entry; ``records``: run name ->
    :func:`~mtr_kinematic.study.records.run_record` of every finished run (status ok); ``constant_velocity``:
    ``{"status", "record" (path), "content" (:func:`~mtr_kinematic.study.records.constant_velocity_record`)}`` or
    None: with a content, constant velocity is a row of the tables of absolute numbers, readings and calibration,
    and each method's seed mean is compared with it.
    """
    from mtr_kinematic.evaluation.tables import EvalEntry
    from mtr_kinematic.visualization.curves import DEFAULT_EVAL_KEYS, mean_scalar_curves

    done = {k: v for k, v in status.items() if v["status"] == "ok"}
    missing = [k for k in done if k not in records]
    if missing:
        raise ValueError(f"write_reports: no record of the finished run(s) {missing}")
    cv_record = (constant_velocity or {}).get("content")
    cv = {c: EvalEntry(CONSTANT_VELOCITY, rec) for c, rec in cv_record["evals"].items()} if cv_record else {}
    results: Dict[str, Any] = {
        "suite": suite.name,
        "runs": status,
        "aggregate": {},
        "curves_by_epoch": {},
        "verdicts": {},
        "readings": {c: READING_LABELS.get(c, c) for c in suite.conditions if c != "clean"},
    }
    if constant_velocity is not None:
        results["constant_velocity"] = _constant_velocity_results(constant_velocity, cv)
    md: List[str] = [f"# Suite {suite.name}: {len(done)} of {len(status)} runs finished\n"]
    per_run: List[str] = ["# Every run\n"]
    panels: Dict[str, Dict[str, Any]] = {}  # fraction -> method -> eval key -> curve over the seeds
    for fraction in sorted({v["spec"]["fraction"] for v in done.values()}):
        f = _group(fraction, done, records, list(suite.conditions))
        md += [
            f"## {fraction}\n",
            *_spread_tables(f, cv),
            *_change_tables(f, cv),
            *_readings_tables(f, cv),
            *_calibration_tables([*f.mean_clean, *([cv["clean"]] if "clean" in cv else [])]),
        ]
        panels[fraction] = {
            m: mean_scalar_curves([records[k]["curves"] for k in ks], DEFAULT_EVAL_KEYS) for m, ks in f.by.items()
        }
        curve_md, results["curves_by_epoch"][fraction] = curve_table(panels[fraction])
        md.append(curve_md.to_markdown())
        rows = results["verdicts"][fraction] = verdicts(f.last, f.best, f.seeds)
        md += [
            verdict_table(rows, noise).to_markdown()
            for noise in (False, True)
            if any((r["reading"] != "clean") == noise for r in rows)
        ]
        per_run += _per_run_tables(fraction, f, cv)
        results["aggregate"].update(_aggregates(fraction, f, done))
    (out / "tables.md").write_text("\n".join(md + per_run))
    curves = plot_suite_curves(panels, out / "curves.png", log) if panels else None
    results["tables"] = str(out / "tables.md")
    results["curves"] = None if curves is None else str(curves)
    (out / "results.json").write_text(json.dumps(results, indent=1, default=str))
    failed = [k for k, v in status.items() if v["status"] != "ok"]
    if constant_velocity is not None and constant_velocity.get("status") != "ok":
        failed.append(CONSTANT_VELOCITY)
    log(
        f"\nsuite {suite.name}: {len(done)} of {len(status)} runs finished"
        + (f"; failed: {', '.join(failed)}" if failed else "")
    )
    log(f"tables: {out / 'tables.md'}\nresults: {out / 'results.json'}" + (f"\ncurves: {curves}" if curves else ""))
    return results
