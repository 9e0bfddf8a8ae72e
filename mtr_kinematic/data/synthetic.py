"""Synthetic WOMD ``Scenario`` protos, deterministic by seed.

Two presets (``generate_scenario(..., preset=...)``):

- ``"womd"`` (default): WOMD-like city scenes -- several connected intersections, parking, 60-250 tracks,
  observation noise -- built by :mod:`mtr_kinematic.data.synthetic_city` (its ``MotionRealism`` knobs are
  the ``realism`` argument); sized against real WOMD with ``tools/womd_stats.py``.
- ``"simple"``: the small scenes described below (one road or intersection, bicycle-model vehicles, no
  noise), for fast tests.

The ``simple`` generator builds a small road network, drives agents on it and writes real
``waymo_open_dataset.protos.scenario_pb2.Scenario`` messages that follow WOMD's field conventions:

- 91 steps at 10 Hz (``timestamps_seconds`` = 0.0, 0.1, ..., 9.0), ``current_time_index`` = 10.
- World frame, metres; ``heading`` in rad (world frame, wrapped to [-pi, pi)); ``velocity_x/y`` in m/s
  (world frame); box ``length/width/height`` per object type; ``center_z`` = ground + height / 2.
- Invalid states are all-zero with ``valid = False``.
- Map features sampled at <= 0.5 m spacing: lane centres (with entry/exit lanes, left/right neighbours
  and boundaries), road lines, road edges, crosswalk polygons, stop signs, speed bumps, and
  traffic-light ``dynamic_map_states`` (one per step, 91) at signalised intersections.

Layouts (one per scenario, chosen by the scenario's random stream):

- ``intersection``: 3 or 4 arms, 1-3 lanes per direction, connector lanes for straight, left and
  right turns, crosswalks, stop signs or traffic lights (or uncontrolled), corner road edges.
- ``road``: one straight or curved (straight - arc - straight) two-way road with 1-3 lanes per
  direction, optionally divided by a median, with an optional mid-block crosswalk and speed bump.

Agents:

- Vehicles follow lane routes (through turns at intersections, with lane changes on multi-lane
  roads) with a kinematic bicycle model (wheelbase ~ 0.6 * length) steered by pure pursuit; the
  longitudinal control is IDM with car following (geometric leader detection), stop lines for red
  lights and stop signs, curvature speed limits and changes of desired speed. Heading therefore
  equals the velocity direction, speeds, accelerations and yaw rates are bounded.
- Parked vehicles at the kerb; cyclists riding at the right side of the outer lane (same bicycle
  model); pedestrians walking on the sidewalks, crossing at crosswalks, or standing.
- The SDC is a moving vehicle valid at all 91 steps; up to 8 ``tracks_to_predict`` of mixed types
  (valid at step 10 and for at least half of the future); ``objects_of_interest`` (0 or 2 ids);
  occasional validity gaps (late appearance, early disappearance, short dropouts).

Determinism: every scenario draws from ``numpy.random.default_rng([seed, index])``, so
``generate_scenario(seed, index)`` is independent of the order and the process in which scenarios are
made, and :func:`write_synthetic_shards` gives byte-identical shards for any worker count.

This module imports no TensorFlow.
"""
from __future__ import annotations

import hashlib
import math
import multiprocessing as mp
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional, Sequence, Tuple, Union

import numpy as np
from waymo_open_dataset.protos import map_pb2, scenario_pb2

from mtr_kinematic.data.tfrecord import write_tfrecord

__all__ = [
    "NUM_STEPS",
    "CURRENT_TIME_INDEX",
    "DT",
    "SPLITS",
    "PRESETS",
    "generate_scenario",
    "write_synthetic_shards",
    "shard_file_names",
]

NUM_STEPS = 91
CURRENT_TIME_INDEX = 10
DT = 0.1
SPLITS = ("training", "validation", "testing")
PRESETS = ("womd", "simple")
POINT_SPACING = 0.5  # metres between map polyline points (upper bound)
MAX_TRACKS_TO_PREDICT = 8

# Proto enum values (WOMD).
VEHICLE = scenario_pb2.Track.TYPE_VEHICLE
PEDESTRIAN = scenario_pb2.Track.TYPE_PEDESTRIAN
CYCLIST = scenario_pb2.Track.TYPE_CYCLIST
_LANE_SURFACE = map_pb2.LaneCenter.TYPE_SURFACE_STREET
_LANE_FREEWAY = map_pb2.LaneCenter.TYPE_FREEWAY
_RL = map_pb2.RoadLine
_RE = map_pb2.RoadEdge
_SIG = map_pb2.TrafficSignalLaneState

# Bounds the vehicle controller enforces (also checked by the tests).
MAX_ACCEL = 3.0  # m/s^2
MAX_DECEL = 7.0  # m/s^2
MAX_STEER = 0.6  # rad
MAX_STEER_RATE = 1.0  # rad/s
LATERAL_ACCEL = 2.5  # m/s^2, comfortable lateral acceleration used for curve speeds


# ----------------------------------------------------------------------------------------------
# Geometry (all in the layout's local frame, metres)
# ----------------------------------------------------------------------------------------------


def _wrap(angle: np.ndarray) -> np.ndarray:
    """Wrap angles (rad) to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def _arclength(pts: np.ndarray) -> np.ndarray:
    """Cumulative arc length (P,) of a polyline (P, 2)."""
    if len(pts) < 2:
        return np.zeros(len(pts))
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])


def _resample(pts: np.ndarray, step: float = POINT_SPACING) -> np.ndarray:
    """Resample a polyline (P, 2) uniformly in arc length with spacing <= ``step``; keeps both ends."""
    s = _arclength(pts)
    total = s[-1]
    n = max(2, int(math.ceil(total / step - 1e-9)) + 1)
    t = np.linspace(0.0, total, n)
    return np.stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])], axis=1)


def _headings(pts: np.ndarray) -> np.ndarray:
    """Tangent heading (P,) of a polyline (P, 2), rad."""
    d = np.gradient(pts, axis=0) if len(pts) > 2 else np.repeat(np.diff(pts, axis=0), len(pts), axis=0)
    return np.arctan2(d[:, 1], d[:, 0])


def _offset(pts: np.ndarray, dist: Union[float, np.ndarray]) -> np.ndarray:
    """Offset a polyline (P, 2) by ``dist`` metres to its left (negative: right)."""
    h = _headings(pts)
    normal = np.stack([-np.sin(h), np.cos(h)], axis=1)
    return pts + normal * np.asarray(dist, dtype=float).reshape(-1, 1)


def _integrate_reference(start: np.ndarray, heading: float, segments: Sequence[Tuple[float, float]],
                         step: float = 0.25) -> np.ndarray:
    """Reference line from ``start`` with ``heading``; segments of (length m, curvature 1/m)."""
    pts = [np.asarray(start, dtype=float)]
    x, y, h = float(start[0]), float(start[1]), float(heading)
    for length, kappa in segments:
        n = max(1, int(math.ceil(length / step)))
        ds = length / n
        for _ in range(n):
            if abs(kappa) < 1e-9:
                x += ds * math.cos(h)
                y += ds * math.sin(h)
            else:
                h2 = h + kappa * ds
                x += (math.sin(h2) - math.sin(h)) / kappa
                y += (math.cos(h) - math.cos(h2)) / kappa
                h = h2
            pts.append(np.array([x, y]))
    return np.asarray(pts)


def _hermite(p0: np.ndarray, h0: float, p1: np.ndarray, h1: float, tangent_scale: float = 1.0) -> np.ndarray:
    """Cubic Hermite curve from (p0, heading h0) to (p1, heading h1), densely sampled (N, 2)."""
    dist = float(np.linalg.norm(p1 - p0))
    m0 = tangent_scale * dist * np.array([math.cos(h0), math.sin(h0)])
    m1 = tangent_scale * dist * np.array([math.cos(h1), math.sin(h1)])
    n = max(8, int(dist / 0.1))
    t = np.linspace(0.0, 1.0, n)[:, None]
    h00 = 2 * t**3 - 3 * t**2 + 1
    h10 = t**3 - 2 * t**2 + t
    h01 = -2 * t**3 + 3 * t**2
    h11 = t**3 - t**2
    return h00 * p0 + h10 * m0 + h01 * p1 + h11 * m1


def _concat(parts: Sequence[np.ndarray]) -> np.ndarray:
    """Concatenate polylines, dropping points that duplicate the previous part's last point."""
    out = [parts[0]]
    for p in parts[1:]:
        if np.linalg.norm(p[0] - out[-1][-1]) < 1e-6:
            p = p[1:]
        out.append(p)
    return np.concatenate(out, axis=0)


