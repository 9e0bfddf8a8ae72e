"""The suite's aggregates as tables, and its verdicts: seed means and spreads, changes paired by seed, the degradation
under each reading of the input noise, minADE by epoch, and the claims with how many seeds agree.

Each table is a :class:`~mtr_kinematic.evaluation.tables.Table` built from
:class:`~mtr_kinematic.evaluation.tables.EvalEntry` lists (one per seed); :mod:`~mtr_kinematic.study.reports` puts
them into ``tables.md``.
"""

from __future__ import annotations

import math
import statistics
from typing import Any, Dict, List, Mapping, Optional, Sequence

from .suites import READING_LABELS, REFERENCES, SINGLE_FORMULATIONS

__all__ = [
    "mean_spread",
    "mean_entry",
    "spread_table",
    "paired_change_table",
    "readings_table",
    "readings_metres_table",
    "best_single",
    "verdicts",
    "verdict_table",
    "curve_table",
]


def mean_spread(values: List[float]) -> Dict[str, Optional[float]]:
    """``{"mean", "std", "n"}`` of the finite values (None and NaN skipped; std 0 for one value, None for none)."""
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


def spread_table(groups: Dict[str, List[Any]], cond: str, fixed: Optional[Mapping[str, Any]] = None) -> Any:
    """Seed means and spreads per method; ``fixed``: ``name -> EvalEntry`` of a baseline without seeds, one row each
    (its value alone)."""
    from mtr_kinematic.evaluation.tables import METRICS, Table

    rows = []
    for method, entries in groups.items():
        row = [method, str(len(entries))]
        for m in METRICS:
            s = mean_spread([e.metric(m) for e in entries])
            row.append("-" if s["mean"] is None else f"{s['mean']:.4f} ± {s['std']:.4f}")
        rows.append(row)
    for name, entry in (fixed or {}).items():
        rows.append([name, "-"] + ["-" if entry.metric(m) is None else f"{entry.metric(m):.4f}" for m in METRICS])
    return Table(
        f"Mean ± standard deviation over seeds ({cond} inputs; average over the three types)",
        ["Method", "seeds", *METRICS],
        rows,
    )


def paired_change_table(
    groups: Dict[str, List[Any]],
    seeds: Dict[str, List[int]],
    baseline: str = "base",
    cls: Optional[str] = None,
    pairs: Optional[Dict[str, str]] = None,
) -> Any:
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
            changes = [
                percent_change(e.metric(m, cls), base[s].metric(m, cls))
                for s, e in zip(seeds[method], groups[method])
                if s in base
            ]
            changes = [c for c in changes if c is not None]
            st = mean_spread(changes)
            better = sum((c > 0) == (m == "mAP") and c != 0 for c in changes)
            row.append(
                "-" if st["mean"] is None else f"{st['mean']:+.1f}% ± {st['std']:.1f} ({better}/{st['n']} better)"
            )
        rows.append(row)
    who = "its own" if len(set(pairs.values())) > 1 else baseline
    return Table(
        f"{cls.capitalize() if cls else 'Average over types'}: change against {who} paired by seed "
        "(%, mean ± std over seeds; mAP higher is better, the others lower)",
        ["Method", *METRICS],
        rows,
    )


_COUNTS = {1: "one", 2: "two", 3: "three", 4: "four", 5: "five", 6: "six"}


def readings_table(
    clean: Dict[str, List[Any]], noisy: Dict[str, Dict[str, List[Any]]], cls: Optional[str] = None, epoch: str = "last"
) -> Any:
    """Per run, ``100 * (noisy - clean) / clean`` under each reading of ``noisy`` (``reading -> method ->
    [EvalEntry]``) side by side; mean ± std over the seeds."""
    from mtr_kinematic.evaluation.tables import METRICS, Table, percent_change

    rows = []
    for method in clean:
        row = [method]
        for m in METRICS:
            for cond in noisy:
                pairs = zip(clean[method], noisy[cond].get(method, []))
                st = mean_spread([percent_change(n.metric(m, cls), c.metric(m, cls)) for c, n in pairs])
                row.append("-" if st["mean"] is None else f"{st['mean']:+.1f}% ± {st['std']:.1f}")
        rows.append(row)
    labels = [READING_LABELS.get(c, c) for c in noisy]
    return Table(
        f"{cls.capitalize() if cls else 'Average over types'}: degradation under input noise per run at the "
        f"{epoch} epoch, {_COUNTS.get(len(labels), len(labels))} readings side by side ({', '.join(labels)}; "
        "noisy vs clean, %, mean ± std over seeds)",
        ["Method"] + [lab for _ in METRICS for lab in labels],
        rows,
        groups=[(m, len(labels)) for m in METRICS],
    )


