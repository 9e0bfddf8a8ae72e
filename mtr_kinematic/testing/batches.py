"""Random but well-formed MTR batches for tests and benchmarks (no data needed).

:func:`make_random_batch` builds a collated ``batch_dict`` with exactly the keys, dtypes, shapes and frames
that upstream MTR's ``WaymoDataset`` + ``collate_batch`` produce (the table "Sample layout" of
``docs/dataset.md``, which the dataset's own tests check too). It simulates a small world per scene (agents driving smooth random paths, map polylines
sampled along random curves), then derives every field from that world the way the dataset does:

- agent-centric frame per centre object: translate by the centre's (x, y, z) at the current step,
  rotate xy (positions, velocities, map directions) by ``-heading_c``; so the centre object sits at the
  origin facing +x at step ``num_past - 1``;
- 29 agent attributes (for ``num_past = 11``) in the dataset's order, zeroed at invalid steps;
- 9 map attributes, zeroed at invalid points;
- scenes with fewer agents / polylines than the batch maximum are zero-padded along dim 1 with all-False
  masks, string and id keys are concatenated per scene (not per row), everything else concatenated by row.

Everything is deterministic in ``seed`` and lives on the CPU; nothing here imports TensorFlow.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from mtr_kinematic.data.collate import collate_batch

__all__ = [
    "WOMD_PREDICTED_TYPES",
    "MAP_TYPE_IDS",
    "make_random_batch",
    "num_agent_attributes",
]

#: Object types that have intention points (and that upstream's OBJECT_TYPE lists).
WOMD_PREDICTED_TYPES: tuple[str, ...] = ("TYPE_VEHICLE", "TYPE_PEDESTRIAN", "TYPE_CYCLIST")
_ALL_OBJECT_TYPES = ("TYPE_UNSET", "TYPE_VEHICLE", "TYPE_PEDESTRIAN", "TYPE_CYCLIST", "TYPE_OTHER")

#: Global map type ids used in ``map_polylines[..., 6]`` (lanes 1-3, road lines 6-13, road edges 15-16,
#: stop sign 17, crosswalk 18, speed bump 19).
MAP_TYPE_IDS: tuple[int, ...] = (1, 2, 3, 6, 7, 8, 9, 10, 11, 12, 13, 15, 16, 17, 18, 19)
_STOP_SIGN, _CROSSWALK = 17, 18

# (speed range m/s, box length, width, height) per type
_TYPE_PROFILE = {
    "TYPE_VEHICLE": ((0.0, 15.0), (4.5, 1.9, 1.6)),
    "TYPE_PEDESTRIAN": ((0.0, 2.0), (0.6, 0.6, 1.7)),
    "TYPE_CYCLIST": ((0.0, 7.0), (1.8, 0.7, 1.6)),
    "TYPE_OTHER": ((0.0, 3.0), (1.0, 1.0, 1.0)),
    "TYPE_UNSET": ((0.0, 1.0), (1.0, 1.0, 1.0)),
}
_DT = 0.1


def num_agent_attributes(num_past: int = 11) -> int:
    """Number of agent attributes for ``num_past`` past steps (29 for 11)."""
    return 6 + 5 + num_past + 1 + 2 + 2 + 2


def _rotate(xy: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotate ``(..., 2)`` points counter-clockwise by ``angle`` (broadcast against ``xy[..., 0]``)."""
    c, s = np.cos(angle), np.sin(angle)
    x, y = xy[..., 0], xy[..., 1]
    return np.stack([c * x - s * y, s * x + c * y], axis=-1)


