"""Scene statistics of preprocessed WOMD-style scenario pickles (real or synthetic).

Pure functions over the sample dicts that ``tools/preprocess_waymo.py`` (or upstream MTR's
``data_preprocess.py``) writes: ``track_infos['trajs']`` float32 (N, 91, 10) with the channels
``[x, y, z, length, width, height, heading, vx, vy, valid]`` in the world frame (metres, rad, m/s),
``map_infos`` with the feature lists and ``all_polylines`` (P, 7). ``tools/womd_stats.py`` is the
command-line front end.

Two kinds of statistics:

* **per scene** (one number per scenario; summarised over scenes as mean / min / p5 / median / p95 / max):
  track counts by type and by moving/static, tracks to predict by type, map features by kind, map
  points, 20-point polylines after the dataset's split, validity (share of valid states, tracks that
  start late / end early / have an interior gap);
* **pooled** (one value per state or per step pair of the moving tracks, pooled over all scenes;
  summarised as p5 / median / p95 / p99): speed, acceleration (speed difference / 0.1 s), |yaw rate|
  (wrapped heading difference / 0.1 s), |curvature| (|yaw rate| / speed, speed > 2 m/s), position jitter
  (norm of the xy second difference over three consecutive valid steps, m), distance to the nearest
  lane centre point (m, every 5th step).

A track is **moving** when the xy bounding box of its valid positions has a diagonal of at least
:data:`MOVING_EXTENT_M` metres, **static** otherwise (parked cars, standing pedestrians). Tracks with no
valid state count as static.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Iterator, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from mtr_kinematic.utils.safe_pickle import load_file

__all__ = [
    "MOVING_EXTENT_M",
    "TRACK_TYPES",
    "MAP_KINDS",
    "SceneStats",
    "scene_stats",
    "iter_samples",
    "sample_paths",
    "collect_stats",
    "summarize",
    "format_table",
    "save_histograms",
]

MOVING_EXTENT_M = 2.0
"""Bounding-box diagonal (m) of the valid xy positions from which a track counts as moving."""

DT = 0.1
TRACK_TYPES: Tuple[str, ...] = ("TYPE_VEHICLE", "TYPE_PEDESTRIAN", "TYPE_CYCLIST", "TYPE_OTHER")
MAP_KINDS: Tuple[str, ...] = ("lane", "road_line", "road_edge", "stop_sign", "crosswalk", "speed_bump")
_SHORT = {"TYPE_VEHICLE": "vehicle", "TYPE_PEDESTRIAN": "pedestrian", "TYPE_CYCLIST": "cyclist", "TYPE_OTHER": "other"}
_POOLED_TYPES = ("TYPE_VEHICLE", "TYPE_PEDESTRIAN", "TYPE_CYCLIST")
_MAX_POOLED_PER_SCENE = 1500  # values kept per pooled statistic and scene (evenly strided)
_LANE_DIST_STRIDE = 5  # lane distances at every 5th step
_SPLIT_DIRS = {
    "training": "processed_scenarios_training",
    "validation": "processed_scenarios_validation",
    "testing": "processed_scenarios_testing",
    "validation_interactive": "processed_scenarios_validation_interactive",
    "testing_interactive": "processed_scenarios_testing_interactive",
}

PathLike = Union[str, Path]


@dataclass
class SceneStats:
    """Statistics of one scene: ``scalars`` (name -> number) and ``pooled`` (name -> float64 (K,))."""

    scenario_id: str
    scalars: Dict[str, float] = field(default_factory=dict)
    pooled: Dict[str, np.ndarray] = field(default_factory=dict)


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def _thin(values: np.ndarray, limit: int = _MAX_POOLED_PER_SCENE) -> np.ndarray:
    """At most ``limit`` values, evenly strided (deterministic)."""
    values = np.asarray(values, dtype=np.float64).ravel()
    if len(values) <= limit:
        return values
    return values[np.linspace(0, len(values) - 1, limit).astype(np.int64)]


def _nearest_distance(queries: np.ndarray, points: np.ndarray, chunk: int = 256) -> np.ndarray:
    """Distance (Q,) from each query xy (Q, 2) to the nearest of ``points`` (P, 2) (inf without points)."""
    if len(points) == 0:
        return np.full(len(queries), np.inf)
    pts = points.astype(np.float64)
    # Centre coordinates so that float32 keeps cm precision far from the origin.
    origin = pts.mean(axis=0)
    pts32 = (pts - origin).astype(np.float32)
    q32 = (queries - origin).astype(np.float32)
    out = np.empty(len(queries))
    p_sq = (pts32**2).sum(axis=1)
    for i in range(0, len(queries), chunk):
        q = q32[i : i + chunk]
        d2 = (q**2).sum(axis=1)[:, None] + p_sq[None, :] - 2.0 * q @ pts32.T
        out[i : i + chunk] = np.sqrt(np.maximum(d2.min(axis=1), 0.0))
    return out


def _split_segments(all_polylines: np.ndarray) -> int:
    """Number of 20-point polylines the dataset makes of ``all_polylines`` (upstream's 1 m break rule)."""
    if len(all_polylines) == 0:
        return 0
    from mtr_kinematic.data.dataset import split_polylines  # torch import only when needed

    segments, _ = split_polylines(all_polylines)
    return int(len(segments))


def scene_stats(sample: Mapping[str, Any]) -> SceneStats:
    """Statistics of one preprocessed sample dict (see the module docstring for every name).

    Args:
        sample: a ``sample_<id>.pkl`` dict (``track_infos``, ``map_infos``, ``tracks_to_predict``, ...).

    Returns:
        :class:`SceneStats` with scalar names such as ``tracks``, ``tracks_vehicle``, ``static_share``,
        ``ttp_pedestrian``, ``map_lane``, ``map_points``, ``polylines_20``, ``valid_share`` and pooled
        names such as ``speed_vehicle`` (m/s), ``accel_vehicle`` (m/s^2), ``yaw_rate_vehicle`` (rad/s),
        ``curvature_vehicle`` (1/m), ``jitter_moving_vehicle`` / ``jitter_static_vehicle`` (m),
        ``lane_dist_moving_vehicle`` (m).
    """
    tracks = sample["track_infos"]
    trajs = np.asarray(tracks["trajs"], dtype=np.float64)
    types = list(tracks["object_type"])
    if trajs.ndim != 3 or trajs.shape[-1] != 10 or len(types) != len(trajs):
        raise ValueError(
            f"track_infos: trajs must be (N, T, 10) with N object types, got {trajs.shape} and {len(types)} types"
        )
    st = SceneStats(str(sample.get("scenario_id", "")))
    sc, pooled = st.scalars, st.pooled
    n = len(trajs)
    valid = trajs[..., 9] > 0 if n else np.zeros((0, 0), dtype=bool)
    xy = trajs[..., 0:2]

    moving = _moving(xy, valid)
    _count_tracks(sc, types, moving)
    _count_tracks_to_predict(sc, sample, types, moving)
    _count_validity(sc, valid)
    lane_xy = _count_map(sc, sample)
    _pool_motion(pooled, trajs, types, valid, moving, lane_xy)
    return st


def _moving(xy: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``(N,)`` bool: tracks whose valid positions ``xy (N, T, 2)`` span at least :data:`MOVING_EXTENT_M`."""
    n = len(xy)
    moving = np.zeros(n, dtype=bool)
    for i in range(n):
        if valid[i].any():
            p = xy[i, valid[i]]
            moving[i] = float(np.linalg.norm(p.max(axis=0) - p.min(axis=0))) >= MOVING_EXTENT_M
    return moving


def _count_tracks(sc: Dict[str, float], types: List[str], moving: np.ndarray) -> None:
    """``tracks``, ``tracks_/moving_/static_<type>``, ``static_share`` (and of vehicles) into ``sc``."""
    n = len(types)
    sc["tracks"] = n
    for t in TRACK_TYPES:
        of_type = np.array([x == t for x in types], dtype=bool)
        sc[f"tracks_{_SHORT[t]}"] = int(of_type.sum())
        sc[f"moving_{_SHORT[t]}"] = int((of_type & moving).sum())
        sc[f"static_{_SHORT[t]}"] = int((of_type & ~moving).sum())
    sc["static_share"] = float((~moving).mean()) if n else 0.0
    sc["static_share_vehicle"] = (sc["static_vehicle"] / sc["tracks_vehicle"]) if sc["tracks_vehicle"] else 0.0


def _count_tracks_to_predict(
    sc: Dict[str, float], sample: Mapping[str, Any], types: List[str], moving: np.ndarray
) -> None:
    """``ttp``, ``ttp_<type>``, ``ttp_moving_share`` and ``objects_of_interest`` into ``sc``."""
    ttp = sample.get("tracks_to_predict", {"track_index": []})
    idx = list(ttp["track_index"])
    sc["ttp"] = len(idx)
    for t in _POOLED_TYPES:
        sc[f"ttp_{_SHORT[t]}"] = sum(types[i] == t for i in idx)
    sc["ttp_moving_share"] = float(np.mean([moving[i] for i in idx])) if idx else 0.0
    sc["objects_of_interest"] = len(sample.get("objects_of_interest", []))


def _count_validity(sc: Dict[str, float], valid: np.ndarray) -> None:
    """``valid_share`` and the counts of late, early-ending, gapped and fully valid tracks of ``valid (N, T)``."""
    n = len(valid)
    if n:
        any_valid = valid.any(axis=1)
        first = np.argmax(valid, axis=1)
        last = valid.shape[1] - 1 - np.argmax(valid[:, ::-1], axis=1)
        span = last - first + 1
        inner_gap = valid.sum(axis=1) < span
        sc["valid_share"] = float(valid.mean())
        sc["tracks_late"] = int((any_valid & (first > 0)).sum())
        sc["tracks_early_end"] = int((any_valid & (last < valid.shape[1] - 1)).sum())
        sc["tracks_with_gap"] = int((any_valid & inner_gap).sum())
        sc["tracks_fully_valid"] = int(valid.all(axis=1).sum())
    else:
        for k in ("valid_share", "tracks_late", "tracks_early_end", "tracks_with_gap", "tracks_fully_valid"):
            sc[k] = 0


def _count_map(sc: Dict[str, float], sample: Mapping[str, Any]) -> np.ndarray:
    """The ``map_*`` counts, ``polylines_20``, ``map_extent_m`` and ``signals_current`` into ``sc``; returns the lane
    points ``(L, 2)``."""
    map_infos = sample["map_infos"]
    polylines = np.asarray(map_infos["all_polylines"])
    sc["map_features"] = sum(len(map_infos.get(k, [])) for k in MAP_KINDS)
    for k in MAP_KINDS:
        sc[f"map_{k}"] = len(map_infos.get(k, []))
    sc["map_points"] = int(len(polylines))
    sc["polylines_20"] = _split_segments(polylines)
    lane_pts = [polylines[e["polyline_index"][0] : e["polyline_index"][1], 0:2] for e in map_infos.get("lane", [])]
    lane_xy = np.concatenate(lane_pts, axis=0) if lane_pts else np.zeros((0, 2))
    if len(polylines):
        ext = polylines[:, 0:2].max(axis=0) - polylines[:, 0:2].min(axis=0)
        sc["map_extent_m"] = float(np.sqrt(ext[0] * ext[1]))
    else:
        sc["map_extent_m"] = 0.0
    dyn = sample.get("dynamic_map_infos", {}).get("lane_id", [])
    cur = int(sample.get("current_time_index", 10))
    sc["signals_current"] = int(np.asarray(dyn[cur]).size) if len(dyn) > cur else 0
    return lane_xy


def _pool_motion(
    pooled: Dict[str, np.ndarray],
    trajs: np.ndarray,
    types: List[str],
    valid: np.ndarray,
    moving: np.ndarray,
    lane_xy: np.ndarray,
) -> None:
    """Pooled motion statistics per type (speed, acceleration, yaw rate, curvature, jitter, distance to the nearest
    lane point) of moving tracks, and jitter and lane distance of static ones, into ``pooled``."""
    n = len(trajs)
    for t in _POOLED_TYPES:
        name = _SHORT[t]
        rows = [i for i in range(n) if types[i] == t]
        speed_l, acc_l, yaw_l, curv_l, jit_m, jit_s, ld_m, ld_s = ([] for _ in range(8))
        for i in rows:
            v = valid[i]
            if not v.any():
                continue
            tr = trajs[i]
            triple = v[2:] & v[1:-1] & v[:-2]
            second = np.linalg.norm(tr[2:, 0:2] - 2.0 * tr[1:-1, 0:2] + tr[:-2, 0:2], axis=1)[triple]
            sampled = v.copy()
            sampled[np.arange(len(v)) % _LANE_DIST_STRIDE != 0] = False
            if not moving[i]:
                jit_s.append(second)
                if t != "TYPE_PEDESTRIAN":
                    ld_s.append(tr[sampled, 0:2])
                continue
            speed = np.hypot(tr[:, 7], tr[:, 8])
            pair = v[1:] & v[:-1]
            yaw = np.abs(_wrap(np.diff(tr[:, 6]))) / DT
            mean_speed = 0.5 * (speed[1:] + speed[:-1])
            speed_l.append(speed[v])
            acc_l.append((np.diff(speed) / DT)[pair])
            yaw_l.append(yaw[pair])
            fast = pair & (mean_speed > 2.0)
            curv_l.append(yaw[fast] / mean_speed[fast])
            jit_m.append(second)
            if t != "TYPE_PEDESTRIAN":
                ld_m.append(tr[sampled, 0:2])
        for key, parts in (
            (f"speed_{name}", speed_l),
            (f"accel_{name}", acc_l),
            (f"yaw_rate_{name}", yaw_l),
            (f"curvature_{name}", curv_l),
            (f"jitter_moving_{name}", jit_m),
            (f"jitter_static_{name}", jit_s),
        ):
            pooled[key] = _thin(np.concatenate(parts) if parts else np.zeros(0))
        if t != "TYPE_PEDESTRIAN":
            for key, parts in ((f"lane_dist_moving_{name}", ld_m), (f"lane_dist_static_{name}", ld_s)):
                q = np.concatenate(parts) if parts else np.zeros((0, 2))
                pooled[key] = _thin(_nearest_distance(q, lane_xy) if len(q) else np.zeros(0))


# --------------------------------------------------------------------------------------------------
# Reading a preprocessed root
# --------------------------------------------------------------------------------------------------


def _sample_dir(root: Path, split: str) -> Path:
    if split not in _SPLIT_DIRS:
        raise ValueError(f"split={split!r} is not one of {tuple(_SPLIT_DIRS)}")
    folder = root / _SPLIT_DIRS[split]
    if not folder.is_dir():
        present = sorted(p.name for p in root.glob("processed_scenarios_*") if p.is_dir()) if root.is_dir() else []
        raise FileNotFoundError(
            f"{folder} does not exist (a preprocessed root holds processed_scenarios_<split>/; "
            f"found: {present or 'nothing'}); preprocess with tools/preprocess_waymo.py"
        )
    return folder


def sample_paths(root: PathLike, split: str = "training", max_scenes: Optional[int] = None) -> List[Path]:
    """Sorted ``sample_*.pkl`` paths of ``split`` under a preprocessed ``root`` (the first ``max_scenes``)."""
    paths = sorted(_sample_dir(Path(root), split).glob("sample_*.pkl"))
    if not paths:
        raise FileNotFoundError(f"no sample_*.pkl in {_sample_dir(Path(root), split)}")
    return paths[:max_scenes] if max_scenes else paths


def _stats_of_path(path: Union[str, Path]) -> SceneStats:
    sample = load_file(path)
    try:
        return scene_stats(sample)
    except (KeyError, ValueError) as err:
        raise ValueError(f"{path}: {err}") from err


def iter_samples(root: PathLike, split: str = "training", max_scenes: Optional[int] = None) -> Iterator[dict]:
    """The sample dicts of ``split`` under ``root``, in file-name order."""
    for path in sample_paths(root, split, max_scenes):
        yield load_file(path)


def collect_stats(
    root: PathLike, split: str = "training", max_scenes: Optional[int] = None, workers: int = 1
) -> List[SceneStats]:
    """:func:`scene_stats` of every sample of ``split`` under ``root`` (``workers`` processes)."""
    paths = sample_paths(root, split, max_scenes)
    if workers <= 1 or len(paths) < 2:
        return [_stats_of_path(p) for p in paths]
    import multiprocessing as mp

    with mp.get_context("fork").Pool(workers) as pool:
        return list(pool.imap(_stats_of_path, [str(p) for p in paths], chunksize=4))


# --------------------------------------------------------------------------------------------------
# Summaries and output
# --------------------------------------------------------------------------------------------------


def summarize(stats: Sequence[SceneStats]) -> Dict[str, Any]:
    """Summary of many scenes.

    Returns:
        ``{'scenes': S, 'per_scene': {name: {mean, min, p5, median, p95, max}}, 'pooled': {name: {n, p5,
        median, p95, p99, mean}}}``; a pooled statistic with no values has ``n = 0`` and NaN quantiles.
    """
    if not stats:
        raise ValueError("summarize: no scenes")
    per_scene: Dict[str, Any] = {}
    for name in stats[0].scalars:
        vals = np.array([s.scalars[name] for s in stats], dtype=np.float64)
        p5, med, p95 = np.percentile(vals, [5, 50, 95])
        per_scene[name] = {
            "mean": float(vals.mean()),
            "min": float(vals.min()),
            "p5": float(p5),
            "median": float(med),
            "p95": float(p95),
            "max": float(vals.max()),
        }
    pooled: Dict[str, Any] = {}
    for name in stats[0].pooled:
        vals = np.concatenate([s.pooled[name] for s in stats])
        if len(vals):
            p5, med, p95, p99 = np.percentile(vals, [5, 50, 95, 99])
            pooled[name] = {
                "n": int(len(vals)),
                "p5": float(p5),
                "median": float(med),
                "p95": float(p95),
                "p99": float(p99),
                "mean": float(vals.mean()),
            }
        else:
            pooled[name] = {"n": 0, **{k: float("nan") for k in ("p5", "median", "p95", "p99", "mean")}}
    return {"scenes": len(stats), "per_scene": per_scene, "pooled": pooled}


def _fmt(x: float) -> str:
    if x != x:  # NaN
        return "-"
    if abs(x) >= 100 or float(x).is_integer():
        return f"{x:.0f}"
    if abs(x) >= 1:
        return f"{x:.2f}"
    return f"{x:.3g}"


def _cell_scene(s: Mapping[str, float], single: bool) -> str:
    if single:
        return _fmt(s["median"])
    return f"{_fmt(s['median'])} [{_fmt(s['p5'])}, {_fmt(s['p95'])}] ({_fmt(s['min'])}-{_fmt(s['max'])})"


def _cell_pooled(s: Mapping[str, float]) -> str:
    if not s["n"]:
        return "-"
    return f"{_fmt(s['median'])} [{_fmt(s['p5'])}, {_fmt(s['p95'])}] p99 {_fmt(s['p99'])}"


def format_table(summaries: Sequence[Mapping[str, Any]], names: Sequence[str]) -> str:
    """A Markdown table of one or more summaries side by side.

    Per-scene rows: ``median [p5, p95] (min-max)`` over scenes (just the value for a single scene);
    pooled rows: ``median [p5, p95] p99`` over the pooled values.
    """
    if len(summaries) != len(names) or not summaries:
        raise ValueError("format_table: one name per summary, at least one summary")
    header = "| statistic | " + " | ".join(f"{n} ({s['scenes']} scenes)" for n, s in zip(names, summaries)) + " |"
    lines = [header, "|---|" + "---|" * len(summaries)]
    keys = list(summaries[0]["per_scene"])
    for s in summaries[1:]:
        keys += [k for k in s["per_scene"] if k not in keys]
    for k in keys:
        cells = [(_cell_scene(s["per_scene"][k], s["scenes"] == 1) if k in s["per_scene"] else "-") for s in summaries]
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
    pkeys = list(summaries[0]["pooled"])
    for s in summaries[1:]:
        pkeys += [k for k in s["pooled"] if k not in pkeys]
    for k in pkeys:
        cells = [(_cell_pooled(s["pooled"][k]) if k in s["pooled"] else "-") for s in summaries]
        lines.append(f"| {k} (pooled) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def save_histograms(
    sets: Sequence[Sequence[SceneStats]], names: Sequence[str], out_dir: PathLike, only: Optional[Sequence[str]] = None
) -> List[Path]:
    """One PNG per statistic (``<name>.png`` in ``out_dir``) with the sets' normalised histograms overlaid.

    ``only``: the statistic names to plot (default: all); an unknown name raises ``ValueError``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    first = sets[0][0]
    if only is not None:
        unknown = sorted(set(only) - set(first.scalars) - set(first.pooled))
        if unknown:
            raise ValueError(f"unknown statistics {unknown}; allowed: {sorted(first.scalars) + sorted(first.pooled)}")
    for kind, keys in (("scalars", list(first.scalars)), ("pooled", list(first.pooled))):
        for key in keys:
            if only is not None and key not in only:
                continue
            data = []
            for stats in sets:
                if kind == "scalars":
                    data.append(np.array([s.scalars.get(key, np.nan) for s in stats], dtype=np.float64))
                else:
                    data.append(np.concatenate([s.pooled.get(key, np.zeros(0)) for s in stats]))
            data = [d[np.isfinite(d)] for d in data]
            allv = np.concatenate(data) if data else np.zeros(0)
            if not len(allv):
                continue
            lo, hi = np.percentile(allv, [0.5, 99.5]) if kind == "pooled" else (allv.min(), allv.max())
            if hi <= lo:
                hi = lo + 1.0
            bins = np.linspace(lo, hi, 41)
            fig, ax = plt.subplots(figsize=(5, 3.2))
            for d, n in zip(data, names):
                if len(d) == 1:
                    ax.axvline(d[0], label=f"{n} (1 scene)", color="k")
                elif len(d):
                    ax.hist(np.clip(d, lo, hi), bins=bins, density=True, histtype="step", label=f"{n} (n={len(d)})")
            ax.set_title(key)
            ax.legend(fontsize=7)
            fig.tight_layout()
            path = out / f"{key}.png"
            fig.savefig(path, dpi=80)
            plt.close(fig)
            written.append(path)
    return written