def readings_metres_table(clean: Dict[str, List[Any]], noisy: Dict[str, Dict[str, List[Any]]]) -> Any:
    """minADE in metres, seed means: clean and under each reading of ``noisy``."""
    from mtr_kinematic.evaluation.tables import Table

    def mean(entries):
        st = mean_spread([e.metric("minADE") for e in entries])
        return "-" if st["mean"] is None else f"{st['mean']:.3f}"

    rows = [[m, mean(clean[m])] + [mean(noisy[c].get(m, [])) for c in noisy] for m in clean]
    return Table(
        "minADE (m, seed means; average over types) clean and under each reading of the noise",
        ["Method", "clean"] + [READING_LABELS.get(c, c) for c in noisy],
        rows,
    )


def _better(metric: str, value: Optional[float], ref: Optional[float]) -> Optional[bool]:
    if value is None or ref is None:
        return None
    return value > ref if metric == "mAP" else value < ref


def _agreement(
    method: List[Any], ref: List[Any], seeds_m: List[int], seeds_r: List[int], metric: str, cls: Optional[str] = None
) -> tuple:
    """(seeds where ``method`` beats ``ref`` in ``metric``, paired seeds)."""
    base = dict(zip(seeds_r, ref))
    outcomes = [
        _better(metric, e.metric(metric, cls), base[s].metric(metric, cls))
        for s, e in zip(seeds_m, method)
        if s in base
    ]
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


def best_single(groups: Dict[str, List[Any]]) -> Optional[str]:
    """The single formulation (F1-F4) of ``groups`` with the lowest seed-mean minADE (None: none measured)."""
    means = {
        m: mean_spread([e.metric("minADE") for e in groups[m]])["mean"] for m in SINGLE_FORMULATIONS if m in groups
    }
    means = {m: v for m, v in means.items() if v is not None}
    return min(means, key=means.get) if means else None


def verdicts(
    last: Dict[str, Dict[str, List[Any]]], best: Dict[str, Dict[str, List[Any]]], seeds: Dict[str, List[int]]
) -> List[Dict[str, Any]]:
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
        rows.append(
            {
                "claim": claim,
                "reading": reading,
                "metric": metric,
                "last": list(a),
                "best": list(b),
                "verdict": _verdict(a, b),
            }
        )

    pairs = [(m, "base") for m in methods if m != "base" and "base" in methods]
    for m, ref in REFERENCES.items():
        if m not in methods:
            continue
        if m == "mixed":
            ref_last, ref_best = best_single(last["clean"]), best_single(best["clean"])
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
                a = _noise_agreement(
                    last["clean"][m], last[cond][m], last["clean"]["base"], last[cond]["base"], seeds[m], seeds["base"]
                )
                b = _noise_agreement(
                    best["clean"][m], best[cond][m], best["clean"]["base"], best[cond]["base"], seeds[m], seeds["base"]
                )
                add(f"{m} degrades less than base", label, "minADE", a, b)
    return rows


def verdict_table(rows: List[Dict[str, Any]], noise: bool) -> Any:
    """The :func:`verdicts` rows of clean accuracy (``noise`` False) or of robustness to the noise (True)."""
    from mtr_kinematic.evaluation.tables import Table

    sel = [r for r in rows if (r["reading"] != "clean") == noise]
    body = [
        [
            r["claim"],
            r["reading"],
            r["metric"],
            f"{r['last'][0]}/{r['last'][1]}",
            f"{r['best'][0]}/{r['best'][1]}",
            r["verdict"],
        ]
        for r in sel
    ]
    what = (
        "robustness to input noise (minADE degradation against base's, per reading)"
        if noise
        else "accuracy (clean inputs)"
    )
    return Table(
        f"Verdicts, {what}: seeds in which the claim holds, at the last epoch and at each run's best epoch "
        "(lowest in-training minADE)",
        ["Claim", "reading", "metric", "last epoch", "best epoch", "verdict"],
        body,
    )


def curve_table(curves: Dict[str, Dict[str, Any]], key: str = "eval/minADE") -> tuple:
    """``curves``: ``method -> {key -> Curve}`` (:func:`~mtr_kinematic.visualization.curves.mean_curves`)."""
    from mtr_kinematic.evaluation.tables import Table

    per_method = {m: c.get(key, []) for m, c in curves.items()}
    epochs = sorted({p[0] for c in per_method.values() for p in c})
    rows = [
        [m]
        + [next((f"{p[1]:.2f}" for p in c if p[0] == ep), "-") for ep in epochs]
        + [f"{statistics.mean(p[1] for p in c):.2f}" if c else "-"]
        for m, c in per_method.items()
    ]
    table = Table(
        f"{key} during training, mean over seeds, by epoch (last column: mean over the epochs, lower is "
        "faster convergence)",
        ["Method"] + [f"ep {e}" for e in epochs] + ["mean"],
        rows,
    )
    return table, {
        m: [{"epoch": p[0], "mean": p[1], "min": p[2], "max": p[3], "n": p[4]} for p in c]
        for m, c in per_method.items()
    }