def _smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


# ----------------------------------------------------------------------------------------------
# Map model
# ----------------------------------------------------------------------------------------------


@dataclass
class _Lane:
    id: int
    pts: np.ndarray  # (P, 2) resampled at <= 0.5 m
    speed_limit_mph: float
    lane_type: int = _LANE_SURFACE
    entry: List[int] = field(default_factory=list)
    exit: List[int] = field(default_factory=list)
    left_neighbors: List[Tuple[int, int, int, int, int]] = field(default_factory=list)  # id, s0, s1, n0, n1
    right_neighbors: List[Tuple[int, int, int, int, int]] = field(default_factory=list)
    left_boundaries: List[Tuple[int, int, int, int]] = field(default_factory=list)  # start, end, feature, type
    right_boundaries: List[Tuple[int, int, int, int]] = field(default_factory=list)


@dataclass
class _Road:
    """A two-way road along a reference line; forward lanes to the right of it (right-hand traffic)."""

    ref: np.ndarray  # (P, 2) at <= 0.5 m
    width: float
    n_fwd: int
    n_bwd: int
    median: float  # half-width of a median (0: painted centre line)
    fwd_ids: List[int] = field(default_factory=list)  # index 0 = innermost (leftmost in travel direction)
    bwd_ids: List[int] = field(default_factory=list)
    right_edge: Optional[np.ndarray] = None
    left_edge: Optional[np.ndarray] = None

    def lane_offset(self, forward: bool, k: int) -> float:
        """Signed offset (left positive) of lane k's centre from the reference line."""
        d = self.median + (k + 0.5) * self.width
        return -d if forward else d

    def lane_path(self, forward: bool, k: int) -> np.ndarray:
        """Centre line of lane k in its travel direction (P, 2), aligned with ``ref`` sampling."""
        p = _offset(self.ref, self.lane_offset(forward, k))
        return p if forward else p[::-1]

    def change_path(self, forward: bool, k0: int, k1: int, s_start: float, length: float) -> np.ndarray:
        """Path that starts in lane k0 and moves to lane k1 between s_start and s_start + length."""
        ref = self.ref if forward else self.ref[::-1]
        s = _arclength(ref)
        d0 = self.median + (k0 + 0.5) * self.width
        d1 = self.median + (k1 + 0.5) * self.width
        d = d0 + (d1 - d0) * _smoothstep((s - s_start) / max(length, 1e-3))
        return _offset(ref, -d)  # travel direction: lanes are to the right


class _MapBuilder:
    """Accumulates map features and converts them to protos."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self._next_id = int(rng.integers(1, 400))
        self.lanes: Dict[int, _Lane] = {}
        self.lines: List[Tuple[int, int, np.ndarray]] = []  # id, type, pts
        self.edges: List[Tuple[int, int, np.ndarray]] = []
        self.crosswalks: List[Tuple[int, np.ndarray]] = []
        self.speed_bumps: List[Tuple[int, np.ndarray]] = []
        self.driveways: List[Tuple[int, np.ndarray]] = []  # polygons (WOMD >= v1.2; preprocessing drops them)
        self.stop_signs: List[Tuple[int, List[int], np.ndarray]] = []
        self.sidewalks: List[np.ndarray] = []  # pedestrian paths (not map features in WOMD)
        self.crossings: List[np.ndarray] = []  # crosswalk centre lines, kerb to kerb

    def new_id(self) -> int:
        self._next_id += int(self.rng.integers(1, 4))
        return self._next_id

    def add_lane(self, pts: np.ndarray, speed_limit_mph: float, lane_type: int = _LANE_SURFACE) -> _Lane:
        lane = _Lane(self.new_id(), _resample(pts), speed_limit_mph, lane_type)
        self.lanes[lane.id] = lane
        return lane

    def add_line(self, pts: np.ndarray, kind: int) -> int:
        fid = self.new_id()
        self.lines.append((fid, kind, _resample(pts)))
        return fid

    def add_edge(self, pts: np.ndarray, kind: int) -> int:
        fid = self.new_id()
        self.edges.append((fid, kind, _resample(pts)))
        return fid

    def add_road(self, road: _Road, speed_limit_mph: float, lane_type: int = _LANE_SURFACE,
                 divider_type: int = _RL.TYPE_SOLID_DOUBLE_YELLOW) -> None:
        """Adds the road's lanes, lane lines, centre line / median and edges."""
        w, med = road.width, road.median
        fwd_lines: List[int] = []  # line left of fwd lane k (k=0: centre line / median edge)
        bwd_lines: List[int] = []
        if med > 0:
            fwd_lines.append(self.add_edge(_offset(road.ref, -med), _RE.TYPE_ROAD_EDGE_MEDIAN))
            bwd_lines.append(self.add_edge(_offset(road.ref, med)[::-1], _RE.TYPE_ROAD_EDGE_MEDIAN))
            centre_type = _RL.TYPE_UNKNOWN
        else:
            cid = self.add_line(road.ref, divider_type)
            fwd_lines.append(cid)
            bwd_lines.append(cid)
            centre_type = divider_type
        for k in range(1, road.n_fwd):
            fwd_lines.append(self.add_line(_offset(road.ref, -(med + k * w)), _RL.TYPE_BROKEN_SINGLE_WHITE))
        for k in range(1, road.n_bwd):
            bwd_lines.append(self.add_line(_offset(road.ref, med + k * w)[::-1], _RL.TYPE_BROKEN_SINGLE_WHITE))
        shoulder = 0.3
        road.right_edge = _offset(road.ref, -(med + road.n_fwd * w + shoulder))
        road.left_edge = _offset(road.ref, med + road.n_bwd * w + shoulder)
        r_edge = self.add_edge(road.right_edge, _RE.TYPE_ROAD_EDGE_BOUNDARY)
        l_edge = self.add_edge(road.left_edge[::-1], _RE.TYPE_ROAD_EDGE_BOUNDARY)
        self.sidewalks.append(_offset(road.ref, -(med + road.n_fwd * w + 2.2)))
        self.sidewalks.append(_offset(road.ref, med + road.n_bwd * w + 2.2))

        for forward, n, lines, edge in ((True, road.n_fwd, fwd_lines, r_edge), (False, road.n_bwd, bwd_lines, l_edge)):
            ids = []
            for k in range(n):
                lane = self.add_lane(road.lane_path(forward, k), speed_limit_mph, lane_type)
                last = len(lane.pts) - 1
                ltype = centre_type if k == 0 else _RL.TYPE_BROKEN_SINGLE_WHITE
                lane.left_boundaries.append((0, last, lines[k], ltype))
                if k + 1 < n:
                    lane.right_boundaries.append((0, last, lines[k + 1], _RL.TYPE_BROKEN_SINGLE_WHITE))
                else:
                    lane.right_boundaries.append((0, last, edge, _RL.TYPE_UNKNOWN))
                ids.append(lane.id)
            for k in range(n):
                me = self.lanes[ids[k]]
                if k > 0:
                    nb = self.lanes[ids[k - 1]]
                    me.left_neighbors.append((nb.id, 0, len(me.pts) - 1, 0, len(nb.pts) - 1))
                if k + 1 < n:
                    nb = self.lanes[ids[k + 1]]
                    me.right_neighbors.append((nb.id, 0, len(me.pts) - 1, 0, len(nb.pts) - 1))
            if forward:
                road.fwd_ids = ids
            else:
                road.bwd_ids = ids

    def add_crosswalk(self, road: _Road, s0: float, depth: float) -> None:
        """Crosswalk polygon across ``road`` between arc lengths s0 and s0 + depth (kerb to kerb + 0.5 m)."""
        s = _arclength(road.ref)
        i0, i1 = np.searchsorted(s, [s0, s0 + depth])
        i1 = min(i1, len(s) - 1)
        half_r = road.median + road.n_fwd * road.width + 0.8
        half_l = road.median + road.n_bwd * road.width + 0.8
        a = _offset(road.ref, -half_r)
        b = _offset(road.ref, half_l)
        poly = np.stack([a[i0], a[i1], b[i1], b[i0]])
        self.crosswalks.append((self.new_id(), poly))
        mid = (i0 + i1) // 2
        self.crossings.append(np.stack([_offset(road.ref, -(half_r + 1.4))[mid], _offset(road.ref, half_l + 1.4)[mid]]))

    def add_speed_bump(self, road: _Road, s0: float, depth: float) -> None:
        s = _arclength(road.ref)
        i0, i1 = np.searchsorted(s, [s0, s0 + depth])
        i1 = min(i1, len(s) - 1)
        a = _offset(road.ref, -(road.median + road.n_fwd * road.width))
        b = _offset(road.ref, road.median + road.n_bwd * road.width)
        self.speed_bumps.append((self.new_id(), np.stack([a[i0], a[i1], b[i1], b[i0]])))


