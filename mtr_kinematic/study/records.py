"""The run records: one small JSON file per finished run (and one for constant velocity) that lets a suite be
finished across machines and its tables be rebuilt without the run folders.

With a records folder (``records``; ``tools/reproduce.py --records``, by default :data:`DEFAULT_RECORDS` of the
suite: ``docs/results/converged/`` for ``converged``), every finished run also writes a small JSON record there,
``<run name>.json`` (:func:`run_record`: its settings, the per-epoch in-training validation metrics, every
evaluation's metrics, per type, calibration and object counts; no weights, no predictions), and constant velocity
(fitted on the suite's training split, evaluated like the models under every condition) writes
``constant_velocity.json`` (:func:`constant_velocity_record`). A run that has a record is not trained nor evaluated
again, even where its run folder is absent (the records hold the suite folder's path as ``<out>``); a record written
for other settings is refused (:class:`RecordError`, from :func:`load_record`).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence

from .suites import REPO_ROOT, RunSpec, SuiteSpec

__all__ = [
    "RECORD_SCHEMA",
    "CONSTANT_VELOCITY",
    "CONSTANT_VELOCITY_RECORD",
    "OUT_PLACEHOLDER",
    "EVAL_RECORD_KEYS",
    "DEFAULT_RECORDS",
    "RecordError",
    "records_folder",
    "run_record",
    "constant_velocity_record",
    "constant_velocity_source",
    "write_record",
    "load_record",
    "load_run_record",
    "load_constant_velocity",
]

RECORD_SCHEMA = "mtr_kinematic.study_record/1"
"""``schema`` of the records :func:`run_record` and :func:`constant_velocity_record` write."""
CONSTANT_VELOCITY = "constant velocity"
"""The name of the constant-velocity baseline in the records and the tables."""
CONSTANT_VELOCITY_RECORD = "constant_velocity.json"
OUT_PLACEHOLDER = "<out>"
"""How a record writes the suite folder (``--out``) in the paths of its settings."""
EVAL_RECORD_KEYS = (
    "name",
    "eval_second",
    "num_modes_for_eval",
    "has_ground_truth",
    "input_noise",
    "num_scenarios",
    "num_objects",
    "metrics",
    "per_type",
    "object_counts",
    "calibration",
)
"""What a record keeps of each ``eval_metrics.json`` (:mod:`mtr_kinematic.evaluation.report`): everything the tables
read; not the flat ``result_dict``, the per-horizon breakdown or the path of the predictions."""


#: The records folder ``tools/reproduce.py`` gives a suite without ``--records`` (:func:`records_folder`; the other
#: suites: none). :func:`~mtr_kinematic.study.runner.run_suite` itself writes records only where it is given a folder.
DEFAULT_RECORDS: Dict[str, Path] = {"converged": REPO_ROOT / "docs" / "results" / "converged"}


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
    return _portable(
        {
            "cfg_file": run.cfg_file,
            "sets": run.sets,
            "seed": run.seed,
            "epochs": optim.NUM_EPOCHS if run.epochs is None else run.epochs,
            "batch_size": optim.BATCH_SIZE_PER_GPU if run.batch_size is None else run.batch_size,
            "max_iters": run.max_iters,
            "scenes": suite.scenes,
        },
        out,
    )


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
    return {
        tag: [[int(e), float(f"{v:.7g}")] for e, v in points]
        for tag, points in read_scalars(board).items()
        if tag.startswith("eval/")
    }


def run_record(suite: SuiteSpec, run: RunSpec, out: Path, entry: Mapping[str, Any]) -> Dict[str, Any]:
    """The record of a finished run (``entry``: its status entry from :mod:`~mtr_kinematic.study.runner`, status
    ok), as :func:`load_record` reads it::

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
        "schema": RECORD_SCHEMA,
        "kind": "run",
        "suite": suite.name,
        "name": run.name,
        "spec": _portable(asdict(run), out),
        "settings": _run_settings(suite, run, out),
        "epochs": entry["epochs"],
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


def constant_velocity_source(suite: SuiteSpec) -> RunSpec:
    """The run whose data settings constant velocity uses: the first on the whole training split (100pct)."""
    return next((r for r in suite.runs if r.fraction == "100pct"), suite.runs[0])


