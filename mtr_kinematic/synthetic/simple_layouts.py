"""Layouts of the ``"simple"`` preset: one intersection (3 or 4 arms) or one straight or curved road, with
the routes vehicles can drive (local frame, metres).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import List, Optional, Tuple

import numpy as np
from waymo_open_dataset.protos import map_pb2

from .constants import LANE_FREEWAY, LANE_SURFACE
from .geometry import arclength, concat, hermite, integrate_reference, resample, wrap_angle
from .map_builder import MapBuilder, Road

_RL = map_pb2.RoadLine
_RE = map_pb2.RoadEdge


@dataclass
class Route:
    """A drivable path (P, 2) with an optional controlled stop line."""

    pts: np.ndarray
    lane_seq: List[int]
    stop_s: float = -1.0  # arc length of the stop line along pts (-1: none)
    control: str = "none"  # "none" | "signal" | "stop"
    signal_lane: int = -1  # lane id whose signal state applies
    turn: str = "straight"
    road: Optional[Road] = None  # set for single-road routes (lane changes possible)
    forward: bool = True
    lane_k: int = 0


@dataclass
class Layout:
    """A ``"simple"`` scene's map: ``"intersection"`` or ``"road"``, its features, routes and roads, the control
    (``"none"`` / ``"signal"`` / ``"stop"``) and, when signalised, the signal lanes and their timing."""

    kind: str
    map: MapBuilder
    routes: List[Route]
    roads: List[Road]
    control: str = "none"
    signal_lanes: List[Tuple[int, int, np.ndarray]] = field(default_factory=list)  # lane id, phase group, stop pt
    signal_timing: Tuple[float, float, float] = (0.0, 0.0, 0.0)  # green A, green B, offset (s)


def _mph(rng: np.random.Generator, options=(25.0, 30.0, 35.0, 40.0, 45.0)) -> float:
    """A speed limit (mph) drawn from ``options``."""
    return float(rng.choice(options))


def build_intersection(rng: np.random.Generator) -> Layout:
    """A 3-arm (30 %) or 4-arm intersection: arms within 8 degrees of the axes, 55-95 m long (straight or gently
    curved), 1-3 lanes per direction (opposite arms share counts so that straight-through lanes line up), crosswalks at
    75 % of the mouths, corner kerbs, connector lanes for every straight, left and right turn, and traffic lights
    (50 %), stop signs (30 %) or no control."""
    mb = MapBuilder(rng)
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

    roads: List[Road] = []
    for i in range(n_arms):
        n_out, n_in = arm_counts[i]
        length = float(rng.uniform(55.0, 95.0))
        kappa = float(rng.choice([0.0, 0.0, rng.uniform(-1 / 120, 1 / 120)]))
        ref = integrate_reference(
            r0 * np.array([math.cos(angles[i]), math.sin(angles[i])]), angles[i], [(12.0, 0.0), (length - 12.0, kappa)]
        )
        road = Road(resample(ref), width, n_out, n_in, 0.0)
        mb.add_road(road, limit)
        roads.append(road)
        if rng.random() < 0.75:
            mb.add_crosswalk(road, 0.8, float(rng.uniform(3.0, 4.5)))
    _corner_kerbs(mb, roads, angles)
    routes, signal_lanes = _connect(mb, roads, angles, control, limit)
    # Routes that start on an outgoing arm (vehicles that already crossed) -- plain lane routes.
    for road in roads:
        for k in range(road.n_fwd):
            routes.append(Route(road.lane_path(True, k), [road.fwd_ids[k]], road=road, forward=True, lane_k=k))
    layout = Layout("intersection", mb, routes, roads, control)
    if control == "signal":
        layout.signal_lanes = signal_lanes
        layout.signal_timing = (float(rng.uniform(8, 20)), float(rng.uniform(8, 20)), float(rng.uniform(0, 40)))
    return layout


def _corner_kerbs(mb: MapBuilder, roads: List[Road], angles: np.ndarray) -> None:
    """Road edges between consecutive arms (CCW order): curves, and a straight kerb across a 3-arm node's far side."""
    n_arms = len(roads)
    order = np.argsort(angles % (2 * np.pi))
    for a_i, b_i in zip(order, np.roll(order, -1)):
        ra, rb = roads[a_i], roads[b_i]
        if ((angles[b_i] - angles[a_i]) % (2 * np.pi)) > np.deg2rad(150):
            continue  # 3-arm: the far side gets a straight kerb below
        p0, p1 = ra.left_edge[0], rb.right_edge[0]
        curve = hermite(p0, angles[a_i] + np.pi, p1, angles[b_i], tangent_scale=0.6)
        mb.add_edge(curve, _RE.TYPE_ROAD_EDGE_BOUNDARY)
    if n_arms == 3:
        for a_i, b_i in zip(order, np.roll(order, -1)):
            if ((angles[b_i] - angles[a_i]) % (2 * np.pi)) > np.deg2rad(150):
                mb.add_edge(np.stack([roads[a_i].left_edge[0], roads[b_i].right_edge[0]]), _RE.TYPE_ROAD_EDGE_BOUNDARY)


