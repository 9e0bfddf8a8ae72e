"""The paper's tables from evaluation records (``eval_metrics.json``, schema in :mod:`.report`).

* :func:`absolute_table`: mAP, minADE, minFDE, MissRate (averages over the three types) per method;
* :func:`change_table`: percentage change against a baseline method, per class (average, vehicle,
  pedestrian, cyclist) and metric: ``100 * (value - baseline) / baseline`` (positive is better for mAP,
  negative is better for the three error metrics);
* :func:`noise_table`: each method's clean and perturbed (``DATA_CONFIG.INPUT_NOISE``) evaluation and the
  percentage degradation ``100 * (noisy - clean) / clean``;
* :func:`calibration_table`: NLL (mixture, nearest mode) and the 1-sigma / 2-sigma coverage at 3/5/8 s.

Each returns a :class:`Table` with ``to_markdown()`` and ``to_latex()``. Missing values print as "-".
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

METRICS: tuple[str, ...] = ("mAP", "minADE", "minFDE", "MissRate")
CLASSES: tuple[tuple[str, str | None], ...] = (
    ("Avg", None),
    ("Vehicle", "VEHICLE"),
    ("Pedestrian", "PEDESTRIAN"),
    ("Cyclist", "CYCLIST"),
)
"""(column label, ``per_type`` key; None for the average over types)."""
CALIBRATION_COLUMNS: tuple[tuple[str, str], ...] = (
    ("NLL mix", "nll_mixture"),
    ("NLL near", "nll_nearest_mode"),
    ("1σ@3s", "within_1sigma_3s"),
    ("2σ@3s", "within_2sigma_3s"),
    ("1σ@5s", "within_1sigma_5s"),
    ("2σ@5s", "within_2sigma_5s"),
    ("1σ@8s", "within_1sigma_8s"),
    ("2σ@8s", "within_2sigma_8s"),
)


@dataclass
class EvalEntry:
    """One evaluation record with the name the tables show."""

    name: str
    record: Mapping[str, Any]
    path: Path | None = None

    def metric(self, metric: str, cls: str | None = None) -> float | None:
        """A metric for a class (``per_type`` key) or the average (``cls=None``); None when absent."""
        src = self.record.get("metrics", {}) if cls is None else self.record.get("per_type", {}).get(cls, {})
        value = src.get(metric)
        return None if value is None or (isinstance(value, float) and math.isnan(value)) else float(value)

    def calibration(self, key: str) -> float | None:
        calib = self.record.get("calibration") or {}
        value = calib.get(key) if calib.get("available") else None
        return None if value is None else float(value)


def _name_from_path(path: Path) -> str:
    """``output/<group>/<tag>/<extra_tag>/eval/...`` -> ``tag`` (``tag/extra_tag`` unless 'default')."""
    parts = path.resolve().parts
    if "eval" in parts:
        i = len(parts) - 1 - parts[::-1].index("eval")
        if i >= 2:
            tag, extra = parts[i - 2], parts[i - 1]
            return tag if extra == "default" else f"{tag}/{extra}"
    return path.parent.name if path.name == "eval_metrics.json" else path.stem


def load_entry(path: str | Path, name: str | None = None) -> EvalEntry:
    """An :class:`EvalEntry` from a JSON file, or from a run folder (its newest ``eval_metrics.json``).

    Accepts the schema of :mod:`.report` and also a record whose ``metrics`` is the flat result dict of
    :func:`~mtr_kinematic.evaluation.report.evaluate_predictions` (converted on load).

    The name is ``name``, else the record's ``name``, else derived from the path (``_name_from_path``).
    """
    path = Path(path)
    if path.is_dir():
        found = sorted(path.rglob("eval_metrics.json"), key=lambda p: p.stat().st_mtime)
        if not found:
            raise FileNotFoundError(f"no eval_metrics.json under {path} (write one with tools/evaluate.py)")
        path = found[-1]
    if not path.is_file():
        raise FileNotFoundError(f"evaluation JSON {path} does not exist")
    with path.open() as f:
        record = json.load(f)
    if not isinstance(record, dict) or not isinstance(record.get("metrics"), dict):
        raise ValueError(
            f"{path}: not an evaluation record (no 'metrics'; schema in mtr_kinematic/evaluation/report.py)"
        )
    if "schema" not in record:  # a bare {"metrics": <evaluate_predictions result dict>, ...} record
        from mtr_kinematic.evaluation.report import build_eval_record

        metrics = {k: (float("nan") if v is None else v) for k, v in record["metrics"].items()}
        metrics.setdefault("has_ground_truth", 1.0 if "mAP - VEHICLE" in metrics else 0.0)
        record = {**build_eval_record(metrics), "name": record.get("name")}
    return EvalEntry(name or record.get("name") or _name_from_path(path), record, path)


@dataclass
class Table:
    """A table: a caption, column labels (optionally grouped) and rows of cells (str)."""

    caption: str
    columns: list[str]
    rows: list[list[str]]
    groups: list[tuple[str, int]] | None = None  # (label, span) above the columns after the first

    def to_markdown(self) -> str:
        cols = self.columns
        if self.groups:  # markdown has no multi-row header: prefix each column with its group
            labels, start = [cols[0]], 1
            for g, span in self.groups:
                labels += [f"{g} {c}" for c in cols[start : start + span]]
                start += span
            cols = labels
        lines = [f"**{self.caption}**", "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        lines += ["| " + " | ".join(r) + " |" for r in self.rows]
        return "\n".join(lines) + "\n"

    def to_latex(self) -> str:
        def esc(s: str) -> str:
            return (
                s.replace("\\", r"\textbackslash{}")
                .replace("_", r"\_")
                .replace("%", r"\%")
                .replace("&", r"\&")
                .replace("#", r"\#")
                .replace("σ", r"$\sigma$")
            )

        spec = "l" + "r" * (len(self.columns) - 1)
        out = [
            r"\begin{table}[t]",
            r"\centering",
            f"\\caption{{{esc(self.caption)}}}",
            f"\\begin{{tabular}}{{{spec}}}",
            r"\toprule",
        ]
        if self.groups:
            out.append(
                " & ".join([""] + [f"\\multicolumn{{{span}}}{{c}}{{{esc(g)}}}" for g, span in self.groups]) + r" \\"
            )
        out.append(" & ".join(esc(c) for c in self.columns) + r" \\")
        out.append(r"\midrule")
        out += [" & ".join(esc(c) for c in r) + r" \\" for r in self.rows]
        out += [r"\bottomrule", r"\end{tabular}", r"\end{table}"]
        return "\n".join(out) + "\n"


def _fmt(value: float | None, digits: int = 4) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def percent_change(value: float | None, baseline: float | None) -> float | None:
    """``100 * (value - baseline) / baseline``; None when either is missing or the baseline is 0."""
    if value is None or baseline is None or baseline == 0:
        return None
    return 100.0 * (value - baseline) / baseline


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{value:+.1f}%"


def absolute_table(entries: Sequence[EvalEntry]) -> Table:
    """Methods x (mAP, minADE, minFDE, MissRate), averages over the three types."""
    rows = [[e.name] + [_fmt(e.metric(m)) for m in METRICS] for e in entries]
    return Table("Waymo motion metrics (average over vehicle, pedestrian, cyclist)", ["Method", *METRICS], rows)


def change_table(entries: Sequence[EvalEntry], baseline: str) -> Table:
    """Percentage change of every method against the entry named ``baseline``, per class and metric."""
    base = [e for e in entries if e.name == baseline]
    if not base:
        raise ValueError(f"baseline {baseline!r} is not one of the methods {[e.name for e in entries]}")
    b = base[0]
    rows = []
    for e in entries:
        if e is b:
            continue
        rows.append(
            [e.name] + [_pct(percent_change(e.metric(m, cls), b.metric(m, cls))) for _, cls in CLASSES for m in METRICS]
        )
    return Table(
        f"Change against {baseline} (%; mAP higher is better, the others lower)",
        ["Method"] + [m for _ in CLASSES for m in METRICS],
        rows,
        groups=[(label, len(METRICS)) for label, _ in CLASSES],
    )


def noise_table(clean: Sequence[EvalEntry], noisy: Sequence[EvalEntry]) -> Table:
    """Clean vs perturbed evaluation of each method (paired by position) and the change in %."""
    if len(clean) != len(noisy):
        raise ValueError(f"{len(clean)} clean and {len(noisy)} noisy evaluations: give one noisy evaluation per method")
    rows = []
    for c, n in zip(clean, noisy):
        row = [c.name]
        for m in METRICS:
            row += [_fmt(c.metric(m)), _fmt(n.metric(m)), _pct(percent_change(n.metric(m), c.metric(m)))]
        rows.append(row)
    noise = {str(n.record.get("input_noise")) for n in noisy} - {"None"}
    suffix = f" (INPUT_NOISE {', '.join(sorted(noise))})" if noise else ""
    return Table(
        f"Degradation under perturbed inputs{suffix}",
        ["Method"] + ["clean", "noisy", "Δ"] * len(METRICS),
        rows,
        groups=[(m, 3) for m in METRICS],
    )


def calibration_table(entries: Sequence[EvalEntry]) -> Table:
    """NLL and sigma-ellipse coverage of the nearest mode (calibrated Gaussian: 0.393 / 0.865)."""
    rows = [[e.name] + [_fmt(e.calibration(key), 3) for _, key in CALIBRATION_COLUMNS] for e in entries]
    return Table(
        "Calibration of the predicted uncertainty (calibrated: 1σ 0.393, 2σ 0.865)",
        ["Method"] + [label for label, _ in CALIBRATION_COLUMNS],
        rows,
    )