def _constant_velocity_settings(suite: SuiteSpec, out: Path) -> Dict[str, Any]:
    from mtr_kinematic.config import load_config

    run = constant_velocity_source(suite)
    return _portable(
        {
            "data_config": load_config(run.cfg_file, list(run.sets)).DATA_CONFIG,
            "scenes": suite.scenes,
            "sigma": "isotropic, per type and future step, ML fit on the training split (clean inputs)",
            "num_modes_for_eval": 1,
        },
        out,
    )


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
    run = constant_velocity_source(suite)
    log(f"{CONSTANT_VELOCITY}: fitting on the training split, evaluating ({', '.join(suite.conditions)})")
    sigma, evals = evaluate_constant_velocity(
        load_config(run.cfg_file, list(run.sets)).DATA_CONFIG,
        {c: load_config(run.cfg_file, [*run.sets, *extra]).DATA_CONFIG for c, extra in suite.conditions.items()},
        CONSTANT_VELOCITY,
    )
    record = {
        "schema": RECORD_SCHEMA,
        "kind": "constant_velocity",
        "suite": suite.name,
        "name": CONSTANT_VELOCITY,
        "settings": _constant_velocity_settings(suite, out),
        "sigma": sigma_to_json(sigma),
        "evals": {c: {k: rec.get(k) for k in EVAL_RECORD_KEYS} for c, rec in evals.items()},
        "seconds": round(time.monotonic() - t0, 1),
        "created": _now(),
    }
    return json.loads(json.dumps(record))


def _dumps(value: Any, indent: int = 0) -> str:
    """JSON with one key a line and every list on one line (a record stays small and diffs line by line)."""
    if isinstance(value, dict) and value:
        pad = " " * (indent + 1)
        items = [f"{pad}{json.dumps(str(k))}: {_dumps(v, indent + 1)}" for k, v in value.items()]
        return "{\n" + ",\n".join(items) + "\n" + " " * indent + "}"
    return json.dumps(value, allow_nan=False)


def write_record(path: Path, record: Mapping[str, Any]) -> None:
    """Write ``record`` to ``path`` atomically, one key a line (:func:`load_record` reads it back)."""
    from mtr_kinematic.utils.atomic import atomic_open

    with atomic_open(path) as f:
        f.write((_dumps(record) + "\n").encode())


_ABSENT = "(absent)"


def _differences(theirs: Any, mine: Any, where: str = "") -> List[str]:
    """The fields (dotted paths) in which a record's ``theirs`` differs from ``mine``, each with both values."""
    if isinstance(theirs, dict) and isinstance(mine, dict):
        return [
            d
            for k in sorted(set(theirs) | set(mine), key=str)
            for d in _differences(theirs.get(k, _ABSENT), mine.get(k, _ABSENT), f"{where}{k}.")
        ]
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
            wrong += [
                f"{key}.{c} (absent in the record, evaluated in this suite)" for c in conditions if c not in evals
            ]
    if wrong:
        raise RecordError(
            f"{path} was written for other settings than this suite's: {'; '.join(wrong)}. Delete it "
            "to run it again with this suite's settings, or give the suite the settings it was written "
            "with (another --records folder keeps both)"
        )
    return record


def load_run_record(suite: SuiteSpec, run: RunSpec, out: Path, path: Path) -> Dict[str, Any]:
    """The record of ``run`` at ``path``, checked against this suite's spec and settings of the run
    (:class:`RecordError` otherwise)."""
    expected = {
        "schema": RECORD_SCHEMA,
        "kind": "run",
        "name": run.name,
        "spec": _portable(asdict(run), out),
        "settings": _run_settings(suite, run, out),
    }
    return load_record(path, expected, list(suite.conditions))


def load_constant_velocity(suite: SuiteSpec, out: Path, path: Path) -> Dict[str, Any]:
    """Constant velocity's record at ``path``, checked against this suite's data settings (:class:`RecordError`
    otherwise)."""
    expected = {
        "schema": RECORD_SCHEMA,
        "kind": "constant_velocity",
        "name": CONSTANT_VELOCITY,
        "settings": _constant_velocity_settings(suite, out),
    }
    return load_record(path, expected, list(suite.conditions))