# ----------------------------------------------------------------------------------------------
# Layouts
# ----------------------------------------------------------------------------------------------


@dataclass
class _Route:
    """A drivable path (P, 2) with an optional controlled stop line."""

    pts: np.ndarray
    lane_seq: List[int]
    stop_s: float = -1.0  # arc length of the stop line along pts (-1: none)
    control: str = "none"  # "none" | "signal" | "stop"
    signal_lane: int = -1  # lane id whose signal state applies
    turn: str = "straight"
    road: Optional[_Road] = None  # set for single-road routes (lane changes possible)
    forward: bool = True
    lane_k: int = 0


@dataclass
class _Layout:
    kind: str
    map: _MapBuilder
    routes: List[_Route]
    roads: List[_Road]
    control: str = "none"
    signal_lanes: List[Tuple[int, int, np.ndarray]] = field(default_factory=list)  # lane id, phase group, stop pt
    signal_timing: Tuple[float, float, float] = (0.0, 0.0, 0.0)  # green A, green B, offset (s)


def _mph(rng: np.random.Generator, options=(25.0, 30.0, 35.0, 40.0, 45.0)) -> float:
    return float(rng.choice(options))


def _build_intersection(rng: np.random.Generator) -> _Layout:
    mb = _MapBuilder(rng)
    n_arms = 4 if rng.random() < 0.7 else 3
    base = np.deg2rad([0.0, 90.0, 180.0, 270.0])
    if n_arms == 3:
        base = np.delete(base, int(rng.integers(4)))
    angles = base + np.deg2rad(rng.uniform(-8, 8, size=len(base)))
    width = float(rng.uniform(3.3, 3.9))
    # Lane counts: opposite arms share counts so that straight-through lanes line up.
    counts_a = (int(rng.integers(1, 4)), int(rng.integers(1, 3)))
    counts_b = (int(rng.integers(1, 3)), int(rng.integers(1, 3)))
    half_widths = []
    arm_counts = []
    for i in range(n_arms):
        axis = int(round(((angles[i] % np.pi) / (np.pi / 2)))) % 2
        n_out, n_in = counts_a if axis == 0 else counts_b
        if math.cos(angles[i]) < -0.5 or math.sin(angles[i]) < -0.5:
            n_out, n_in = n_in, n_out  # the opposite arm mirrors in/out
        arm_counts.append((n_out, n_in))
        half_widths.append(max(n_out, n_in) * width)
    r0 = max(half_widths) + float(rng.uniform(6.0, 9.0))  # mouth radius incl. crosswalk space
    control = str(rng.choice(["signal", "stop", "none"], p=[0.5, 0.3, 0.2]))
    limit = _mph(rng, (25.0, 30.0, 35.0, 40.0))

    roads: List[_Road] = []
    for i in range(n_arms):
        n_out, n_in = arm_counts[i]
        length = float(rng.uniform(55.0, 95.0))
        kappa = float(rng.choice([0.0, 0.0, rng.uniform(-1 / 120, 1 / 120)]))
        ref = _integrate_reference(r0 * np.array([math.cos(angles[i]), math.sin(angles[i])]), angles[i],
                                   [(12.0, 0.0), (length - 12.0, kappa)])
        road = _Road(_resample(ref), width, n_out, n_in, 0.0)
        mb.add_road(road, limit)
        roads.append(road)
        if rng.random() < 0.75:
            mb.add_crosswalk(road, 0.8, float(rng.uniform(3.0, 4.5)))
    # Corner kerbs between consecutive arms (CCW order).
    order = np.argsort(angles % (2 * np.pi))
    for a_i, b_i in zip(order, np.roll(order, -1)):
        ra, rb = roads[a_i], roads[b_i]
        if ((angles[b_i] - angles[a_i]) % (2 * np.pi)) > np.deg2rad(150):
            continue  # 3-arm: the far side gets a straight kerb below
        p0, p1 = ra.left_edge[0], rb.right_edge[0]
        curve = _hermite(p0, angles[a_i] + np.pi, p1, angles[b_i], tangent_scale=0.6)
        mb.add_edge(curve, _RE.TYPE_ROAD_EDGE_BOUNDARY)
    if n_arms == 3:
        for a_i, b_i in zip(order, np.roll(order, -1)):
            if ((angles[b_i] - angles[a_i]) % (2 * np.pi)) > np.deg2rad(150):
                mb.add_edge(np.stack([roads[a_i].left_edge[0], roads[b_i].right_edge[0]]), _RE.TYPE_ROAD_EDGE_BOUNDARY)

    # Connector lanes and routes.
    routes: List[_Route] = []
    signal_lanes: List[Tuple[int, int, np.ndarray]] = []
    for a in range(n_arms):
        ra = roads[a]
        in_heading = angles[a] + np.pi
        stop_lane_ids = []
        for b in range(n_arms):
            if a == b:
                continue
            rb = roads[b]
            turn_angle = float(_wrap(angles[b] - in_heading))
            if abs(turn_angle) < np.deg2rad(35):
                turn = "straight"
                pairs = [(i, i) for i in range(min(ra.n_bwd, rb.n_fwd))]
            elif turn_angle > 0:
                turn = "left"
                pairs = [(0, 0)]
            else:
                turn = "right"
                pairs = [(ra.n_bwd - 1, rb.n_fwd - 1)]
            for i, j in pairs:
                lin = mb.lanes[ra.bwd_ids[i]]
                lout = mb.lanes[rb.fwd_ids[j]]
                curve = _hermite(lin.pts[-1], in_heading, lout.pts[0], angles[b], tangent_scale=0.55)
                conn = mb.add_lane(curve, limit)
                conn.entry.append(lin.id)
                conn.exit.append(lout.id)
                lin.exit.append(conn.id)
                lout.entry.append(conn.id)
                group = int(round((angles[a] % np.pi) / (np.pi / 2))) % 2
                signal_lanes.append((conn.id, group, lin.pts[-1]))
                in_path = ra.lane_path(False, i)
                out_path = rb.lane_path(True, j)
                pts = _concat([in_path, conn.pts, out_path])
                stop_s = float(_arclength(in_path)[-1])
                routes.append(_Route(pts, [lin.id, conn.id, lout.id], stop_s, control, conn.id, turn))
                stop_lane_ids.append(lin.id)
        if control == "stop":
            kerb = ra.left_edge[0]
            mb.stop_signs.append((mb.new_id(), sorted(set(stop_lane_ids)), kerb + 0.0))
    # Routes that start on an outgoing arm (vehicles that already crossed) -- plain lane routes.
    for road in roads:
        for k in range(road.n_fwd):
            routes.append(_Route(road.lane_path(True, k), [road.fwd_ids[k]], road=road, forward=True, lane_k=k))
    layout = _Layout("intersection", mb, routes, roads, control)
    if control == "signal":
        layout.signal_lanes = signal_lanes
        layout.signal_timing = (float(rng.uniform(8, 20)), float(rng.uniform(8, 20)), float(rng.uniform(0, 40)))
    return layout


