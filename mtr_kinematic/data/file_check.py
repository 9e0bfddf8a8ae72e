"""The preprocessed files at the dataset's boundary: what a scene pickle and an info list must hold.

:func:`check_scene` and :func:`check_infos` read exactly the keys :class:`~mtr_kinematic.data.dataset.
WaymoDataset` reads, with the types and shapes it needs, so a malformed, truncated or foreign file
ends in one :class:`DataFileError` naming the file and the key, not in an error deep inside the
feature code (or in NaN features). Files written by ``tools/preprocess_waymo.py``, by upstream MTR's
preprocessing and by the synthetic generator pass.

Scene keys (``A`` tracks, ``T`` steps, ``P`` map points)::

    scenario_id: str;  current_time_index: int in [0, T);  sdc_track_index: int in [0, A)
    timestamps_seconds: T' >= current_time_index + 1 finite numbers (s)
    track_infos: {object_id: A ids, object_type: A strings, trajs: (A, T, 10) finite numbers,
                  [x, y, z, length, width, height, heading, vx, vy, valid] in metres, rad, m/s}
    tracks_to_predict: {track_index: ints in [0, A)}
    map_infos: {all_polylines: (P, 7) finite numbers}    (not read with WITHOUT_HDMAP)
"""

from __future__ import annotations

from numbers import Integral
from typing import Any, Mapping, Sequence

import numpy as np

__all__ = ["DataFileError", "check_scene", "check_infos"]


class DataFileError(ValueError):
    """A preprocessed file does not hold what the dataset reads; the message names the file and the key."""


def _fail(source: str, key: str, what: str) -> DataFileError:
    return DataFileError(f"{source}: {key} {what}; re-create the file with tools/preprocess_waymo.py")


def _mapping(node: Any, source: str, key: str, required: Sequence[str]) -> Mapping[str, Any]:
    if not isinstance(node, Mapping):
        raise _fail(source, key, f"must be a dict, got {type(node).__name__}")
    missing = [k for k in required if k not in node]
    if missing:
        raise _fail(source, key, f"lacks {missing} (has {sorted(map(str, node))[:12]})")
    return node


def _int(value: Any, source: str, key: str, low: int, high: int | None = None) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (Integral, np.integer)):
        raise _fail(source, key, f"must be an int, got {value!r}")
    if value < low or (high is not None and value >= high):
        raise _fail(source, key, f"= {value} is outside [{low}, {high if high is not None else 'inf'})")
    return int(value)


