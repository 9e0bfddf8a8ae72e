"""Intention points: per-type 8 s goal points in the agent frame that anchor MTR's motion queries.

File format (upstream's ``cluster_64_center_dict.pkl``): a pickled ``dict`` with the keys
``'TYPE_VEHICLE'``, ``'TYPE_PEDESTRIAN'``, ``'TYPE_CYCLIST'``, each a ``float64`` array of shape
``(64, 2)``: ``(x, y)`` in metres in the agent-centric frame (origin at the agent's current position,
+x along its heading).

:func:`compute_intention_points` derives them from data by k-means (own numpy implementation, k-means++
initialisation, deterministic given ``seed``) over the ground-truth endpoints of the tracks to predict:
the agent-frame position at the last valid future step of each track, grouped by type.

Types with few endpoints:

* fewer than ``num_points`` distinct endpoints: every distinct endpoint becomes a centre and the
  remaining rows repeat them in order (duplicate queries are harmless; the decoder's NMS removes
  duplicate modes), with a warning;
* no endpoint at all: the type gets the k-means centres of the endpoints of all types pooled, with a
  warning (the decoder needs all three keys).
"""

from __future__ import annotations

import logging
import os
import pickle
import tempfile
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from mtr_kinematic.utils.safe_pickle import UnsafePickleError, load_file

INTENTION_TYPES: tuple[str, ...] = ("TYPE_VEHICLE", "TYPE_PEDESTRIAN", "TYPE_CYCLIST")
NUM_INTENTION_POINTS = 64

_log = logging.getLogger(__name__)


# --------------------------------------------------------------------------------------------------
# file format


class IntentionPointsError(ValueError):
    """A malformed intention-points table or file (the message names the file, or the config key and the file)."""