def _simulate_tracks(rng: np.random.Generator, types: Sequence[str], num_steps: int, origin: np.ndarray) -> np.ndarray:
    """World tracks ``(A, num_steps, 10)`` float32: [x, y, z, length, width, height, heading, vx, vy, valid].

    Unicycle motion with random speed, acceleration and yaw rate; the velocity vector deviates from the
    box heading by a small random angle (WOMD velocities are not aligned with the box). ``valid`` is 1.
    """
    num_agents = len(types)
    tracks = np.zeros((num_agents, num_steps, 10), dtype=np.float64)
    for a, obj_type in enumerate(types):
        (v_lo, v_hi), dims = _TYPE_PROFILE[obj_type]
        pos = origin + rng.uniform(-45.0, 45.0, size=2)
        z = rng.uniform(-1.0, 1.0)
        heading = rng.uniform(-np.pi, np.pi)
        speed = rng.uniform(v_lo, v_hi)
        accel = rng.normal(0.0, 0.4)
        yaw_rate = rng.normal(0.0, 0.08)
        slip = rng.normal(0.0, 0.05)
        box = np.asarray(dims) * rng.uniform(0.85, 1.15, size=3)
        for t in range(num_steps):
            direction = heading + slip
            vel = speed * np.array([np.cos(direction), np.sin(direction)])
            tracks[a, t, 0:2] = pos
            tracks[a, t, 2] = z + 0.01 * rng.normal()
            tracks[a, t, 3:6] = box
            tracks[a, t, 6] = np.arctan2(np.sin(heading), np.cos(heading))
            tracks[a, t, 7:9] = vel
            tracks[a, t, 9] = 1.0
            pos = pos + vel * _DT
            speed = float(np.clip(speed + accel * _DT + 0.05 * rng.normal(), 0.0, v_hi + 2.0))
            heading = heading + (yaw_rate + 0.02 * rng.normal()) * _DT
    return tracks.astype(np.float32)


