"""Waymo Motion Prediction challenge submissions: ``MotionChallengeSubmission`` protos in a tar.gz.

Per object of a ``result.pkl``: its WOMD track id (``object_id``) and its modes sorted by descending score,
at most :data:`MAX_TRAJECTORIES`, each the 16 world-frame points at track steps 15, 20, ..., 90 (2 Hz, 0.5 s
to 8 s after the current step 10), i.e. ``pred_trajs[k, 4::5]``, with the raw score as ``confidence``
(the proto asks for confidences comparable across scenes, so they are not renormalised per object).
The submission's metadata (every field the server requires) comes from a META YAML file, see
``cfgs/submission_meta_example.yaml`` and :data:`META_FIELDS`. The scenarios are written in shards of
``shard_size`` scenarios, each shard a complete ``MotionChallengeSubmission`` with the same metadata,
serialized to ``<unique_method_name>.binproto-<i>-of-<n>`` (characters other than ``A-Za-z0-9._-``
replaced by ``_``) inside the tar.gz.
"""

from __future__ import annotations

import io
import os
import re
import tarfile
import tempfile
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from mtr_kinematic.evaluation.predictions import flatten_predictions, group_by_scenario, sorted_modes
from mtr_kinematic.utils.safe_pickle import load_file

MAX_TRAJECTORIES = 6
"""Trajectories per object (the challenge evaluates 6; the proto accepts up to 8)."""
NUM_POINTS = 16
DEFAULT_SHARD_SIZE = 5000

META_FIELDS: dict[str, tuple[type, bool]] = {
    "account_name": (str, True),
    "unique_method_name": (str, True),
    "authors": (list, True),
    "affiliation": (str, True),
    "description": (str, True),
    "method_link": (str, True),
    "uses_lidar_data": (bool, True),
    "uses_camera_data": (bool, True),
    "uses_public_model_pretraining": (bool, True),
    "public_model_names": (list, False),
    "num_model_parameters": (str, False),
}
"""META field -> (type, required). ``num_model_parameters`` may be omitted when the checkpoint is given
(counted from it); an int is formatted (``2130000`` -> ``"2.13M"``); ``public_model_names`` defaults to []."""


def load_meta(path: str | Path | Mapping[str, Any]) -> dict[str, Any]:
    """Read and validate a META YAML file (or dict); ``ValueError`` naming the file and the bad field."""
    where = "META"
    if isinstance(path, Mapping):
        raw = dict(path)
    else:
        import yaml

        path = Path(path)
        where = str(path)
        if not path.is_file():
            raise FileNotFoundError(f"META file {path} does not exist")
        with path.open() as f:
            raw = yaml.safe_load(f)
        if not isinstance(raw, dict):
            raise ValueError(f"{path}: expected a mapping of the fields {list(META_FIELDS)}")
    unknown = sorted(set(raw) - set(META_FIELDS))
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {unknown}; allowed: {list(META_FIELDS)}")
    meta: dict[str, Any] = {}
    for name, (kind, required) in META_FIELDS.items():
        if name not in raw or raw[name] is None:
            if required:
                raise ValueError(f"{where}: field {name!r} is missing (a {kind.__name__}; the server requires it)")
            continue
        value = raw[name]
        if name == "num_model_parameters" and isinstance(value, int) and not isinstance(value, bool):
            value = format_num_parameters(value)
        if kind is bool and not isinstance(value, bool):
            raise ValueError(f"{where}: field {name!r} must be true or false, got {value!r}")
        if kind is str and (not isinstance(value, str) or not value.strip()):
            raise ValueError(f"{where}: field {name!r} must be a non-empty string, got {value!r}")
        if kind is list:
            if not isinstance(value, list) or not all(isinstance(v, str) and v.strip() for v in value):
                raise ValueError(f"{where}: field {name!r} must be a list of non-empty strings, got {value!r}")
            if name == "authors" and not value:
                raise ValueError(f"{where}: field 'authors' must name at least one author")
        meta[name] = value
    meta.setdefault("public_model_names", [])
    if meta["uses_public_model_pretraining"] and not meta["public_model_names"]:
        raise ValueError(
            f"{where}: field 'public_model_names' must list the models when uses_public_model_pretraining is true"
        )
    return meta


