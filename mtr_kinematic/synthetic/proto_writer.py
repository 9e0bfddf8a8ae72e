"""The ``Scenario`` proto writer shared by both presets: :func:`write_scenario` places a local-frame
:class:`Scene` in a world frame (a random rotation, translation and gently sloped ground plane) and writes it as a
``waymo_open_dataset.protos.scenario_pb2.Scenario``.

Track states and map points are written as wire bytes built with numpy (:func:`_states_wire`,
:func:`_points_wire`), which give the same messages as the field setters, several times faster.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from typing import Any, List, Optional, Sequence, Tuple

import numpy as np
from waymo_open_dataset.protos import map_pb2, scenario_pb2

from .agents import Agent
from .constants import CURRENT_TIME_INDEX, DT, NUM_STEPS
from .geometry import wrap_angle
from .map_builder import Lane, MapBuilder


def scenario_id_for(seed: int, index: int) -> str:
    """The 16-hex-character scenario id of synthetic scenario (seed, index)."""
    return hashlib.blake2b(f"mtr_kinematic.synthetic:{int(seed)}:{int(index)}".encode(), digest_size=8).hexdigest()


def _tag(field: Any, wire_type: int) -> int:
    """The protobuf key of ``field`` (a field descriptor) with ``wire_type`` (0 varint, 1 64-bit, 2 length-delimited,
    5 32-bit)."""
    return (field.number << 3) | wire_type


_OS = scenario_pb2.ObjectState.DESCRIPTOR.fields_by_name
_STATE_FIELDS = (
    ("center_x", "<f8", 1),
    ("center_y", "<f8", 1),
    ("center_z", "<f8", 1),
    ("length", "<f4", 5),
    ("width", "<f4", 5),
    ("height", "<f4", 5),
    ("heading", "<f4", 5),
    ("velocity_x", "<f4", 5),
    ("velocity_y", "<f4", 5),
)
_STATE_DTYPE = np.dtype(
    [("tag", "u1"), ("size", "u1")]
    + [x for name, fmt, _ in _STATE_FIELDS for x in ((f"t_{name}", "u1"), (name, fmt))]
    + [("t_valid", "u1"), ("valid", "u1")]
)
_STATES_TAG = _tag(scenario_pb2.Track.DESCRIPTOR.fields_by_name["states"], 2)
_INVALID_STATE = bytes([_STATES_TAG, 2, _tag(_OS["valid"], 0), 0])  # ObjectState(valid=False)
_MP = map_pb2.MapPoint.DESCRIPTOR.fields_by_name
_POINT_DTYPE = np.dtype(
    [("tag", "u1"), ("size", "u1"), ("tx", "u1"), ("x", "<f8"), ("ty", "u1"), ("y", "<f8"), ("tz", "u1"), ("z", "<f8")]
)


def _states_wire(
    w: np.ndarray, z: np.ndarray, dims: np.ndarray, h: np.ndarray, vx: np.ndarray, vy: np.ndarray, observed: np.ndarray
) -> bytes:
    """Wire bytes of ``Track.states`` (91 ``ObjectState``), the same message the field setters would build.

    Args: w (T, 2) world xy, z (T,), dims (T, 3), h / vx / vy (T,), observed (T,) bool (False: an all-default
    state with ``valid = False``).
    """
    rec = np.zeros(len(observed), dtype=_STATE_DTYPE)
    rec["tag"] = _STATES_TAG
    rec["size"] = _STATE_DTYPE.itemsize - 2
    values = (w[:, 0], w[:, 1], z, dims[:, 0], dims[:, 1], dims[:, 2], h, vx, vy)
    for (name, _, wire), value in zip(_STATE_FIELDS, values):
        rec[f"t_{name}"] = _tag(_OS[name], wire)
        rec[name] = value
    rec["t_valid"] = _tag(_OS["valid"], 0)
    rec["valid"] = 1
    raw = rec.tobytes()
    size = _STATE_DTYPE.itemsize
    return b"".join(raw[t * size : (t + 1) * size] if ok else _INVALID_STATE for t, ok in enumerate(observed.tolist()))


def _points_wire(msg: Any, field_name: str, w: np.ndarray, z: np.ndarray) -> bytes:
    """Wire bytes of the repeated ``MapPoint`` field ``field_name`` of ``msg`` for world points w (P, 2), z (P,)."""
    rec = np.zeros(len(w), dtype=_POINT_DTYPE)
    rec["tag"] = _tag(msg.DESCRIPTOR.fields_by_name[field_name], 2)
    rec["size"] = _POINT_DTYPE.itemsize - 2
    rec["tx"], rec["ty"], rec["tz"] = _tag(_MP["x"], 1), _tag(_MP["y"], 1), _tag(_MP["z"], 1)
    rec["x"], rec["y"], rec["z"] = w[:, 0], w[:, 1], z
    return rec.tobytes()


@dataclass
class Scene:
    """A finished scene in its layout's local frame (metres, rad): what a preset hands to :func:`write_scenario`.

    Attributes:
        map: the map features.
        agents: the agents, ``traj`` (91, 5) = x, y, heading, vx, vy.
        valid: (n_agents, 91) bool validity per agent and step.
        order: (n_agents,) permutation, ``order[slot]`` = the agent stored as track ``slot``.
        sdc_agent: agent index of the SDC.
        tracks_to_predict: agent indices of the tracks to predict.
        signals: (91, L) ``TrafficSignalLaneState`` values of ``signal_lanes``, or None (no signals).
        signal_lanes: per signal column: (lane id, phase group, stop point (2,)).
    """

    map: MapBuilder
    agents: Sequence[Agent]
    valid: np.ndarray
    order: np.ndarray
    sdc_agent: int
    tracks_to_predict: Sequence[int]
    signals: Optional[np.ndarray]
    signal_lanes: Sequence[Tuple[int, int, np.ndarray]]


class _WorldFrame:
    """A random world placement of a local frame: rotation by ``yaw``, translation to ``origin`` and a ground plane
    ``z0 + slope . (p - origin)`` (draws yaw, origin, z0 and slope from ``rng``, in that order)."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.yaw = float(rng.uniform(-np.pi, np.pi))
        self.cos, self.sin = math.cos(self.yaw), math.sin(self.yaw)
        self.origin = rng.uniform(-9000.0, 9000.0, size=2)
        self.z0 = float(rng.uniform(-200.0, 200.0))
        self.slope = rng.uniform(-0.015, 0.015, size=2)

    def to_world(self, p: np.ndarray) -> np.ndarray:
        """World xy (..., 2) of local points p (..., 2)."""
        p = np.asarray(p, dtype=float)
        c, s_, origin = self.cos, self.sin, self.origin
        return np.stack(
            [c * p[..., 0] - s_ * p[..., 1] + origin[0], s_ * p[..., 0] + c * p[..., 1] + origin[1]], axis=-1
        )

    def rotate(self, vx: np.ndarray, vy: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """World components of local vectors (vx, vy)."""
        return self.cos * vx - self.sin * vy, self.sin * vx + self.cos * vy

    def ground(self, pw: np.ndarray) -> np.ndarray:
        """Ground height (...) at world points pw (..., 2)."""
        return self.z0 + (pw[..., 0] - self.origin[0]) * self.slope[0] + (pw[..., 1] - self.origin[1]) * self.slope[1]

    def points(self, pts: np.ndarray) -> List[map_pb2.MapPoint]:
        """``MapPoint`` messages of local points pts (P, 2), on the ground."""
        w = self.to_world(pts)
        z = self.ground(w)
        return [map_pb2.MapPoint(x=a, y=b, z=cz) for a, b, cz in zip(w[:, 0].tolist(), w[:, 1].tolist(), z.tolist())]

    def add_points(self, msg: Any, field_name: str, pts: np.ndarray) -> None:
        """Append local points pts (P, 2), on the ground, to the repeated ``MapPoint`` field ``field_name``."""
        w = self.to_world(pts)
        msg.MergeFromString(_points_wire(msg, field_name, w, self.ground(w)))


def write_scenario(scene: Scene, seed: int, index: int, split: str, rng: np.random.Generator) -> scenario_pb2.Scenario:
    """Place ``scene`` in a world frame drawn from ``rng`` and write it as scenario ``(seed, index)`` of ``split``.

    The ``testing`` split keeps every track's 91 states but none after ``CURRENT_TIME_INDEX`` is valid, and its
    ``dynamic_map_states`` after that step are empty (WOMD withholds the future). Draws from ``rng`` in a fixed
    order: the world frame, track ids, box-size jitter, difficulty levels, objects of interest.
    """
    frame = _WorldFrame(rng)
    sc = scenario_pb2.Scenario()
    sc.scenario_id = scenario_id_for(seed, index)
    sc.timestamps_seconds.extend([round(t * DT, 6) for t in range(NUM_STEPS)])
    sc.current_time_index = CURRENT_TIME_INDEX
    last_step = CURRENT_TIME_INDEX if split == "testing" else NUM_STEPS - 1
    track_ids, track_index_of_agent = _write_tracks(sc, scene, frame, rng, last_step)
    _write_labels(sc, scene, rng, track_ids, track_index_of_agent)
    _write_map_features(sc, scene.map, frame)
    _write_signal_states(sc, scene, frame, last_step)
    return sc


def _write_tracks(
    sc: scenario_pb2.Scenario, scene: Scene, frame: _WorldFrame, rng: np.random.Generator, last_step: int
) -> Tuple[np.ndarray, np.ndarray]:
    """Add one track per agent in ``scene.order``; returns the track ids (n,) by slot and the slot (n,) of each agent.

    Box sizes get a 0.4 % jitter per step (not the SDC's); states after ``last_step`` are invalid.
    """
    agents, n = scene.agents, len(scene.agents)
    id_base = int(rng.integers(0, 5000))
    track_ids = id_base + np.sort(rng.choice(4 * n + 10, size=n, replace=False))
    track_index_of_agent = np.empty(n, dtype=np.int64)
    for slot, a_i in enumerate(scene.order):
        a = agents[a_i]
        track_index_of_agent[a_i] = slot
        tr = sc.tracks.add()
        tr.id = int(track_ids[slot])
        tr.object_type = a.kind
        w = frame.to_world(a.traj[:, 0:2])
        z = frame.ground(w) + a.dims[2] / 2
        h = wrap_angle(a.traj[:, 2] + frame.yaw)
        vx, vy = frame.rotate(a.traj[:, 3], a.traj[:, 4])
        no_jitter = a_i == scene.sdc_agent
        jitter = 1.0 + (np.zeros((NUM_STEPS, 3)) if no_jitter else rng.normal(0.0, 0.004, size=(NUM_STEPS, 3)))
        dims = np.asarray(a.dims)[None, :] * jitter
        observed = scene.valid[a_i] & (np.arange(NUM_STEPS) <= last_step)
        tr.MergeFromString(_states_wire(w, z, dims, h, vx, vy, observed))
    return track_ids, track_index_of_agent


def _write_labels(
    sc: scenario_pb2.Scenario,
    scene: Scene,
    rng: np.random.Generator,
    track_ids: np.ndarray,
    track_index_of_agent: np.ndarray,
) -> None:
    """``sdc_track_index``, ``tracks_to_predict`` (turning tracks LEVEL_2 at 60 %) and ``objects_of_interest`` (a pair
    of the tracks to predict in half of the scenes that have two or more)."""
    sc.sdc_track_index = int(track_index_of_agent[scene.sdc_agent])
    chosen = scene.tracks_to_predict
    for a_i in chosen:
        req = sc.tracks_to_predict.add()
        req.track_index = int(track_index_of_agent[a_i])
        turning = scene.agents[a_i].route_info in ("left", "right", "lane_change", "crossing")
        req.difficulty = (
            scenario_pb2.RequiredPrediction.LEVEL_2
            if (turning and rng.random() < 0.6)
            else scenario_pb2.RequiredPrediction.LEVEL_1
        )
    if len(chosen) >= 2 and rng.random() < 0.5:
        pair = rng.choice(len(chosen), size=2, replace=False)
        sc.objects_of_interest.extend(sorted(int(track_ids[track_index_of_agent[chosen[k]]]) for k in pair))


def _write_map_features(sc: scenario_pb2.Scenario, mb: MapBuilder, frame: _WorldFrame) -> None:
    """Every map feature of ``mb``, in id order (as WOMD lists them)."""
    feats: List[Tuple[int, str, object]] = []
    feats += [(lid, "lane", lane) for lid, lane in mb.lanes.items()]
    feats += [(fid, "road_line", (kind, pts)) for fid, kind, pts in mb.lines]
    feats += [(fid, "road_edge", (kind, pts)) for fid, kind, pts in mb.edges]
    feats += [(fid, "stop_sign", (lanes, pos)) for fid, lanes, pos in mb.stop_signs]
    feats += [(fid, "crosswalk", poly) for fid, poly in mb.crosswalks]
    feats += [(fid, "speed_bump", poly) for fid, poly in mb.speed_bumps]
    feats += [(fid, "driveway", poly) for fid, poly in mb.driveways]
    feats.sort(key=lambda f: f[0])
    for fid, kind, data in feats:
        mf = sc.map_features.add()
        mf.id = fid
        if kind == "lane":
            _write_lane(mf.lane, data, frame)  # type: ignore[arg-type]
        elif kind == "road_line":
            mf.road_line.type = data[0]
            frame.add_points(mf.road_line, "polyline", data[1])
        elif kind == "road_edge":
            mf.road_edge.type = data[0]
            frame.add_points(mf.road_edge, "polyline", data[1])
        elif kind == "stop_sign":
            mf.stop_sign.lane.extend(data[0])
            (pt,) = frame.points(np.asarray(data[1])[None, :])
            mf.stop_sign.position.CopyFrom(pt)
        elif kind == "crosswalk":
            frame.add_points(mf.crosswalk, "polygon", data)
        elif kind == "driveway":
            frame.add_points(mf.driveway, "polygon", data)
        else:
            frame.add_points(mf.speed_bump, "polygon", data)


def _write_lane(msg: map_pb2.LaneCenter, lane: Lane, frame: _WorldFrame) -> None:
    """A ``LaneCenter``: speed limit, type, polyline, entry / exit lanes, neighbours and boundaries."""
    msg.speed_limit_mph = lane.speed_limit_mph
    msg.type = lane.lane_type
    msg.interpolating = False
    frame.add_points(msg, "polyline", lane.pts)
    msg.entry_lanes.extend(lane.entry)
    msg.exit_lanes.extend(lane.exit)
    for store, nbs in ((msg.left_neighbors, lane.left_neighbors), (msg.right_neighbors, lane.right_neighbors)):
        for nid, s0, s1, n0, n1 in nbs:
            store.add(
                feature_id=nid, self_start_index=s0, self_end_index=s1, neighbor_start_index=n0, neighbor_end_index=n1
            )
    for store, bnds in ((msg.left_boundaries, lane.left_boundaries), (msg.right_boundaries, lane.right_boundaries)):
        for s0, s1, bid, btype in bnds:
            store.add(lane_start_index=s0, lane_end_index=s1, boundary_feature_id=bid, boundary_type=btype)


def _write_signal_states(sc: scenario_pb2.Scenario, scene: Scene, frame: _WorldFrame, last_step: int) -> None:
    """One ``DynamicMapState`` per step: the signal lanes' states and stop points up to ``last_step``, empty after it
    and for layouts without signals (as in WOMD)."""
    stop_pts = [frame.points(np.asarray(sp)[None, :])[0] for _, _, sp in scene.signal_lanes]
    for t in range(NUM_STEPS):
        dms = sc.dynamic_map_states.add()
        if scene.signals is None or t > last_step:
            continue
        for j, (lane_id, _, _) in enumerate(scene.signal_lanes):
            ls = dms.lane_states.add(lane=lane_id, state=int(scene.signals[t, j]))
            ls.stop_point.CopyFrom(stop_pts[j])