def _build_road(rng: np.random.Generator) -> _Layout:
    mb = _MapBuilder(rng)
    width = float(rng.uniform(3.3, 3.9))
    n_fwd, n_bwd = int(rng.integers(1, 4)), int(rng.integers(1, 4))
    median = float(rng.uniform(1.0, 3.0)) if rng.random() < 0.3 else 0.0
    total = float(rng.uniform(170.0, 260.0))
    if rng.random() < 0.35:
        segments = [(total, 0.0)]
    else:
        radius = float(rng.uniform(50.0, 250.0))
        sweep = float(rng.uniform(np.deg2rad(25), np.deg2rad(100)))
        arc = min(radius * sweep, 0.6 * total)
        first = float(rng.uniform(0.2, 0.8)) * (total - arc)
        segments = [(first, 0.0), (arc, float(rng.choice([-1.0, 1.0])) / radius), (total - arc - first, 0.0)]
    ref = _resample(_integrate_reference(np.array([-total / 2, 0.0]), 0.0, segments))
    road = _Road(ref, width, n_fwd, n_bwd, median)
    freeway = n_fwd + n_bwd >= 5 and median > 0
    limit = _mph(rng, (55.0, 65.0)) if freeway else _mph(rng)
    mb.add_road(road, limit, _LANE_FREEWAY if freeway else _LANE_SURFACE,
                _RL.TYPE_SOLID_DOUBLE_YELLOW if rng.random() < 0.7 else _RL.TYPE_BROKEN_SINGLE_YELLOW)
    if not freeway and rng.random() < 0.35:
        mb.add_crosswalk(road, float(rng.uniform(0.3, 0.7)) * total, float(rng.uniform(3.0, 4.5)))
    if not freeway and rng.random() < 0.2:
        mb.add_speed_bump(road, float(rng.uniform(0.2, 0.8)) * total, 1.5)
    routes = []
    for forward, n in ((True, n_fwd), (False, n_bwd)):
        ids = road.fwd_ids if forward else road.bwd_ids
        for k in range(n):
            routes.append(_Route(road.lane_path(forward, k), [ids[k]], road=road, forward=forward, lane_k=k))
    return _Layout("road", mb, routes, [road])


# ----------------------------------------------------------------------------------------------
# Traffic lights
# ----------------------------------------------------------------------------------------------


def _signal_states(layout: _Layout) -> np.ndarray:
    """Signal state per (step, signal lane) as TrafficSignalLaneState enum values, (91, L) int."""
    return _two_phase_states([layout.signal_timing] * len(layout.signal_lanes),
                             [group for _, group, _ in layout.signal_lanes])


def _two_phase_states(timing: Sequence[Tuple[float, float, float]], groups: Sequence[int]) -> np.ndarray:
    """Two-phase signal cycle: (91, L) TrafficSignalLaneState values.

    Lane j belongs to phase ``groups[j]`` (0 or 1) of a controller with ``timing[j]`` = (green of phase 0 s,
    green of phase 1 s, cycle offset s); each green is followed by 3 s amber and 1.5 s all-red.
    """
    amber, all_red = 3.0, 1.5
    out = np.full((NUM_STEPS, len(groups)), _SIG.LANE_STATE_STOP, dtype=np.int64)
    for j, group in enumerate(groups):
        green_a, green_b, offset = timing[j]
        cycle = green_a + amber + all_red + green_b + amber + all_red
        t = (np.arange(NUM_STEPS) * DT + offset) % cycle
        start = 0.0 if group == 0 else green_a + amber + all_red
        green = green_a if group == 0 else green_b
        u = t - start
        out[(u >= 0) & (u < green), j] = _SIG.LANE_STATE_GO
        out[(u >= green) & (u < green + amber), j] = _SIG.LANE_STATE_CAUTION
    return out


# ----------------------------------------------------------------------------------------------
# Agents
# ----------------------------------------------------------------------------------------------


@dataclass
class _Agent:
    kind: int
    dims: Tuple[float, float, float]
    traj: np.ndarray  # (91, 5): x, y, heading, vx, vy (local frame)
    moving: bool
    parked: bool = False
    route_info: str = ""


def _vehicle_dims(rng: np.random.Generator) -> Tuple[float, float, float]:
    if rng.random() < 0.08:  # truck / bus
        return float(rng.uniform(7.5, 13.0)), float(rng.uniform(2.4, 2.9)), float(rng.uniform(2.9, 3.8))
    return (float(np.clip(rng.normal(4.8, 0.35), 3.9, 6.0)), float(np.clip(rng.normal(2.05, 0.1), 1.8, 2.35)),
            float(np.clip(rng.normal(1.7, 0.15), 1.4, 2.3)))


def _cyclist_dims(rng: np.random.Generator) -> Tuple[float, float, float]:
    return float(rng.uniform(1.55, 1.9)), float(rng.uniform(0.65, 0.95)), float(rng.uniform(1.6, 1.85))


def _pedestrian_dims(rng: np.random.Generator) -> Tuple[float, float, float]:
    return float(rng.uniform(0.5, 1.1)), float(rng.uniform(0.45, 1.0)), float(rng.uniform(1.45, 1.95))


def _extend(pts: np.ndarray, extra: float = 200.0) -> np.ndarray:
    """Extend a path straight beyond its end (agents may drive off the mapped area)."""
    d = pts[-1] - pts[-2]
    d = d / max(np.linalg.norm(d), 1e-9)
    n = int(extra / POINT_SPACING)
    tail = pts[-1] + d * (np.arange(1, n + 1)[:, None] * POINT_SPACING)
    return np.concatenate([pts, tail], axis=0)


@dataclass
class _Plan:
    path: np.ndarray  # (P, 2) at ~0.5 m
    s0: float
    v_init: float
    v_des: np.ndarray  # (91,) desired speed per step
    wheelbase: float
    length: float
    stop_s: float
    control: str
    signal_col: int
    kind: int
    dims: Tuple[float, float, float]
    info: str