def format_num_parameters(n: int) -> str:
    """``2130000`` -> ``"2.13M"`` (the server takes a free-form string such as "2M")."""
    if n < 0:
        raise ValueError(f"num_model_parameters must be >= 0, got {n}")
    for scale, suffix in ((1e9, "B"), (1e6, "M"), (1e3, "K")):
        if n >= scale:
            return f"{n / scale:.2f}{suffix}"
    return str(n)


def count_checkpoint_parameters(ckpt: str | Path) -> int:
    """Number of model parameters in an MTR checkpoint (``model_state``, or a bare state dict).

    BatchNorm statistics (``running_mean``, ``running_var``, ``num_batches_tracked``) are buffers, not
    parameters, and are not counted.
    """
    from mtr_kinematic.utils.safe_pickle import load_torch

    state = load_torch(ckpt)  # weights only: refuses a checkpoint that would run code
    if isinstance(state, Mapping) and "model_state" in state:
        state = state["model_state"]
    if not isinstance(state, Mapping):
        raise ValueError(f"{ckpt}: expected a checkpoint with 'model_state' or a state dict")
    skip = ("running_mean", "running_var", "num_batches_tracked")
    return int(sum(v.numel() for k, v in state.items() if hasattr(v, "numel") and not k.endswith(skip)))


def load_infos(infos: Sequence[Mapping[str, Any]] | str | Path) -> list[Mapping[str, Any]]:
    """The split's info list (``processed_scenarios_<split>_infos.pkl``), from a path or as given."""
    if isinstance(infos, (str, Path)):
        path = Path(infos)
        if not path.is_file():
            raise FileNotFoundError(f"info file {path} does not exist")
        infos = load_file(path)
        if not isinstance(infos, (list, tuple)):
            raise ValueError(f"info file {path}: expected a list of per-scenario dicts, got {type(infos).__name__}")
    return list(infos)


def check_coverage(scenes: Mapping[str, set[int]], infos: Sequence[Mapping[str, Any]]) -> None:
    """Refuse predictions that miss a scenario of ``infos`` or one of its tracks to predict.

    ``scenes`` maps scenario id -> predicted object ids. Raises ``ValueError`` listing (up to 20 of) the
    missing scenarios, the scenarios with fewer predicted objects than ``tracks_to_predict``, and
    predicted scenarios that the info list does not know.
    """
    required = {str(i["scenario_id"]): len(i["tracks_to_predict"]["track_index"]) for i in infos}
    missing = [s for s in required if s not in scenes]
    short = [f"{s} ({len(scenes[s])} of {n})" for s, n in required.items() if s in scenes and len(scenes[s]) < n]
    unknown = [s for s in scenes if s not in required]
    problems = [
        f"{len(ids)} scenario(s) {what}: {ids[:20]}{' ...' if len(ids) > 20 else ''}"
        for what, ids in (
            ("without predictions", missing),
            ("missing tracks_to_predict", short),
            ("not in the info list", unknown),
        )
        if ids
    ]
    if problems:
        raise ValueError("submission refused: " + "; ".join(problems))


def scenario_prediction(objects: Sequence[Mapping[str, Any]]) -> Any:
    """One ``ChallengeScenarioPredictions`` for the prediction dicts of one scenario (duplicate object
    ids, e.g. a distributed sampler's padding, keep their first occurrence)."""
    from waymo_open_dataset.protos import motion_submission_pb2 as pb

    out = pb.ChallengeScenarioPredictions(scenario_id=str(objects[0]["scenario_id"]))
    seen: set[int] = set()
    for obj in objects:
        oid = int(obj["object_id"])
        if oid in seen:
            continue
        seen.add(oid)
        trajs = np.asarray(obj["pred_trajs"])
        where = f"scenario {out.scenario_id} object {oid}"
        if trajs.ndim != 3 or trajs.shape[1] != 80 or trajs.shape[2] != 2 or not np.issubdtype(trajs.dtype, np.number):
            raise ValueError(f"{where}: pred_trajs must be (K, 80, 2) numbers, got {trajs.shape} {trajs.dtype}")
        scores = np.asarray(obj["pred_scores"])
        if scores.shape != (trajs.shape[0],) or not np.issubdtype(scores.dtype, np.number):
            raise ValueError(
                f"{where}: pred_scores must be ({trajs.shape[0]},) numbers, got {scores.shape} {scores.dtype}"
            )
        for key, values in (("pred_trajs", trajs), ("pred_scores", scores)):
            if not np.isfinite(values).all():
                raise ValueError(f"{where}: {key} has NaN or inf values; the server rejects them")
        order = sorted_modes(obj)[:MAX_TRAJECTORIES]
        scores = scores.astype(np.float64)
        pred = out.single_predictions.predictions.add(object_id=oid)
        for k in order:
            points = trajs[k, 4::5].astype(np.float32)
            scored = pred.trajectories.add(confidence=float(scores[k]))
            scored.trajectory.center_x.extend(points[:, 0].tolist())
            scored.trajectory.center_y.extend(points[:, 1].tolist())
    return out