def _connect(
    mb: MapBuilder, roads: List[Road], angles: np.ndarray, control: str, limit: float
) -> Tuple[List[Route], List[Tuple[int, int, np.ndarray]]]:
    """Connector lanes from every arm's incoming lanes to the other arms (straight: lane to lane; left: the innermost;
    right: the outermost), a route through each and a stop sign per arm when ``control`` is ``"stop"``.

    Returns the routes and the signal lanes (connector id, phase group, stop point (2,)).
    """
    n_arms = len(roads)
    routes: List[Route] = []
    signal_lanes: List[Tuple[int, int, np.ndarray]] = []
    for a in range(n_arms):
        ra = roads[a]
        in_heading = angles[a] + np.pi
        stop_lane_ids = []
        for b in range(n_arms):
            if a == b:
                continue
            rb = roads[b]
            turn_angle = float(wrap_angle(angles[b] - in_heading))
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
                curve = hermite(lin.pts[-1], in_heading, lout.pts[0], angles[b], tangent_scale=0.55)
                conn = mb.add_lane(curve, limit)
                conn.entry.append(lin.id)
                conn.exit.append(lout.id)
                lin.exit.append(conn.id)
                lout.entry.append(conn.id)
                group = int(round((angles[a] % np.pi) / (np.pi / 2))) % 2
                signal_lanes.append((conn.id, group, lin.pts[-1]))
                in_path = ra.lane_path(False, i)
                out_path = rb.lane_path(True, j)
                pts = concat([in_path, conn.pts, out_path])
                stop_s = float(arclength(in_path)[-1])
                routes.append(Route(pts, [lin.id, conn.id, lout.id], stop_s, control, conn.id, turn))
                stop_lane_ids.append(lin.id)
        if control == "stop":
            kerb = ra.left_edge[0]
            mb.stop_signs.append((mb.new_id(), sorted(set(stop_lane_ids)), kerb + 0.0))
    return routes, signal_lanes


def build_road(rng: np.random.Generator) -> Layout:
    """One two-way road of 170-260 m, straight (35 %) or straight - arc - straight, 1-3 lanes per direction, a median
    at 30 % (a freeway with >= 5 lanes and a median), with an optional mid-block crosswalk and speed bump; one route
    per lane."""
    mb = MapBuilder(rng)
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
    ref = resample(integrate_reference(np.array([-total / 2, 0.0]), 0.0, segments))
    road = Road(ref, width, n_fwd, n_bwd, median)
    freeway = n_fwd + n_bwd >= 5 and median > 0
    limit = _mph(rng, (55.0, 65.0)) if freeway else _mph(rng)
    mb.add_road(
        road,
        limit,
        LANE_FREEWAY if freeway else LANE_SURFACE,
        _RL.TYPE_SOLID_DOUBLE_YELLOW if rng.random() < 0.7 else _RL.TYPE_BROKEN_SINGLE_YELLOW,
    )
    if not freeway and rng.random() < 0.35:
        mb.add_crosswalk(road, float(rng.uniform(0.3, 0.7)) * total, float(rng.uniform(3.0, 4.5)))
    if not freeway and rng.random() < 0.2:
        mb.add_speed_bump(road, float(rng.uniform(0.2, 0.8)) * total, 1.5)
    routes = []
    for forward, n in ((True, n_fwd), (False, n_bwd)):
        ids = road.fwd_ids if forward else road.bwd_ids
        for k in range(n):
            routes.append(Route(road.lane_path(forward, k), [ids[k]], road=road, forward=forward, lane_k=k))
    return Layout("road", mb, routes, [road])