def _simulate_bicycles(plans: List[_Plan], signals: Optional[np.ndarray], rng: np.random.Generator) -> np.ndarray:
    """Joint simulation of all vehicles/cyclists; returns (N, 91, 5) = x, y, heading, vx, vy."""
    n = len(plans)
    if n == 0:
        return np.zeros((0, NUM_STEPS, 5))
    p_max = max(len(p.path) for p in plans)
    paths = np.zeros((n, p_max, 2))
    plen = np.zeros(n, dtype=np.int64)
    for i, p in enumerate(plans):
        paths[i, : len(p.path)] = p.path
        paths[i, len(p.path):] = p.path[-1]
        plen[i] = len(p.path)
    seg = np.linalg.norm(np.diff(paths, axis=1), axis=2)
    s_path = np.concatenate([np.zeros((n, 1)), np.cumsum(seg, axis=1)], axis=1)  # (N, P)
    hdg = np.arctan2(np.gradient(paths[..., 1], axis=1), np.gradient(paths[..., 0], axis=1))
    dh = _wrap(np.diff(hdg, axis=1))
    kappa = np.concatenate([np.abs(dh) / np.maximum(seg, 1e-3), np.zeros((n, 1))], axis=1)
    # Speed allowed by the curves ahead: v_allow[p] = min over q >= p of sqrt(v_curve[q]^2 + 2 b (s_q - s_p)),
    # so that a vehicle at p can brake comfortably (b = 2 m/s^2) to the lateral-acceleration limit.
    v_curve = np.sqrt(LATERAL_ACCEL / np.maximum(kappa, 1e-4))
    c2 = v_curve**2 + 2.0 * 2.0 * s_path
    v_allow = np.sqrt(np.maximum(np.minimum.accumulate(c2[:, ::-1], axis=1)[:, ::-1] - 4.0 * s_path, 0.0))
    look = np.arange(1, 121, 3)  # path points (~60 m, every 1.5 m) searched for leaders
    spacing = np.maximum(s_path[:, 1], 1e-3)  # paths are uniformly resampled
    px_all, py_all = paths[..., 0], paths[..., 1]

    wheel = np.array([p.wheelbase for p in plans])
    length = np.array([p.length for p in plans])
    is_cyc = np.array([p.kind == CYCLIST for p in plans])
    a_max = np.where(is_cyc, 1.2, 2.0) * np.array([rng.uniform(0.8, 1.2) for _ in plans])
    b_comf = np.where(is_cyc, 1.5, 2.5)
    headway = np.array([rng.uniform(1.0, 1.8) for _ in plans])
    jam = 2.0
    stop_s = np.array([p.stop_s for p in plans])
    control = [p.control for p in plans]
    sig_col = np.array([p.signal_col for p in plans])
    v_des = np.stack([p.v_des for p in plans])  # (N, 91)

    s = np.array([p.s0 for p in plans])
    idx = np.array([int(np.searchsorted(s_path[i], s[i])) for i in range(n)])
    x = np.array([np.interp(s[i], s_path[i], paths[i, :, 0]) for i in range(n)])
    y = np.array([np.interp(s[i], s_path[i], paths[i, :, 1]) for i in range(n)])
    psi = np.array([hdg[i, min(idx[i], plen[i] - 1)] for i in range(n)])
    v = np.array([p.v_init for p in plans])
    delta = np.zeros(n)
    waited = np.zeros(n)
    cleared = stop_s < 0
    rows = np.arange(n)

    out = np.zeros((n, NUM_STEPS, 5))
    for t in range(NUM_STEPS):
        # Progress along the path: nearest point in a forward window.
        w_idx = np.clip(idx[:, None] + np.arange(-4, 40)[None, :], 0, p_max - 1)
        d2 = (paths[rows[:, None], w_idx, 0] - x[:, None]) ** 2 + (paths[rows[:, None], w_idx, 1] - y[:, None]) ** 2
        idx = w_idx[rows, np.argmin(d2, axis=1)]
        s = s_path[rows, idx]
        # Longitudinal: IDM with geometric leaders and virtual stop-line obstacles.
        v0 = np.minimum(v_des[:, t], v_allow[rows, idx])
        v0 = np.maximum(v0, 0.5)
        # Leaders: other agents within 1.8 m of this agent's path ahead, moving the same way.
        wi = np.clip(idx[:, None] + look[None, :], 0, p_max - 1)  # (N, W)
        ddx = px_all[rows[:, None], wi][:, None, :] - x[None, :, None]
        ddy = py_all[rows[:, None], wi][:, None, :] - y[None, :, None]
        d2 = ddx * ddx + ddy * ddy  # (N, N, W): distance of agent j to point w of agent i's path
        w_best = np.argmin(d2, axis=2)  # (N, N)
        d_best = np.sqrt(np.take_along_axis(d2, w_best[..., None], axis=2)[..., 0])
        path_h = hdg[rows[:, None], np.take_along_axis(wi, w_best, axis=1)]
        follow = (d_best < 1.8) & (np.cos(psi[None, :] - path_h) > 0.5)
        np.fill_diagonal(follow, False)
        s_other = s_path[rows[:, None], np.take_along_axis(wi, w_best, axis=1)]
        gap_mat = np.where(follow, s_other - s[:, None] - 0.5 * (length[:, None] + length[None, :]), np.inf)
        j = np.argmin(gap_mat, axis=1)
        gap = gap_mat[rows, j]
        v_lead = np.where(np.isfinite(gap), v[j], 0.0)
        # Stop lines.
        to_line = stop_s - s - 0.5 * length
        for i in range(n):
            if cleared[i] or to_line[i] < -1.0:
                cleared[i] = True
                continue
            if control[i] == "signal":
                state = signals[t, sig_col[i]]
                if state == _SIG.LANE_STATE_GO:
                    continue
                if to_line[i] < v[i] ** 2 / (2.0 * 3.5):
                    cleared[i] = True  # too close to stop comfortably: commit and go
                    continue
            elif control[i] == "stop":
                if v[i] < 0.4 and to_line[i] < 4.0:
                    waited[i] += DT
                if waited[i] > 1.5:
                    cleared[i] = True
                    continue
            else:
                continue
            if to_line[i] + 1.0 < gap[i]:
                gap[i] = max(to_line[i] + 1.0, 0.05)
                v_lead[i] = 0.0
        gap = np.maximum(gap, 0.05)
        if t == 0:  # start consistent with the scene: no faster than the gap and the curves allow
            v = np.minimum(v, np.minimum(v_allow[rows, idx], np.maximum(0.0, (gap - jam) / headway)))
        out[:, t] = np.stack([x, y, psi, v * np.cos(psi), v * np.sin(psi)], axis=1)
        dv = v - v_lead
        s_star = jam + np.maximum(0.0, v * headway + v * dv / (2.0 * np.sqrt(a_max * b_comf)))
        acc = a_max * (1.0 - (v / v0) ** 4 - np.where(np.isfinite(gap), (s_star / gap) ** 2, 0.0))
        acc = np.clip(acc, -MAX_DECEL, min(MAX_ACCEL, 3.0))
        # Lateral: pure pursuit on the path.
        ld = np.clip(0.9 * v + 3.0, 4.0, 20.0)
        look_idx = np.minimum(idx + np.ceil(ld / spacing).astype(np.int64), plen - 1)
        tx = paths[rows, look_idx, 0] - x
        ty = paths[rows, look_idx, 1] - y
        alpha = _wrap(np.arctan2(ty, tx) - psi)
        target = np.clip(np.arctan2(2.0 * wheel * np.sin(alpha), ld), -MAX_STEER, MAX_STEER)
        delta = delta + np.clip(target - delta, -MAX_STEER_RATE * DT, MAX_STEER_RATE * DT)
        # Kinematic bicycle update (reference point on the box centre, heading = velocity direction).
        v_new = np.maximum(v + acc * DT, 0.0)
        v_mid = 0.5 * (v + v_new)
        psi_new = psi + v_mid / wheel * np.tan(delta) * DT
        psi_mid = 0.5 * (psi + psi_new)
        x = x + v_mid * np.cos(psi_mid) * DT
        y = y + v_mid * np.sin(psi_mid) * DT
        psi, v = psi_new, v_new
    return out


def _desired_speed(rng: np.random.Generator, base: float) -> np.ndarray:
    """Desired speed per step with an occasional change (speed up / slow down) mid-scenario."""
    v = np.full(NUM_STEPS, base)
    if rng.random() < 0.45:
        t0 = int(rng.integers(5, 70))
        v[t0:] = base * float(rng.uniform(0.4, 1.35))
    return v


def _plan_vehicles(layout: _Layout, rng: np.random.Generator, n_moving: int, n_cyclists: int,
                   signal_col: Dict[int, int]) -> List[_Plan]:
    plans: List[_Plan] = []
    starts: List[np.ndarray] = []
    mb = layout.map

    def free(p: np.ndarray, radius: float) -> bool:
        return all(np.linalg.norm(p - q) > radius for q in starts)

    total = n_moving + n_cyclists
    attempts = 0
    while len(plans) < total and attempts < 12 * total:
        attempts += 1
        kind = CYCLIST if len(plans) >= n_moving else VEHICLE
        route = layout.routes[int(rng.integers(len(layout.routes)))]
        path = route.pts
        info = route.turn if route.road is None else "lane"
        if route.road is not None and kind == VEHICLE and rng.random() < 0.4:
            road = route.road
            n_lanes = road.n_fwd if route.forward else road.n_bwd
            if n_lanes > 1:
                k1 = route.lane_k + (1 if route.lane_k == 0 else -1 if route.lane_k == n_lanes - 1 else int(rng.choice([-1, 1])))
                total_len = _arclength(path)[-1]
                path = road.change_path(route.forward, route.lane_k, k1, float(rng.uniform(0.15, 0.55)) * total_len,
                                        float(rng.uniform(25.0, 50.0)))
                info = "lane_change"
        if kind == CYCLIST:
            if route.road is None and route.turn == "left":
                continue
            # Ride at the right side of the lane.
            road = route.road if route.road is not None else layout.roads[0]
            path = _offset(path, -(road.width / 2 - 0.9)) if route.turn != "right" else path
        dims = _vehicle_dims(rng) if kind == VEHICLE else _cyclist_dims(rng)
        path = _resample(_extend(path))
        s_arr = _arclength(path)
        limit_ms = mb.lanes[route.lane_seq[0]].speed_limit_mph * 0.44704
        base = (float(rng.uniform(0.7, 1.15)) * limit_ms) if kind == VEHICLE else float(rng.uniform(3.0, 7.0))
        if route.stop_s > 0:
            s0 = float(rng.uniform(max(0.0, route.stop_s - 70.0), route.stop_s + 10.0))
        else:
            s0 = float(rng.uniform(0.0, max(1.0, s_arr[-1] - 200.0 - 60.0)))
        p0 = np.array([np.interp(s0, s_arr, path[:, 0]), np.interp(s0, s_arr, path[:, 1])])
        if not free(p0, 0.6 * dims[0] + 7.0):
            continue
        starts.append(p0)
        v_init = base * float(rng.uniform(0.3, 1.05)) if rng.random() < 0.85 else 0.0
        plans.append(_Plan(path, s0, v_init, _desired_speed(rng, base), 0.6 * dims[0] if kind == VEHICLE else 1.05,
                           dims[0], route.stop_s, route.control, signal_col.get(route.signal_lane, -1), kind, dims,
                           info))
    return plans