def write_submission(
    pred_dicts: Sequence[Any],
    meta: Mapping[str, Any] | str | Path,
    out_path: str | Path,
    infos: Sequence[Mapping[str, Any]] | str | Path | None = None,
    num_model_parameters: int | str | None = None,
    shard_size: int = DEFAULT_SHARD_SIZE,
) -> Path:
    """Write a challenge submission tar.gz for ``pred_dicts`` (a ``result.pkl``'s content).

    Args:
        pred_dicts: per-scene lists of prediction dicts (ground truth not needed: works on the testing split).
        meta: META YAML path or dict (:func:`load_meta`).
        out_path: the ``.tar.gz`` to write (parent folders created; written atomically).
        infos: the split's info list or info pkl; when given, a submission missing scenarios or tracks
            to predict is refused (:func:`check_coverage`).
        num_model_parameters: overrides META's (an int is formatted, e.g. ``"2.13M"``).
        shard_size: scenarios per serialized shard.

    Returns:
        ``out_path`` as a Path.
    """
    from waymo_open_dataset.protos import motion_submission_pb2 as pb

    meta = load_meta(meta)
    if num_model_parameters is not None:
        meta["num_model_parameters"] = (
            format_num_parameters(num_model_parameters)
            if isinstance(num_model_parameters, int)
            else str(num_model_parameters)
        )
    if not meta.get("num_model_parameters"):
        raise ValueError("META field 'num_model_parameters' is missing: set it in the META file or give the checkpoint")
    if shard_size < 1:
        raise ValueError(f"shard_size must be >= 1, got {shard_size}")
    scenes = group_by_scenario(flatten_predictions(pred_dicts))
    if infos is not None:
        check_coverage({str(s[0]["scenario_id"]): {int(o["object_id"]) for o in s} for s in scenes}, load_infos(infos))
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    num_shards = (len(scenes) + shard_size - 1) // shard_size
    fd, tmp = tempfile.mkstemp(dir=out_path.parent, prefix=out_path.name, suffix=".tmp")
    os.close(fd)
    try:
        with tarfile.open(tmp, "w:gz") as tar:
            for i in range(num_shards):
                sub = pb.MotionChallengeSubmission(
                    submission_type=pb.MotionChallengeSubmission.MOTION_PREDICTION,
                    account_name=meta["account_name"],
                    unique_method_name=meta["unique_method_name"],
                    authors=meta["authors"],
                    affiliation=meta["affiliation"],
                    description=meta["description"],
                    method_link=meta["method_link"],
                    uses_lidar_data=meta["uses_lidar_data"],
                    uses_camera_data=meta["uses_camera_data"],
                    uses_public_model_pretraining=meta["uses_public_model_pretraining"],
                    public_model_names=meta["public_model_names"],
                    num_model_parameters=meta["num_model_parameters"],
                )
                for scene in scenes[i * shard_size : (i + 1) * shard_size]:
                    sub.scenario_predictions.append(scenario_prediction(scene))
                data = sub.SerializeToString()
                stem = re.sub(r"[^A-Za-z0-9._-]+", "_", meta["unique_method_name"])
                info = tarfile.TarInfo(f"{stem}.binproto-{i:05d}-of-{num_shards:05d}")
                info.size = len(data)
                tar.addfile(info, io.BytesIO(data))
        os.replace(tmp, out_path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return out_path


def read_submission(path: str | Path) -> list[Any]:
    """The ``MotionChallengeSubmission`` shards of a submission tar.gz, in file order."""
    from waymo_open_dataset.protos import motion_submission_pb2 as pb

    shards = []
    with tarfile.open(str(path), "r:gz") as tar:
        for member in tar.getmembers():
            sub = pb.MotionChallengeSubmission()
            sub.ParseFromString(tar.extractfile(member).read())
            shards.append(sub)
    return shards