def _simulate_map(
    rng: np.random.Generator, num_polylines: int, num_points: int, origin: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World map segments: ``(P, num_points, 7)`` float32 [x, y, z, dir_x, dir_y, dir_z, type] and mask.

    Most segments are full; some are the shorter tail chunk of a longer polyline, stop signs are single
    points. Directions are unit vectors from the previous point (0 for a segment's first point).
    """
    polylines = np.zeros((num_polylines, num_points, 7), dtype=np.float64)
    mask = np.zeros((num_polylines, num_points), dtype=bool)
    for p in range(num_polylines):
        type_id = int(rng.choice(MAP_TYPE_IDS))
        if type_id == _STOP_SIGN:
            n_valid = 1
        elif rng.random() < 0.25:
            n_valid = int(rng.integers(2, max(3, num_points)))
        else:
            n_valid = num_points
        n_valid = min(n_valid, num_points)
        start = origin + rng.uniform(-60.0, 60.0, size=2)
        heading = rng.uniform(-np.pi, np.pi)
        curvature = rng.normal(0.0, 0.02)
        spacing = rng.uniform(0.5, 0.95)
        z = rng.uniform(-1.0, 1.0)
        pts = np.zeros((n_valid, 3))
        xy = start.copy()
        for k in range(n_valid):
            pts[k, 0:2] = xy
            pts[k, 2] = z + 0.02 * k * rng.normal()
            xy = xy + spacing * np.array([np.cos(heading), np.sin(heading)])
            heading += curvature * spacing
        diff = np.zeros_like(pts)
        diff[1:] = pts[1:] - pts[:-1]
        norm = np.clip(np.linalg.norm(diff, axis=-1, keepdims=True), 1e-6, None)
        polylines[p, :n_valid, 0:3] = pts
        polylines[p, :n_valid, 3:6] = diff / norm
        polylines[p, :n_valid, 6] = type_id
        mask[p, :n_valid] = True
    return polylines.astype(np.float32), mask


def _invalidate_steps(rng: np.random.Generator, tracks: np.ndarray, center_idx: Sequence[int], num_past: int) -> None:
    """Mark random steps invalid in place (zeroing the whole state, like a missing WOMD state).

    Non-centre agents lose random steps and some leave or enter the scene, but each keeps at least one
    valid past step (the dataset drops agents without one). Centre agents stay valid at the current step;
    the first centre's future ends early and has a gap, so ``center_gt_final_valid_idx < F - 1``.
    """
    num_agents, num_steps, _ = tracks.shape
    current = num_past - 1
    centers = set(int(c) for c in center_idx)
    for a in range(num_agents):
        valid = np.ones(num_steps, dtype=bool)
        if a in centers:
            if a == int(center_idx[0]) and num_steps - num_past >= 8:
                future = num_steps - num_past
                valid[num_past + future // 3 : num_past + future // 3 + 2] = False
                valid[num_steps - max(2, future // 5) :] = False
            valid[rng.random(num_steps) < 0.03] = False
            valid[current] = True
        else:
            valid[rng.random(num_steps) < 0.08] = False
            mode = rng.integers(0, 4)
            if mode == 1:  # leaves the scene during the past
                valid[int(rng.integers(1, num_past)) :] = False
            elif mode == 2:  # enters the scene during the past
                valid[: int(rng.integers(1, num_past))] = False
            if not valid[:num_past].any():
                valid[int(rng.integers(0, num_past))] = True
        tracks[a, ~valid] = 0.0


def _last_true(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the last True along the last axis of ``mask`` ``(..., T)`` and whether there is one.

    Returns ``(index (...) int64, any (...) bool)``; the index is 0 where the row has no True.
    """
    num = mask.shape[-1]
    from_end = np.argmax(mask[..., ::-1], axis=-1)
    has = mask.any(axis=-1)
    return np.where(has, num - 1 - from_end, 0).astype(np.int64), has


def _agent_frame_scene(
    tracks: np.ndarray,
    types: np.ndarray,
    center_idx: np.ndarray,
    sdc_idx: int,
    num_past: int,
    timestamps: np.ndarray,
) -> dict[str, np.ndarray]:
    """Agent-centric agent fields of one scene (shapes as the dataset's ``create_scene_level_data``)."""
    tr = tracks.astype(np.float64)
    centers = tr[center_idx, num_past - 1]  # (C, 10)
    num_centers = len(center_idx)
    num_agents, num_steps, _ = tr.shape
    rel = np.repeat(tr[None], num_centers, axis=0)  # (C, A, T, 10)
    rel[..., 0:3] -= centers[:, None, None, 0:3]
    angle = -centers[:, 6][:, None, None]
    rel[..., 0:2] = _rotate(rel[..., 0:2], angle)
    rel[..., 6] -= centers[:, 6][:, None, None]
    rel[..., 7:9] = _rotate(rel[..., 7:9], angle)
    valid = rel[..., 9] > 0  # (C, A, T)

    past, past_valid = rel[:, :, :num_past], valid[:, :, :num_past]
    num_attr = num_agent_attributes(num_past)
    attrs = np.zeros((num_centers, num_agents, num_past, num_attr), dtype=np.float64)
    attrs[..., 0:6] = past[..., 0:6]
    attrs[:, types == "TYPE_VEHICLE", :, 6] = 1.0
    # channel 7 (pedestrian) stays 0: upstream compares with a misspelt type name (docs/dataset.md, quirks)
    attrs[:, types == "TYPE_CYCLIST", :, 8] = 1.0
    attrs[np.arange(num_centers), center_idx, :, 9] = 1.0
    attrs[:, sdc_idx, :, 10] = 1.0
    attrs[:, :, np.arange(num_past), 11 + np.arange(num_past)] = 1.0
    attrs[..., 11 + num_past] = timestamps[None, None, :]
    attrs[..., 12 + num_past] = np.sin(past[..., 6])
    attrs[..., 13 + num_past] = np.cos(past[..., 6])
    vel = past[..., 7:9]
    attrs[..., 14 + num_past : 16 + num_past] = vel
    acc = np.zeros_like(vel)
    acc[:, :, 1:] = (vel[:, :, 1:] - vel[:, :, :-1]) / _DT
    acc[:, :, 0] = acc[:, :, 1] if num_past > 1 else 0.0
    attrs[..., 16 + num_past : 18 + num_past] = acc
    attrs[~past_valid] = 0.0

    last_t, has_past = _last_true(past_valid)  # (C, A)
    last_pos = np.take_along_axis(attrs[..., 0:3], last_t[..., None, None], axis=2)[:, :, 0]
    last_pos[~has_past] = 0.0

    future = rel[:, :, num_past:]
    future_valid = valid[:, :, num_past:]
    future_state = future[..., [0, 1, 7, 8]].copy()
    future_state[~future_valid] = 0.0
    rows = np.arange(num_centers)
    gt = future_state[rows, center_idx]
    gt_mask = future_valid[rows, center_idx].astype(np.float32)
    final_idx = _last_true(gt_mask > 0)[0].astype(np.float32)  # 0 where no step is valid

    attrs32 = attrs.astype(np.float32)
    return {
        "obj_trajs": attrs32,
        "obj_trajs_mask": past_valid,
        "obj_trajs_pos": attrs32[..., 0:3].copy(),
        "obj_trajs_last_pos": last_pos.astype(np.float32),
        "obj_trajs_future_state": future_state.astype(np.float32),
        "obj_trajs_future_mask": future_valid.astype(np.float32),
        "center_gt_trajs": gt.astype(np.float32),
        "center_gt_trajs_mask": gt_mask,
        "center_gt_final_valid_idx": final_idx,
        "center_objects_world": tracks[center_idx, num_past - 1].copy(),
        "center_gt_trajs_src": tracks[center_idx].copy(),
    }


def _agent_frame_map(polylines: np.ndarray, mask: np.ndarray, centers_world: np.ndarray) -> dict[str, np.ndarray]:
    """Agent-centric map fields of one scene: ``(C, P, num_points, 9)`` polylines, mask and centres."""
    c = centers_world.astype(np.float64)
    num_centers = c.shape[0]
    pl = np.repeat(polylines.astype(np.float64)[None], num_centers, axis=0)  # (C, P, N, 7)
    pl[..., 0:3] -= c[:, None, None, 0:3]
    angle = -c[:, 6][:, None, None]
    pl[..., 0:2] = _rotate(pl[..., 0:2], angle)
    pl[..., 3:5] = _rotate(pl[..., 3:5], angle)
    prev = np.empty_like(pl[..., 0:2])
    prev[:, :, 1:] = pl[:, :, :-1, 0:2]
    prev[:, :, 0] = pl[:, :, 0, 0:2]
    out = np.concatenate([pl, prev], axis=-1)
    m = np.repeat(mask[None], num_centers, axis=0)
    out[~m] = 0.0
    out32 = out.astype(np.float32)
    count = np.clip(m.sum(axis=-1, keepdims=True), 1, None).astype(np.float32)
    center = (out32[..., 0:3] * m[..., None]).sum(axis=-2) / count
    return {"map_polylines": out32, "map_polylines_mask": m, "map_polylines_center": center.astype(np.float32)}


def make_random_batch(
    num_scenes: int = 2,
    centers_per_scene: int | Sequence[int] = (2, 3),
    num_objects: int = 12,
    num_polylines: int = 40,
    num_points: int = 20,
    num_past: int = 11,
    num_future: int = 80,
    seed: int = 0,
    object_types: Sequence[str] | None = None,
    pad_scenes: bool = True,
) -> dict[str, Any]:
    """A random, well-formed, collated MTR ``batch_dict`` (CPU tensors, deterministic in ``seed``).

    Args:
        num_scenes: scenes in the batch (``batch_dict['batch_size']``).
        centers_per_scene: centre objects per scene; an int, or a sequence used cyclically over scenes.
        num_objects: agents in the largest scene (``N_obj``). With ``pad_scenes`` later scenes have fewer
            agents and are zero-padded, as the dataset's collate does.
        num_polylines: map segments in the largest scene (``N_poly``), padded likewise.
        num_points: points per map segment (``P``, 20 in MTR).
        num_past: past steps including the current one (11 in WOMD; the current step is ``num_past - 1``).
        num_future: future steps (``F``, 80 in WOMD).
        seed: seed of the NumPy generator; equal seeds give identical batches.
        object_types: types to draw agents from (default the three predicted WOMD types); centre objects
            cycle through them so each appears when there are enough centres. Allowed values:
            ``TYPE_VEHICLE, TYPE_PEDESTRIAN, TYPE_CYCLIST, TYPE_OTHER, TYPE_UNSET``.
        pad_scenes: give later scenes fewer agents/polylines (padded rows with all-False masks).

    Returns:
        ``{'batch_size': S, 'input_dict': dict, 'batch_sample_count': list[int]}``. With N the total number
        of centre objects, ``input_dict`` holds (agent frame of each row's centre object unless noted):

        - ``obj_trajs`` (N, N_obj, num_past, 29) float32, attributes as ``AGENT_ATTRIBUTES`` (docs/dataset.md); zero where invalid;
        - ``obj_trajs_mask`` (N, N_obj, num_past) bool; ``obj_trajs_pos`` (N, N_obj, num_past, 3) float32;
        - ``obj_trajs_last_pos`` (N, N_obj, 3) float32; ``track_index_to_predict`` (N,) int64 tensor;
        - ``obj_trajs_future_state`` (N, N_obj, F, 4) float32 [x, y, vx, vy]; ``obj_trajs_future_mask``
          (N, N_obj, F) float32;
        - ``center_gt_trajs`` (N, F, 4) float32, ``center_gt_trajs_mask`` (N, F) float32,
          ``center_gt_final_valid_idx`` (N,) float32;
        - ``center_objects_world`` (N, 10) float32 and ``center_gt_trajs_src`` (N, num_past + F, 10) float32,
          **world frame** [x, y, z, length, width, height, heading, vx, vy, valid];
        - ``map_polylines`` (N, N_poly, P, 9) float32 [x, y, z, dir_x, dir_y, dir_z, type, prev_x, prev_y],
          ``map_polylines_mask`` (N, N_poly, P) bool, ``map_polylines_center`` (N, N_poly, 3) float32;
        - numpy arrays: ``scenario_id`` (N,) str, ``center_objects_type`` (N,) str, ``center_objects_id``
          (N,) int64, and per scene concatenated ``obj_types`` (sum of agents,) str, ``obj_ids`` int64.

    Raises:
        ValueError: on an unknown object type or sizes that cannot form a valid batch.
    """
    if num_scenes < 1:
        raise ValueError(f"make_random_batch: num_scenes must be >= 1, got {num_scenes}")
    counts = [centers_per_scene] if isinstance(centers_per_scene, (int, np.integer)) else list(centers_per_scene)
    if not counts or any(int(c) < 1 for c in counts):
        raise ValueError(f"make_random_batch: centers_per_scene must be positive, got {centers_per_scene!r}")
    counts = [int(counts[s % len(counts)]) for s in range(num_scenes)]
    if max(counts) > num_objects:
        raise ValueError(
            f"make_random_batch: num_objects={num_objects} is smaller than the {max(counts)} centre objects "
            "of a scene; raise num_objects or lower centers_per_scene"
        )
    if num_polylines < 1 or num_points < 2 or num_past < 2 or num_future < 1:
        raise ValueError(
            "make_random_batch: need num_polylines >= 1, num_points >= 2, num_past >= 2, num_future >= 1; got "
            f"{num_polylines}, {num_points}, {num_past}, {num_future}"
        )
    types_pool = tuple(object_types) if object_types is not None else WOMD_PREDICTED_TYPES
    bad = [t for t in types_pool if t not in _ALL_OBJECT_TYPES]
    if not types_pool or bad:
        raise ValueError(f"make_random_batch: unknown object_types {bad!r}; allowed values: {list(_ALL_OBJECT_TYPES)}")

    rng = np.random.default_rng(seed)
    timestamps = (np.arange(num_past) * _DT).astype(np.float32)
    num_steps = num_past + num_future
    scenes: list[dict[str, np.ndarray]] = []
    next_id = int(rng.integers(1, 1000))
    for s in range(num_scenes):
        shrink_obj = max(1, num_objects // 6) * s if pad_scenes else 0
        shrink_map = max(1, num_polylines // 8) * s if pad_scenes else 0
        n_obj = max(counts[s] + 1, num_objects - shrink_obj) if num_objects > counts[s] else num_objects
        n_poly = max(1, num_polylines - shrink_map)
        origin = rng.uniform(-2000.0, 2000.0, size=2)

        center_idx = np.sort(rng.choice(n_obj, size=counts[s], replace=False))
        types = np.array([types_pool[int(rng.integers(len(types_pool)))] for _ in range(n_obj)])
        for k, j in enumerate(center_idx):
            types[j] = types_pool[(s + k) % len(types_pool)]
        tracks = _simulate_tracks(rng, list(types), num_steps, origin)
        _invalidate_steps(rng, tracks, center_idx, num_past)
        sdc_idx = int(rng.integers(n_obj))
        obj_ids = (next_id + np.arange(n_obj) * 7 + rng.integers(0, 5, size=n_obj)).astype(np.int64)
        next_id = int(obj_ids.max()) + 11

        scene = {"scenario_id": np.array([f"{int(rng.integers(0, 2**62)):016x}"] * counts[s])}
        scene.update(_agent_frame_scene(tracks, types, center_idx, sdc_idx, num_past, timestamps))
        polylines, pmask = _simulate_map(rng, n_poly, num_points, origin)
        scene.update(_agent_frame_map(polylines, pmask, scene["center_objects_world"]))
        scene["track_index_to_predict"] = center_idx.astype(np.int64)
        scene["obj_types"] = types
        scene["obj_ids"] = obj_ids
        scene["center_objects_id"] = obj_ids[center_idx]
        scene["center_objects_type"] = types[center_idx]
        scenes.append(scene)
    return collate_batch(scenes)  # the dataset's own collate (padding, numpy keys)