def _parked_vehicles(layout: _Layout, rng: np.random.Generator, n: int) -> List[_Agent]:
    out = []
    for _ in range(n):
        road = layout.roads[int(rng.integers(len(layout.roads)))]
        dims = _vehicle_dims(rng)
        forward = bool(rng.random() < 0.5)
        off = road.median + (road.n_fwd if forward else road.n_bwd) * road.width + 0.3 - dims[1] / 2 - 0.2
        line = _offset(road.ref, -off if forward else off)
        if not forward:
            line = line[::-1]
        s = _arclength(line)
        s0 = float(rng.uniform(15.0, max(16.0, s[-1] - 5.0)))
        i = int(np.searchsorted(s, s0))
        i = min(max(i, 1), len(line) - 2)
        h = math.atan2(line[i + 1, 1] - line[i - 1, 1], line[i + 1, 0] - line[i - 1, 0])
        traj = np.zeros((NUM_STEPS, 5))
        traj[:, 0:2] = line[i] + rng.normal(0.0, 0.01, size=(NUM_STEPS, 2))
        traj[:, 2] = h + rng.normal(0.0, 0.002, size=NUM_STEPS)
        traj[:, 3:5] = rng.normal(0.0, 0.01, size=(NUM_STEPS, 2))
        out.append(_Agent(VEHICLE, dims, traj, moving=False, parked=True, route_info="parked"))
    return out


def _pedestrians(layout: _Layout, rng: np.random.Generator, n: int) -> List[_Agent]:
    mb = layout.map
    out = []
    for _ in range(n):
        r = rng.random()
        if mb.crossings and r < 0.35:
            line = mb.crossings[int(rng.integers(len(mb.crossings)))]
            if rng.random() < 0.5:
                line = line[::-1]
            path = _resample(_extend(line, 20.0))
            start_frac, info = float(rng.uniform(-0.3, 0.6)), "crossing"
        else:
            side = mb.sidewalks[int(rng.integers(len(mb.sidewalks)))]
            path = side if rng.random() < 0.5 else side[::-1]
            path = _resample(_extend(path, 20.0))
            start_frac, info = float(rng.uniform(0.0, 0.8)), "sidewalk"
        s = _arclength(path)
        standing = rng.random() < 0.25
        speed = 0.0 if standing else float(rng.uniform(0.8, 1.7))
        pos_s = max(0.0, start_frac * s[-1])
        wait = int(rng.integers(0, 40)) if info == "crossing" and rng.random() < 0.5 else 0
        traj = np.zeros((NUM_STEPS, 5))
        heading_noise = 0.0
        speed_noise = 0.0
        lateral = float(rng.normal(0.0, 0.4))
        for t in range(NUM_STEPS):
            i = min(int(np.searchsorted(s, pos_s)), len(path) - 2)
            tang = path[i + 1] - path[i]
            h = math.atan2(tang[1], tang[0])
            base = path[i] + (pos_s - s[i]) * tang / max(np.linalg.norm(tang), 1e-9)
            p = base + lateral * np.array([-math.sin(h), math.cos(h)])
            heading_noise = 0.9 * heading_noise + rng.normal(0.0, 0.04)
            speed_noise = 0.9 * speed_noise + rng.normal(0.0, 0.05)
            v = 0.0 if (standing or t < wait) else max(0.0, speed + speed_noise)
            hh = h + heading_noise
            traj[t] = [p[0], p[1], hh, v * math.cos(hh), v * math.sin(hh)]
            pos_s += v * DT
        if standing:
            traj[:, 0:2] += rng.normal(0.0, 0.03, size=(NUM_STEPS, 2))
            traj[:, 3:5] = rng.normal(0.0, 0.05, size=(NUM_STEPS, 2))
        out.append(_Agent(PEDESTRIAN, _pedestrian_dims(rng), traj, moving=not standing, route_info=info))
    return out


def _validity(rng: np.random.Generator, n: int, protected: np.ndarray) -> np.ndarray:
    """Validity mask (n, 91): late appearance, early disappearance and short dropouts for unprotected tracks."""
    valid = np.ones((n, NUM_STEPS), dtype=bool)
    for i in range(n):
        if protected[i]:
            continue
        r = rng.random()
        if r < 0.2:
            valid[i, : int(rng.integers(1, 60))] = False
        elif r < 0.35:
            valid[i, int(rng.integers(15, 90)):] = False
        elif r < 0.5:
            t0 = int(rng.integers(1, 85))
            valid[i, t0: t0 + int(rng.integers(1, 8))] = False
    return valid


# ----------------------------------------------------------------------------------------------
# Scenario assembly
# ----------------------------------------------------------------------------------------------


def scenario_id_for(seed: int, index: int) -> str:
    """The 16-hex-character scenario id of synthetic scenario (seed, index)."""
    return hashlib.blake2b(f"mtr_kinematic.synthetic:{int(seed)}:{int(index)}".encode(), digest_size=8).hexdigest()


def _check_split(split: str) -> None:
    if split not in SPLITS:
        raise ValueError(f"split={split!r} is not one of {SPLITS}")


def _check_preset(preset: str, realism: Any) -> Any:
    if preset not in PRESETS:
        raise ValueError(f"preset={preset!r} is not one of {PRESETS}")
    from mtr_kinematic.data.synthetic_city import REALISM_LEVELS, MotionRealism

    if realism is None:
        return REALISM_LEVELS["womd"]
    if isinstance(realism, str):
        if realism not in REALISM_LEVELS:
            raise ValueError(f"realism={realism!r} is not one of {tuple(REALISM_LEVELS)}")
        return REALISM_LEVELS[realism]
    if not isinstance(realism, MotionRealism):
        raise TypeError(f"realism must be None, a name in REALISM_LEVELS or a MotionRealism, got {type(realism)}")
    return realism