def _numeric_array(value: Any, source: str, key: str, ndim: int) -> np.ndarray:
    try:
        arr = np.asarray(value)
    except Exception as err:  # noqa: BLE001 - ragged lists and the like
        raise _fail(source, key, f"is not an array ({type(err).__name__}: {err})") from None
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
        raise _fail(source, key, f"must hold numbers, got dtype {arr.dtype}")
    if arr.ndim != ndim:
        raise _fail(source, key, f"must have {ndim} dimensions, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise _fail(source, key, "holds NaN or inf")
    return arr


def _sequence(value: Any, source: str, key: str, length: int | None = None) -> Sequence[Any]:
    if isinstance(value, (str, bytes, Mapping)) or not hasattr(value, "__len__"):
        raise _fail(source, key, f"must be a list, got {type(value).__name__}")
    if length is not None and len(value) != length:
        raise _fail(source, key, f"has {len(value)} entries, expected {length} (one per track)")
    return value


def check_scene(scene: Any, source: str, without_hdmap: bool = False) -> None:
    """Raise :class:`DataFileError` unless ``scene`` (the content of ``source``) is a scene the dataset can read."""
    _mapping(
        scene,
        source,
        "the scene",
        [
            "scenario_id",
            "timestamps_seconds",
            "current_time_index",
            "sdc_track_index",
            "tracks_to_predict",
            "track_infos",
        ]
        + ([] if without_hdmap else ["map_infos"]),
    )
    if not isinstance(scene["scenario_id"], (str, np.str_)) or not str(scene["scenario_id"]):
        raise _fail(source, "scenario_id", f"must be a non-empty string, got {scene['scenario_id']!r}")
    tracks = _mapping(scene["track_infos"], source, "track_infos", ["object_id", "object_type", "trajs"])
    trajs = _numeric_array(tracks["trajs"], source, "track_infos.trajs", 3)
    num_tracks, num_steps = trajs.shape[0], trajs.shape[1]
    if num_tracks == 0 or trajs.shape[2] != 10:
        raise _fail(source, "track_infos.trajs", f"must be (A >= 1, T, 10), got {trajs.shape}")
    cur = _int(scene["current_time_index"], source, "current_time_index", 0, num_steps)
    _int(scene["sdc_track_index"], source, "sdc_track_index", 0, num_tracks)
    stamps = _numeric_array(
        _sequence(scene["timestamps_seconds"], source, "timestamps_seconds"), source, "timestamps_seconds", 1
    )
    if len(stamps) < cur + 1:
        raise _fail(
            source, "timestamps_seconds", f"has {len(stamps)} entries, fewer than current_time_index + 1 = {cur + 1}"
        )
    ids = _sequence(tracks["object_id"], source, "track_infos.object_id", num_tracks)
    if not all(isinstance(i, (Integral, np.integer)) and not isinstance(i, bool) for i in ids):
        raise _fail(source, "track_infos.object_id", "must hold ints")
    types = _sequence(tracks["object_type"], source, "track_infos.object_type", num_tracks)
    if not all(isinstance(t, (str, np.str_)) for t in types):
        raise _fail(source, "track_infos.object_type", "must hold strings (TYPE_VEHICLE, ...)")
    ttp = _mapping(scene["tracks_to_predict"], source, "tracks_to_predict", ["track_index"])
    index = _sequence(ttp["track_index"], source, "tracks_to_predict.track_index")
    for i, value in enumerate(index):
        _int(value, source, f"tracks_to_predict.track_index[{i}]", 0, num_tracks)
    if not without_hdmap:
        maps = _mapping(scene["map_infos"], source, "map_infos", ["all_polylines"])
        points = _numeric_array(maps["all_polylines"], source, "map_infos.all_polylines", 2)
        if points.shape[0] and points.shape[1] != 7:
            raise _fail(source, "map_infos.all_polylines", f"must be (P, 7), got {points.shape}")


def check_infos(infos: Any, source: str) -> None:
    """Raise :class:`DataFileError` unless ``infos`` is an info list: dicts with a ``scenario_id`` string (a file
    name part: no ``/``) and ``tracks_to_predict`` lists of equal length, ``track_index`` ints >= 0 and
    ``object_type`` strings (the keys the dataset and its filters read)."""
    if not isinstance(infos, list):
        raise DataFileError(
            f"{source}: an info file must hold a list of per-scenario dicts, got {type(infos).__name__}"
        )
    for i, info in enumerate(infos):
        where = f"entry {i}"
        _mapping(info, source, where, ["scenario_id", "tracks_to_predict"])
        sid = info["scenario_id"]
        if not isinstance(sid, (str, np.str_)) or not str(sid) or "/" in str(sid) or str(sid) in (".", ".."):
            raise _fail(source, f"{where}.scenario_id", f"must be a scenario id string, got {sid!r}")
        ttp = _mapping(info["tracks_to_predict"], source, f"{where}.tracks_to_predict", ["track_index", "object_type"])
        index = _sequence(ttp["track_index"], source, f"{where}.tracks_to_predict.track_index")
        for key, values in ttp.items():
            if len(_sequence(values, source, f"{where}.tracks_to_predict.{key}")) != len(index):
                raise _fail(
                    source, f"{where}.tracks_to_predict.{key}", f"has {len(values)} entries, track_index {len(index)}"
                )
        for j, value in enumerate(index):
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, (Integral, np.integer)) or value < 0:
                raise _fail(
                    source, f"{where}.tracks_to_predict.track_index[{j}]", f"must be an int >= 0, got {value!r}"
                )
        if not all(isinstance(t, (str, np.str_)) for t in ttp["object_type"]):
            raise _fail(source, f"{where}.tracks_to_predict.object_type", "must hold strings (TYPE_VEHICLE, ...)")