class MissingIntentionTypeError(IntentionPointsError, KeyError):
    """An object type the caller needs has no entry (a ``KeyError`` too, as for a missing dict key)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


class IntentionPointsTypeError(IntentionPointsError, TypeError):
    """The table is not a dict, or an entry is not numeric (a ``TypeError`` too)."""


def validate_intention_points(
    points: Any,
    source: str = "intention points",
    num_points: int | None = NUM_INTENTION_POINTS,
    object_types: Sequence[str] = INTENTION_TYPES,
) -> dict[str, np.ndarray]:
    """Check upstream's format and return ``{type: float64 (K, 2)}`` (copies) for every type in ``object_types``.

    Args:
        points: the unpickled object.
        source: what to name in error messages (e.g. the file path).
        num_points: required number of rows K (``None`` accepts any ``K >= 1``, the same K for all types).
        object_types: the keys that must be there (other keys are ignored); default the three WOMD types.

    Raises:
        IntentionPointsTypeError: not a dict, or a non-numeric entry.
        MissingIntentionTypeError: a type of ``object_types`` is missing.
        IntentionPointsError: an entry that is not ``(K, 2)``, has the wrong K or non-finite values, or
            types with different K.
    """
    if not isinstance(points, Mapping):
        raise IntentionPointsTypeError(
            f"{source}: expected a dict {{type: array (64, 2)}} with keys {list(object_types)}, "
            f"got {type(points).__name__}"
        )
    missing = [t for t in object_types if t not in points]
    if missing:
        raise MissingIntentionTypeError(
            f"{source}: missing key(s) {missing}; required keys: {list(object_types)}, found {sorted(map(str, points))}"
        )
    out: dict[str, np.ndarray] = {}
    sizes = set()
    for t in object_types:
        arr = np.asarray(points[t])
        if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] < 1:
            raise IntentionPointsError(
                f"{source}: {t} must be an array of shape ({num_points or 'K'}, 2), got {arr.shape}"
            )
        if num_points is not None and arr.shape[0] != num_points:
            raise IntentionPointsError(f"{source}: {t} has {arr.shape[0]} points, expected {num_points}")
        if not np.issubdtype(arr.dtype, np.number):
            raise IntentionPointsTypeError(f"{source}: {t} must be numeric, got dtype {arr.dtype}")
        arr = arr.astype(np.float64)
        if not np.all(np.isfinite(arr)):
            raise IntentionPointsError(f"{source}: {t} contains NaN or inf")
        sizes.add(arr.shape[0])
        out[t] = arr
    if len(sizes) != 1:
        raise IntentionPointsError(f"{source}: all types must have the same number of points, got {sorted(sizes)}")
    return out


def load_intention_points(
    path: str | os.PathLike,
    num_points: int | None = NUM_INTENTION_POINTS,
    object_types: Sequence[str] = INTENTION_TYPES,
    key: str | None = None,
) -> dict[str, np.ndarray]:
    """Load and validate an intention-points pickle (upstream's or ours); the project's one loader of them.

    The pickle is read with :func:`mtr_kinematic.utils.safe_pickle.load_file` (a pickle that would run code is
    refused) and checked by :func:`validate_intention_points`. The portable decoder's
    ``mtr_kinematic.backbone.motion_decoder.load_intention_points(path, object_types)`` is this with
    ``num_points=None`` and ``key="MOTION_DECODER.INTENTION_POINTS_FILE"``, stacked into a tensor.

    Args:
        path: the pickle.
        num_points: required number of points per type (``None``: any, the same for every type).
        object_types: the types that must be there; default the three WOMD types.
        key: the config key the path came from, named first in every error message.

    Returns:
        ``{type: float64 (num_points, 2)}`` for every type of ``object_types``, agent frame, metres. Other keys in
        the file are ignored.

    Raises:
        FileNotFoundError: no file at ``path``; ``UnsafePickleError``: a pickle that would run code;
        IntentionPointsError (a ``ValueError``, see :func:`validate_intention_points`): unreadable or malformed.
    """
    p = Path(path)
    where = f"{key}: " if key else ""
    if not p.is_file():
        raise FileNotFoundError(
            f"{where}intention points file {p} does not exist; give an absolute path or one relative to the repository "
            "root: upstream's data/waymo/cluster_64_center_dict.pkl, or a file made with "
            "`python tools/compute_intention_points.py DATA_ROOT --out FILE.pkl`"
        )
    try:
        obj = load_file(p)
    except UnsafePickleError:
        raise
    except Exception as exc:  # noqa: BLE001 - report which file is broken
        raise IntentionPointsError(f"{where}intention points file {p} is not a readable pickle: {exc}") from exc
    return validate_intention_points(obj, source=f"{where}{p}", num_points=num_points, object_types=object_types)


def save_intention_points(points: Mapping[str, np.ndarray], path: str | os.PathLike) -> Path:
    """Validate and write ``points`` atomically (temp file in the same folder, then rename)."""
    data = validate_intention_points(points, source="save_intention_points", num_points=None)
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=p.name + ".", suffix=".tmp", dir=p.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            pickle.dump(data, f)
        os.replace(tmp, p)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return p


# --------------------------------------------------------------------------------------------------
# k-means


def _sq_dist_to_nearest(x: np.ndarray, centres: np.ndarray, chunk: int = 32768) -> tuple[np.ndarray, np.ndarray]:
    """``(P, D)``, ``(K, D)`` -> nearest centre index ``(P,)`` int64 and squared distance ``(P,)``."""
    idx = np.empty(len(x), dtype=np.int64)
    d2 = np.empty(len(x), dtype=np.float64)
    c2 = (centres**2).sum(-1)
    ct = np.ascontiguousarray(-2.0 * centres.T)  # (D, K)
    for s in range(0, len(x), chunk):
        block = x[s : s + chunk]
        # |x - c|^2 - |x|^2 = |c|^2 - 2 x.c (the |x|^2 term does not change the argmin)
        d = np.broadcast_to(c2, (len(block), len(c2))).copy()
        for j in range(x.shape[1]):
            d += block[:, j : j + 1] * ct[j]
        i = d.argmin(1)
        idx[s : s + chunk] = i
        d2[s : s + chunk] = ((block - centres[i]) ** 2).sum(-1)
    return idx, d2


def kmeans_plus_plus_init(x: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k-means++ seeding: ``k`` rows of ``x`` (P >= k distinct points), each drawn with probability ∝ D²."""
    centres = np.empty((k, x.shape[1]), dtype=np.float64)
    centres[0] = x[rng.integers(len(x))]
    d2 = ((x - centres[0]) ** 2).sum(-1)
    for j in range(1, k):
        total = d2.sum()
        if total <= 0:  # all remaining points coincide with a centre
            centres[j:] = centres[0]
            break
        centres[j] = x[rng.choice(len(x), p=d2 / total)]
        d2 = np.minimum(d2, ((x - centres[j]) ** 2).sum(-1))
    return centres


def kmeans(
    x: np.ndarray, k: int, seed: int = 0, max_iter: int = 300, tol: float = 1e-6, n_init: int = 1
) -> tuple[np.ndarray, np.ndarray, float]:
    """Lloyd's k-means with k-means++ seeding; deterministic given ``seed``.

    Args:
        x: ``(P, D)`` points, ``P >= k`` distinct points.
        k: number of centres.
        seed: seeds ``np.random.default_rng``.
        max_iter: Lloyd iterations per run; stops earlier when no centre moves more than ``tol``.
        n_init: runs with different seedings (from the same generator); the lowest inertia wins.

    Returns:
        ``centres (k, D)`` float64 sorted by (x, y) for a canonical order, ``labels (P,)`` int64 into the
        sorted centres, and ``inertia`` (sum of squared distances to the nearest centre).
    """
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or len(x) < k or k < 1:
        raise ValueError(f"kmeans: need a (P, D) array with P >= k >= 1, got shape {x.shape} and k={k}")
    rng = np.random.default_rng(seed)
    best: tuple[np.ndarray, float] | None = None
    for _ in range(max(1, n_init)):
        centres = kmeans_plus_plus_init(x, k, rng)
        prev_labels = None
        for _ in range(max_iter):
            labels, d2 = _sq_dist_to_nearest(x, centres)
            if prev_labels is not None and np.array_equal(labels, prev_labels):
                break  # assignments are stable: the centres are the means already
            prev_labels = labels
            counts = np.bincount(labels, minlength=k)
            sums = np.stack([np.bincount(labels, weights=x[:, d], minlength=k) for d in range(x.shape[1])], -1)
            new = centres.copy()
            filled = counts > 0
            new[filled] = sums[filled] / counts[filled, None]
            for j in np.flatnonzero(~filled):  # re-seed an empty cluster at the worst-served point
                far = int(np.argmax(d2))
                new[j] = x[far]
                d2[far] = 0.0
            shift = np.abs(new - centres).max()
            centres = new
            if shift <= tol:
                break
        _, d2 = _sq_dist_to_nearest(x, centres)
        inertia = float(d2.sum())
        if best is None or inertia < best[1]:
            best = (centres, inertia)
    assert best is not None
    centres = best[0][np.lexsort(best[0].T[::-1])]
    labels, d2 = _sq_dist_to_nearest(x, centres)
    return centres, labels, float(d2.sum())


def cluster_endpoints(
    endpoints: np.ndarray, num_points: int = NUM_INTENTION_POINTS, seed: int = 0, name: str = ""
) -> np.ndarray:
    """``num_points`` intention points ``(num_points, 2)`` float64 from ``(P, 2)`` endpoints.

    With fewer distinct endpoints than ``num_points``, the distinct endpoints are used and repeated
    cyclically to fill the rows (see the module docstring).
    """
    pts = np.asarray(endpoints, dtype=np.float64).reshape(-1, 2)
    distinct = np.unique(pts, axis=0)
    if len(distinct) == 0:
        raise ValueError(f"cluster_endpoints: no endpoints {('for ' + name) if name else ''}")
    if len(distinct) < num_points:
        _log.warning(
            "intention points %s: only %d distinct endpoints for %d points; repeating them to fill the rows",
            name,
            len(distinct),
            num_points,
        )
        return distinct[np.arange(num_points) % len(distinct)].copy()
    centres, _, _ = kmeans(pts, num_points, seed=seed)
    return centres


# --------------------------------------------------------------------------------------------------
# endpoints from data


def scene_endpoints(scene: Mapping[str, Any]) -> list[tuple[str, np.ndarray]]:
    """Ground-truth endpoints of a scene's tracks to predict, in each track's own agent frame.

    Args:
        scene: a scene pickle's dict (``track_infos``, ``tracks_to_predict``, ``current_time_index``).

    Returns:
        ``[(object_type, xy (2,) float64), ...]``: the position at the last valid future step, relative to
        the current position and rotated by ``-heading``. Tracks without a valid current step or
        without a valid future step are skipped.
    """
    cur = int(scene["current_time_index"])
    trajs = np.asarray(scene["track_infos"]["trajs"], dtype=np.float64)
    types = scene["track_infos"]["object_type"]
    out = []
    for idx in scene["tracks_to_predict"]["track_index"]:
        track = trajs[int(idx)]
        if not track[cur, 9] > 0:
            continue
        fut_valid = np.flatnonzero(track[cur + 1 :, 9] > 0)
        if len(fut_valid) == 0:
            continue
        end = track[cur + 1 + fut_valid[-1], 0:2] - track[cur, 0:2]
        c, s = np.cos(track[cur, 6]), np.sin(track[cur, 6])
        out.append((str(types[int(idx)]), np.array([c * end[0] + s * end[1], -s * end[0] + c * end[1]])))
    return out


def endpoints_by_type(scenes: Iterable[Mapping[str, Any]]) -> dict[str, np.ndarray]:
    """Collect :func:`scene_endpoints` over scenes: ``{type: (P_type, 2) float64}`` (all three types)."""
    acc: dict[str, list[np.ndarray]] = {t: [] for t in INTENTION_TYPES}
    for scene in scenes:
        for t, xy in scene_endpoints(scene):
            if t in acc:
                acc[t].append(xy)
    return {t: (np.stack(v) if v else np.zeros((0, 2))) for t, v in acc.items()}


def iter_scenes_from_infos(data_path: str | os.PathLike, infos: Sequence[Mapping[str, Any]], progress: bool = True):
    """Yield the scene pickles ``data_path/sample_<scenario_id>.pkl`` listed in ``infos``."""
    from tqdm import tqdm

    data_path = Path(data_path)
    for info in tqdm(infos, desc="endpoints", unit="scene", disable=not progress):
        path = data_path / f"sample_{info['scenario_id']}.pkl"
        if not path.is_file():
            raise FileNotFoundError(f"scene pickle {path} listed in the info file does not exist")
        yield load_file(path)


def compute_intention_points(
    source: Any,
    num_points: int = NUM_INTENTION_POINTS,
    seed: int = 0,
    progress: bool = True,
    max_points: int | None = None,
) -> dict[str, np.ndarray]:
    """Intention points by k-means over ground-truth endpoints, per type.

    Args:
        source: one of
            * a mapping ``{type: (P, 2) endpoints}`` (agent frame, metres);
            * an object with ``infos`` and ``data_path`` (e.g. a ``WaymoDataset``), whose scenes are read;
            * an iterable of scene dicts (pickle contents).
        num_points: points per type (64 upstream).
        seed: k-means seed (same data and seed give identical points).
        progress: tqdm bar while reading scenes.
        max_points: cluster at most this many endpoints per type (a uniform random subset drawn with
            ``seed``; ``None``: all). k-means costs about ``P * 64`` distance evaluations per iteration.

    Returns:
        ``{'TYPE_VEHICLE' | 'TYPE_PEDESTRIAN' | 'TYPE_CYCLIST': float64 (num_points, 2)}``.
    """
    if isinstance(source, Mapping):
        endpoints = {
            t: np.asarray(source.get(t, np.zeros((0, 2))), dtype=np.float64).reshape(-1, 2) for t in INTENTION_TYPES
        }
    elif hasattr(source, "infos") and hasattr(source, "data_path"):
        endpoints = endpoints_by_type(iter_scenes_from_infos(source.data_path, source.infos, progress))
    else:
        endpoints = endpoints_by_type(source)
    if max_points is not None:
        sub_rng = np.random.default_rng(seed)
        endpoints = {
            t: (e[np.sort(sub_rng.choice(len(e), size=max_points, replace=False))] if len(e) > max_points else e)
            for t, e in endpoints.items()
        }
    present = [t for t in INTENTION_TYPES if len(endpoints[t])]
    if not present:
        raise ValueError(
            "compute_intention_points: no ground-truth endpoint found (no track to predict with a valid future)"
        )
    out: dict[str, np.ndarray] = {}
    pooled = None
    for i, t in enumerate(INTENTION_TYPES):
        if len(endpoints[t]):
            out[t] = cluster_endpoints(endpoints[t], num_points, seed=seed + i, name=t)
        else:
            if pooled is None:
                pooled = cluster_endpoints(
                    np.concatenate([endpoints[p] for p in present]), num_points, seed=seed, name="pooled"
                )
            _log.warning("intention points: no endpoint of type %s; using the centres of all types pooled", t)
            out[t] = pooled.copy()
    return out