def generate_scenario(seed: int, index: int, split: str = "training", preset: str = "womd",
                      realism: Any = None) -> scenario_pb2.Scenario:
    """One synthetic WOMD scenario.

    Args:
        seed: dataset seed; with ``index`` it fixes the scenario completely.
        index: scenario index within the dataset (>= 0).
        split: ``"training"`` / ``"validation"`` (full 91-step tracks) or ``"testing"`` (the same
            91 states per track, but every state after ``current_time_index`` 10 is invalid and zeroed,
            as in WOMD's test set, whose future is withheld).
        preset: ``"womd"`` (default: city networks, WOMD-like density, parked traffic and observation
            noise, :mod:`mtr_kinematic.data.synthetic_city`) or ``"simple"`` (one road or intersection,
            bicycle-model vehicles, no noise; small and fast, for tests).
        realism: motion/observation knobs of the ``"womd"`` preset: None (the default level), a name of
            ``synthetic_city.REALISM_LEVELS`` (``"clean"``, ``"womd"``, ``"noisy"``) or a
            ``synthetic_city.MotionRealism``; ignored by ``"simple"``.

    Returns:
        A ``scenario_pb2.Scenario`` in a world frame (metres, rad), see the module docstring.
    """
    _check_split(split)
    realism = _check_preset(preset, realism)
    if index < 0 or seed < 0:
        raise ValueError(f"seed and index must be >= 0, got seed={seed}, index={index}")
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, int(seed) >> 32, int(index)])
    if preset == "womd":
        from mtr_kinematic.data.synthetic_city import generate_city_scenario

        return generate_city_scenario(seed, index, split, rng, realism)
    layout = _build_intersection(rng) if rng.random() < 0.6 else _build_road(rng)
    mb = layout.map

    signals = _signal_states(layout) if layout.control == "signal" else None
    signal_col = {lane_id: j for j, (lane_id, _, _) in enumerate(layout.signal_lanes)}

    n_moving = int(rng.integers(8, 24))
    n_cyc = int(rng.integers(0, 4))
    plans = _plan_vehicles(layout, rng, n_moving, n_cyc, signal_col)
    sim = _simulate_bicycles(plans, signals, rng)
    agents = [_Agent(p.kind, p.dims, sim[i], moving=True, route_info=p.info) for i, p in enumerate(plans)]
    agents += _parked_vehicles(layout, rng, int(rng.integers(0, 6)))
    agents += _pedestrians(layout, rng, int(rng.integers(0, 10)))

    # SDC: the first moving vehicle that keeps moving (plans come in random order).
    cand_sdc = [i for i, a in enumerate(agents) if a.kind == VEHICLE and a.moving and np.hypot(*a.traj[10, 3:5]) > 1.0]
    if not cand_sdc:
        cand_sdc = [i for i, a in enumerate(agents) if a.kind == VEHICLE] or [0]
    sdc_agent = cand_sdc[0]

    n = len(agents)
    order = rng.permutation(n)  # track order in the proto
    protected = np.zeros(n, dtype=bool)
    protected[sdc_agent] = True
    valid = _validity(rng, n, protected)

    # Tracks to predict: valid at step 10, >= half of the future valid, moving preferred, mixed types.
    fut_frac = valid[:, CURRENT_TIME_INDEX + 1:].mean(axis=1)
    eligible = [i for i in range(n) if valid[i, CURRENT_TIME_INDEX] and fut_frac[i] >= 0.5 and valid[i, :11].sum() >= 5]
    by_type: Dict[int, List[int]] = {VEHICLE: [], PEDESTRIAN: [], CYCLIST: []}
    for i in rng.permutation(eligible):
        by_type[agents[int(i)].kind].append(int(i))
    for k in by_type:
        by_type[k].sort(key=lambda i: not agents[i].moving)
    n_ttp = int(rng.integers(1, MAX_TRACKS_TO_PREDICT + 1))
    chosen: List[int] = []
    chosen += by_type[PEDESTRIAN][: int(rng.integers(0, 3))]
    chosen += by_type[CYCLIST][: int(rng.integers(0, 3))]
    chosen += by_type[VEHICLE][: max(0, n_ttp - len(chosen))]
    chosen = chosen[:MAX_TRACKS_TO_PREDICT]
    if not chosen:
        chosen = [sdc_agent]

    return _emit_scenario(seed, index, split, rng, mb, agents, valid, order, sdc_agent, chosen, signals,
                          layout.signal_lanes)


def _tag(field: Any, wire_type: int) -> int:
    return (field.number << 3) | wire_type


_OS = scenario_pb2.ObjectState.DESCRIPTOR.fields_by_name
_STATE_FIELDS = (("center_x", "<f8", 1), ("center_y", "<f8", 1), ("center_z", "<f8", 1), ("length", "<f4", 5),
                 ("width", "<f4", 5), ("height", "<f4", 5), ("heading", "<f4", 5), ("velocity_x", "<f4", 5),
                 ("velocity_y", "<f4", 5))
_STATE_DTYPE = np.dtype([("tag", "u1"), ("size", "u1")]
                        + [x for name, fmt, _ in _STATE_FIELDS for x in ((f"t_{name}", "u1"), (name, fmt))]
                        + [("t_valid", "u1"), ("valid", "u1")])
_STATES_TAG = _tag(scenario_pb2.Track.DESCRIPTOR.fields_by_name["states"], 2)
_INVALID_STATE = bytes([_STATES_TAG, 2, _tag(_OS["valid"], 0), 0])  # ObjectState(valid=False)
_MP = map_pb2.MapPoint.DESCRIPTOR.fields_by_name
_POINT_DTYPE = np.dtype([("tag", "u1"), ("size", "u1"), ("tx", "u1"), ("x", "<f8"), ("ty", "u1"), ("y", "<f8"),
                         ("tz", "u1"), ("z", "<f8")])


def _states_wire(w: np.ndarray, z: np.ndarray, dims: np.ndarray, h: np.ndarray, vx: np.ndarray, vy: np.ndarray,
                 observed: np.ndarray) -> bytes:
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
    return b"".join(raw[t * size: (t + 1) * size] if ok else _INVALID_STATE for t, ok in enumerate(observed.tolist()))


def _points_wire(msg: Any, field_name: str, w: np.ndarray, z: np.ndarray) -> bytes:
    """Wire bytes of the repeated ``MapPoint`` field ``field_name`` of ``msg`` for world points w (P, 2), z (P,)."""
    rec = np.zeros(len(w), dtype=_POINT_DTYPE)
    rec["tag"] = _tag(msg.DESCRIPTOR.fields_by_name[field_name], 2)
    rec["size"] = _POINT_DTYPE.itemsize - 2
    rec["tx"], rec["ty"], rec["tz"] = _tag(_MP["x"], 1), _tag(_MP["y"], 1), _tag(_MP["z"], 1)
    rec["x"], rec["y"], rec["z"] = w[:, 0], w[:, 1], z
    return rec.tobytes()


