"""One evaluation of a ``result.pkl``: Waymo metrics + calibration, the printed text and the JSON file.

:func:`evaluate_predictions` is what ``tools/evaluate.py``, ``tools/test.py`` and the in-training
evaluation call. :func:`write_eval_json` writes ``eval_metrics.json`` (schema :data:`EVAL_SCHEMA`, read by
``tools/make_tables.py``)::

    {
      "schema": "mtr_kinematic.eval/1",
      "name": str | null,                   # method / run name (tables use it; null: from the path)
      "result_pkl": str | null,
      "created": ISO-8601 UTC time,
      "eval_second": 8, "num_modes_for_eval": 6,
      "has_ground_truth": bool,
      "input_noise": number | object | null, # DATA_CONFIG.INPUT_NOISE of the evaluation (noise table)
      "num_scenarios": int, "num_objects": int,
      "metrics":  {"mAP", "minADE", "minFDE", "MissRate", "OverlapRate"},  # averages over the 3 types
      "per_type": {"VEHICLE" | "PEDESTRIAN" | "CYCLIST": {the same 5 keys}},   # averages over horizons
      "per_breakdown": {"TYPE_VEHICLE_5": {the same 5 keys}, ...},
      "object_counts": {"TYPE_VEHICLE": int, ...},
      "calibration": calibration_metrics(...)'s dict,
      "result_dict": the full metrics dict as evaluate_predictions returns it
    }

Numbers that are undefined (no ground truth, no calibration) are ``null`` in the JSON (NaN in Python).
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any, Mapping, Sequence

from mtr_kinematic.evaluation.calibration import calibration_metrics
from mtr_kinematic.evaluation.official_metrics import (
    DEFAULT_BATCH_SIZE,
    EVAL_TYPES,
    METRIC_NAMES,
    MetricsSetup,
    compute_waymo_metrics,
)
from mtr_kinematic.evaluation.predictions import (
    check_unique_objects,
    flatten_predictions,
    group_by_scenario,
    has_future_ground_truth,
)

EVAL_SCHEMA = "mtr_kinematic.eval/1"
HEADLINE: tuple[str, ...] = ("mAP", "minADE", "minFDE", "MissRate")
"""The four numbers printed as ``name: value`` lines and required in every result dict."""


def evaluate_predictions(
    pred_dicts: Sequence[Any],
    num_modes_for_eval: int = 6,
    eval_second: int = 8,
    batch_size: int | None = DEFAULT_BATCH_SIZE,
) -> tuple[dict[str, float], str]:
    """Waymo metrics and calibration of ``pred_dicts``, merged.

    Returns:
        ``(result, text)``. ``result`` holds only numbers: upstream's keys and order
        (:func:`~mtr_kinematic.evaluation.official_metrics.waymo_metrics`), then ``has_ground_truth``
        (1.0), ``calib/available`` and the calibration keys prefixed ``calib/``. ``text`` is upstream's
        table, the lines ``mAP: <v>``, ``minADE: <v>``, ``minFDE: <v>``, ``MissRate: <v>`` and the
        calibration lines.

        Without future ground truth (the testing split: every ``gt_trajs`` invalid after step 10) no
        metric can be computed: ``result`` is ``{'has_ground_truth': 0.0, 'mAP': nan, 'minADE': nan,
        'minFDE': nan, 'MissRate': nan, 'num_scenarios': n, 'num_objects': m}`` (``mAP`` present, as
        the training loop's best-checkpoint logic reads it, and NaN so that it never counts as a best).
    """
    MetricsSetup(eval_second, num_modes_for_eval)  # validates the arguments before any work
    flat = flatten_predictions(pred_dicts)
    check_unique_objects(flat)
    if not has_future_ground_truth(flat):
        result = {
            "has_ground_truth": 0.0,
            **{k: math.nan for k in HEADLINE},
            "num_scenarios": float(len(group_by_scenario(flat))),
            "num_objects": float(len(flat)),
        }
        text = "\n".join(
            ["no future ground truth in the predictions (testing split?): no metrics"] + [f"{k}: nan" for k in HEADLINE]
        )
        return result, text
    report = compute_waymo_metrics(flat, num_modes_for_eval, eval_second, batch_size)
    result = dict(report.result_dict)
    result["has_ground_truth"] = 1.0
    result["num_scenarios"], result["num_objects"] = float(report.num_scenarios), float(report.num_objects)
    calib = calibration_metrics(flat)
    result["calib/available"] = 1.0 if calib["available"] else 0.0
    lines = [report.table, *(f"{k}: {result[k]:.4f}" for k in HEADLINE)]
    if calib["available"]:
        for key, value in calib.items():
            if key != "available":
                result[f"calib/{key}"] = float(value)
        lines.append(
            "calibration (nearest mode; calibrated: 0.393 / 0.865): "
            + ", ".join(
                f"within 1/2 sigma @{h}s {calib[f'within_1sigma_{h}s']:.3f} / {calib[f'within_2sigma_{h}s']:.3f}"
                for h in (3, 5, 8)
            )
        )
        lines.append(
            f"calibration NLL per point: mixture {calib['nll_mixture']:.4f}, nearest mode {calib['nll_nearest_mode']:.4f}"
        )
    else:
        lines.append(f"calibration: unavailable ({calib['reason']})")
    return result, "\n".join(lines)


def summarize(result: Mapping[str, float]) -> dict[str, Any]:
    """The ``metrics`` / ``per_type`` / ``per_breakdown`` / ``object_counts`` / ``calibration`` parts of
    the JSON schema, from an :func:`evaluate_predictions` result."""
    out: dict[str, Any] = {"metrics": {}, "per_type": {}, "per_breakdown": {}, "object_counts": {}, "calibration": {}}
    if not result.get("has_ground_truth"):
        out["metrics"] = {k: result.get(k, math.nan) for k in HEADLINE}
        return out
    for metric in METRIC_NAMES:
        for name in EVAL_TYPES:
            out["per_type"].setdefault(name, {})[metric] = result[f"{metric} - {name}"]
        for key, value in result.items():
            if key.startswith(f"{metric} - TYPE_"):
                out["per_breakdown"].setdefault(key[len(metric) + 3 :].strip(), {})[metric] = value
    out["metrics"] = {k: result[k] for k in HEADLINE}
    out["metrics"]["OverlapRate"] = sum(out["per_type"][t]["OverlapRate"] for t in EVAL_TYPES) / len(EVAL_TYPES)
    out["object_counts"] = {k: int(v) for k, v in result.items() if k.startswith("TYPE_") and "\t" not in k}
    calib = {k[len("calib/") :]: v for k, v in result.items() if k.startswith("calib/")}
    out["calibration"] = {**calib, "available": bool(calib.get("available", 0.0))}
    return out


def _clean(value: Any) -> Any:
    """NaN/inf -> None, recursively (strict JSON)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Mapping):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    return value