def _emit_scenario(seed: int, index: int, split: str, rng: np.random.Generator, mb: "_MapBuilder",
                   agents: Sequence["_Agent"], valid: np.ndarray, order: np.ndarray, sdc_agent: int,
                   chosen: Sequence[int], signals: Optional[np.ndarray],
                   signal_lanes: Sequence[Tuple[int, int, np.ndarray]]) -> scenario_pb2.Scenario:
    """Place a local-frame scene in a world frame and write it as a ``Scenario`` proto.

    Args:
        agents: the agents, trajectories (91, 5) = x, y, heading, vx, vy in the local frame.
        valid: (n_agents, 91) bool validity per agent and step.
        order: (n_agents,) permutation, ``order[slot]`` = agent stored as track ``slot``.
        sdc_agent: agent index of the SDC; ``chosen``: agent indices of the tracks to predict.
        signals: (91, L) signal states of ``signal_lanes`` (lane id, phase group, stop point), or None.
    """
    n = len(agents)
    # World placement: rotate + translate the local layout, ground plane with a gentle slope.
    yaw = float(rng.uniform(-np.pi, np.pi))
    c, s_ = math.cos(yaw), math.sin(yaw)
    origin = rng.uniform(-9000.0, 9000.0, size=2)
    z0 = float(rng.uniform(-200.0, 200.0))
    slope = rng.uniform(-0.015, 0.015, size=2)

    def to_world(p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, dtype=float)
        return np.stack([c * p[..., 0] - s_ * p[..., 1] + origin[0], s_ * p[..., 0] + c * p[..., 1] + origin[1]], axis=-1)

    def ground(pw: np.ndarray) -> np.ndarray:
        return z0 + (pw[..., 0] - origin[0]) * slope[0] + (pw[..., 1] - origin[1]) * slope[1]

    def points(pts: np.ndarray) -> List[map_pb2.MapPoint]:
        w = to_world(pts)
        z = ground(w)
        return [map_pb2.MapPoint(x=a, y=b, z=cz) for a, b, cz in zip(w[:, 0].tolist(), w[:, 1].tolist(), z.tolist())]

    def add_points(msg: Any, field_name: str, pts: np.ndarray) -> None:
        w = to_world(pts)
        msg.MergeFromString(_points_wire(msg, field_name, w, ground(w)))

    sc = scenario_pb2.Scenario()
    sc.scenario_id = scenario_id_for(seed, index)
    sc.timestamps_seconds.extend([round(t * DT, 6) for t in range(NUM_STEPS)])
    sc.current_time_index = CURRENT_TIME_INDEX

    # Tracks.
    id_base = int(rng.integers(0, 5000))
    track_ids = id_base + np.sort(rng.choice(4 * n + 10, size=n, replace=False))
    track_index_of_agent = np.empty(n, dtype=np.int64)
    last_step = CURRENT_TIME_INDEX if split == "testing" else NUM_STEPS - 1
    for slot, a_i in enumerate(order):
        a = agents[a_i]
        track_index_of_agent[a_i] = slot
        tr = sc.tracks.add()
        tr.id = int(track_ids[slot])
        tr.object_type = a.kind
        w = to_world(a.traj[:, 0:2])
        z = ground(w) + a.dims[2] / 2
        h = _wrap(a.traj[:, 2] + yaw)
        vx = c * a.traj[:, 3] - s_ * a.traj[:, 4]
        vy = s_ * a.traj[:, 3] + c * a.traj[:, 4]
        jitter = 1.0 + (rng.normal(0.0, 0.004, size=(NUM_STEPS, 3)) if a_i != sdc_agent else np.zeros((NUM_STEPS, 3)))
        dims = np.asarray(a.dims)[None, :] * jitter
        observed = valid[a_i] & (np.arange(NUM_STEPS) <= last_step)
        tr.MergeFromString(_states_wire(w, z, dims, h, vx, vy, observed))
    sc.sdc_track_index = int(track_index_of_agent[sdc_agent])
    for a_i in chosen:
        req = sc.tracks_to_predict.add()
        req.track_index = int(track_index_of_agent[a_i])
        turning = agents[a_i].route_info in ("left", "right", "lane_change", "crossing")
        req.difficulty = scenario_pb2.RequiredPrediction.LEVEL_2 if (turning and rng.random() < 0.6) else \
            scenario_pb2.RequiredPrediction.LEVEL_1
    if len(chosen) >= 2 and rng.random() < 0.5:
        pair = rng.choice(len(chosen), size=2, replace=False)
        sc.objects_of_interest.extend(sorted(int(track_ids[track_index_of_agent[chosen[k]]]) for k in pair))

    # Map features (in id order, as WOMD lists them).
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
            lane: _Lane = data  # type: ignore[assignment]
            msg = mf.lane
            msg.speed_limit_mph = lane.speed_limit_mph
            msg.type = lane.lane_type
            msg.interpolating = False
            add_points(msg, "polyline", lane.pts)
            msg.entry_lanes.extend(lane.entry)
            msg.exit_lanes.extend(lane.exit)
            for store, nbs in ((msg.left_neighbors, lane.left_neighbors), (msg.right_neighbors, lane.right_neighbors)):
                for nid, s0, s1, n0, n1 in nbs:
                    nb = store.add(feature_id=nid, self_start_index=s0, self_end_index=s1,
                                   neighbor_start_index=n0, neighbor_end_index=n1)
            for store, bnds in ((msg.left_boundaries, lane.left_boundaries), (msg.right_boundaries, lane.right_boundaries)):
                for s0, s1, bid, btype in bnds:
                    store.add(lane_start_index=s0, lane_end_index=s1, boundary_feature_id=bid, boundary_type=btype)
        elif kind == "road_line":
            mf.road_line.type = data[0]
            add_points(mf.road_line, "polyline", data[1])
        elif kind == "road_edge":
            mf.road_edge.type = data[0]
            add_points(mf.road_edge, "polyline", data[1])
        elif kind == "stop_sign":
            mf.stop_sign.lane.extend(data[0])
            (pt,) = points(np.asarray(data[1])[None, :])
            mf.stop_sign.position.CopyFrom(pt)
        elif kind == "crosswalk":
            add_points(mf.crosswalk, "polygon", data)
        elif kind == "driveway":
            add_points(mf.driveway, "polygon", data)
        else:
            add_points(mf.speed_bump, "polygon", data)

    # Traffic lights: one DynamicMapState per step (empty for unsignalised layouts, as in WOMD).
    stop_pts = [points(np.asarray(sp)[None, :])[0] for _, _, sp in signal_lanes]
    for t in range(NUM_STEPS):
        dms = sc.dynamic_map_states.add()
        if signals is None or t > last_step:
            continue
        for j, (lane_id, _, _) in enumerate(signal_lanes):
            ls = dms.lane_states.add(lane=lane_id, state=int(signals[t, j]))
            ls.stop_point.CopyFrom(stop_pts[j])
    return sc


# ----------------------------------------------------------------------------------------------
# Shards
# ----------------------------------------------------------------------------------------------


def shard_file_names(split: str, num_shards: int) -> List[str]:
    """WOMD-style shard names, e.g. ``training.tfrecord-00000-of-00004``."""
    _check_split(split)
    if num_shards < 1:
        raise ValueError(f"num_shards must be >= 1, got {num_shards}")
    return [f"{split}.tfrecord-{k:05d}-of-{num_shards:05d}" for k in range(num_shards)]


def _shard_ranges(num_scenarios: int, num_shards: int) -> List[Tuple[int, int]]:
    """Contiguous [start, stop) scenario index ranges per shard (sizes differ by at most one)."""
    base, extra = divmod(num_scenarios, num_shards)
    out, start = [], 0
    for k in range(num_shards):
        stop = start + base + (1 if k < extra else 0)
        out.append((start, stop))
        start = stop
    return out


def _serialize(args: Tuple[int, int, str, str, Any]) -> bytes:
    seed, index, split, preset, realism = args
    return generate_scenario(seed, index, split, preset, realism).SerializeToString(deterministic=True)


def write_synthetic_shards(out_dir: Union[str, "os.PathLike[str]"], num_scenarios: int, num_shards: int = 1,
                           seed: int = 0, workers: int = 1, split: str = "training",
                           progress: bool = False, preset: str = "womd", realism: Any = None) -> List[Path]:
    """Generate ``num_scenarios`` scenarios into ``num_shards`` TFRecord shards under ``out_dir``.

    Scenario ``i`` is ``generate_scenario(seed, i, split)``; shard ``k`` holds a contiguous block of
    indices. Files are named like WOMD's (``<split>.tfrecord-00000-of-00004``) and written atomically.
    Output bytes depend only on (num_scenarios, num_shards, seed, split), not on ``workers``.

    Args:
        out_dir: folder for the shards (created).
        num_scenarios: total number of scenarios (>= 0).
        num_shards: number of files (>= 1).
        seed: dataset seed.
        workers: processes used for generation (1: in this process).
        split: ``training``, ``validation`` or ``testing`` (testing: no future states).
        progress: show a tqdm progress bar.
        preset, realism: as in :func:`generate_scenario`.

    Returns:
        The shard paths in order.
    """
    _check_split(split)
    realism = _check_preset(preset, realism)
    if num_scenarios < 0:
        raise ValueError(f"num_scenarios must be >= 0, got {num_scenarios}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    names = shard_file_names(split, num_shards)
    ranges = _shard_ranges(num_scenarios, num_shards)
    tasks = [(int(seed), i, split, preset, realism) for i in range(num_scenarios)]

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=num_scenarios, desc=f"synthetic {split}", unit="scn")

    def records(stream: Iterator[bytes], count: int) -> Iterator[bytes]:
        for _ in range(count):
            rec = next(stream)
            if bar is not None:
                bar.update(1)
            yield rec

    paths = []
    pool = None
    try:
        if workers > 1 and num_scenarios > 1:
            ctx = mp.get_context("spawn" if os.name == "nt" else "fork")
            pool = ctx.Pool(workers)
            stream = pool.imap(_serialize, tasks, chunksize=max(1, min(16, num_scenarios // (4 * workers) or 1)))
        else:
            stream = map(_serialize, tasks)
        for name, (start, stop) in zip(names, ranges):
            path = out_dir / name
            write_tfrecord(path, records(stream, stop - start))
            paths.append(path)
    finally:
        if pool is not None:
            pool.close()
            pool.join()
        if bar is not None:
            bar.close()
    return paths