def input_noise_of(data_cfg: Mapping[str, Any]) -> dict[str, Any] | None:
    """The ``input_noise`` field of an evaluation of ``data_cfg`` (``DATA_CONFIG``): its ``INPUT_NOISE`` as a
    dict when enabled, else None (clean inputs)."""
    noise = data_cfg.get("INPUT_NOISE")
    return dict(noise) if noise is not None and noise.get("ENABLED", False) else None


def build_eval_record(
    result: Mapping[str, float],
    name: str | None = None,
    result_pkl: str | Path | None = None,
    eval_second: int = 8,
    num_modes_for_eval: int = 6,
    input_noise: Any = None,
) -> dict[str, Any]:
    """The JSON record of the module docstring (not yet written)."""
    record: dict[str, Any] = {
        "schema": EVAL_SCHEMA,
        "name": name,
        "result_pkl": None if result_pkl is None else str(result_pkl),
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "eval_second": eval_second,
        "num_modes_for_eval": num_modes_for_eval,
        "has_ground_truth": bool(result.get("has_ground_truth")),
        "input_noise": input_noise,
        "num_scenarios": None,
        "num_objects": None,
    }
    if "num_objects" in result:
        record["num_objects"], record["num_scenarios"] = int(result["num_objects"]), int(result["num_scenarios"])
    record.update(summarize(result))
    record["result_dict"] = dict(result)
    return _clean(record)


def write_eval_json(path: str | Path, result: Mapping[str, float], **kwargs: Any) -> Path:
    """Write :func:`build_eval_record` ``(result, **kwargs)`` to ``path`` atomically; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    record = build_eval_record(result, **kwargs)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(record, f, indent=2, allow_nan=False)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path
