"""WOMD-like synthetic city scenes: a grid of connected intersections with parking, dense traffic and
observation noise (the ``"womd"`` preset of :mod:`mtr_kinematic.data.synthetic`).

Everything is built in a local frame (metres, rad) and handed to the shared proto writer
(:func:`mtr_kinematic.data.synthetic._emit_scenario`), which places it in a world frame.

Map (:func:`build_city`):

- 2-6 intersections on a jittered grid (blocks 70-135 m), every node with 3 or 4 arms (4-way and T),
  plus stub arms (45-85 m) that leave the mapped area; each street has 1-3 lanes per direction, optional median
  and kerb-side parking strips. Road lanes are cut into 1-6 pieces (entry/exit linked, neighbours with
  index ranges, boundaries typed as in WOMD); connector lanes carry the straight, left and right turns.
- Node control: traffic lights (two-phase cycle, the major street's green longer, often a green wave;
  ``dynamic_map_states`` at every step), stop signs (all-way, or two-way with priority for the wider
  street), or none; crosswalks at most mouths; corner kerbs.
- Parking lots behind the kerb (road-edge outline, driveway polygon, stall rows), occasional speed bumps.

Agents:

- moving vehicles and cyclists drive lane routes (random walks over the lane graph, lane changes on
  multi-lane streets) with an IDM speed controller (car following, red lights, stop signs, curve speeds,
  a desired speed that drifts like a driver's); position = route + lateral wander, so the motion is a
  smooth path-following model, not a bicycle model; vehicles that reach the end of the mapped network
  leave the scene (their states become invalid), vehicles may enter from the stubs later;
- parked vehicles in the lots and the kerb strips (most of a scene's static tracks);
- pedestrians on sidewalks, crosswalks and in lots, walking, stopping or standing, with a non-kinematic
  body heading (see :class:`MotionRealism`);
- observation noise per track (position jitter, heading noise, velocity noise) and validity gaps
  (dropouts, short fragments).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
from waymo_open_dataset.protos import scenario_pb2

from mtr_kinematic.data import synthetic as _s

__all__ = ["MotionRealism", "REALISM_LEVELS", "MIN_TRACKS", "MAX_TRACKS", "SCENE_RANGES", "generate_city_scenario",
           "build_city"]

MIN_TRACKS, MAX_TRACKS = 60, 250
"""Bounds of the number of tracks per scene (drawn log-normally around 110)."""

SCENE_RANGES: Dict[str, Tuple[float, float]] = {
    "tracks": (60, 250),
    "moving_vehicle": (10, 120),
    "static_share": (0.02, 0.85),
    "map_features": (60, 650),
    "map_lane": (30, 450),
    "map_points": (4000, 40000),
    "polylines_20": (200, 2500),
    "ttp": (1, 8),
    "valid_share": (0.4, 0.9),
    "speed_vehicle": (1.0, 17.0),
    "speed_pedestrian": (0.3, 2.2),
    "jitter_moving_vehicle": (0.008, 0.06),
    "jitter_moving_pedestrian": (0.005, 0.08),
    "lane_dist_moving_vehicle": (0.1, 0.6),
}
"""Documented per-scene ranges of the default preset (docs/synthetic.md), in the names of
:mod:`mtr_kinematic.data.stats`: a per-scene statistic must lie in its range, a pooled statistic (speeds in
m/s, jitter and lane distances in m) with its per-scene median. Every one of 1,000 scenes (seed 0) does."""

NUM_STEPS = _s.NUM_STEPS
DT = _s.DT
CUR = _s.CURRENT_TIME_INDEX
VEHICLE, PEDESTRIAN, CYCLIST = _s.VEHICLE, _s.PEDESTRIAN, _s.CYCLIST
_RL, _RE, _SIG = _s._RL, _s._RE, _s._SIG
_wrap, _arclength, _resample, _offset, _hermite = _s._wrap, _s._arclength, _s._resample, _s._offset, _s._hermite
_smoothstep = _s._smoothstep


@dataclass(frozen=True)
class MotionRealism:
    """Knobs of the motion and observation model (all >= 0; ``clean()`` switches every one off).

    Attributes:
        position_jitter_m: median std (m) of the white xy noise on observed positions of moving tracks;
            each track draws its own std log-uniformly in [1/4, 4] x this value (pedestrians the same).
        heading_noise_rad: median std (rad) of the white noise on observed headings (pedestrians 3 x).
        velocity_noise_mps: median std (m/s) of the white noise on observed velocity components
            (pedestrians 0.6 x).
        static_noise_share: share of static (parked / standing-vehicle) tracks that get noise at all
            (at 1/4 of the moving-track level); the others are exactly still, as most in WOMD are.
        speed_variability: scale of drivers' desired-speed drift (an Ornstein-Uhlenbeck process of
            std 8 % of the base speed, time constant 4 s) and of the spread of driver parameters;
            0 gives constant desired speeds and identical drivers.
        lateral_wander_m: std (m) of the lateral offset from the lane centre, varying along the route
            (a sum of three sinusoids of wavelength 40-160 m); heading follows the wandering path.
        lane_change_prob: probability that a vehicle on a multi-lane street changes lanes there.
        pedestrian_model: ``"social"`` (body heading not tied to the velocity: OU yaw noise, standing
            people turn; sway while standing) or ``"kinematic"`` (heading = walking direction, no sway).
        outlier_rate: per-step probability of a velocity glitch (8 x the velocity noise at that step); a quarter
            of it is the rate at which a social pedestrian's heading estimate jumps by 0.6-pi rad for 1-3 steps
            (WOMD's pedestrian headings do).
    """

    position_jitter_m: float = 0.007
    heading_noise_rad: float = 0.0015
    velocity_noise_mps: float = 0.18
    static_noise_share: float = 0.3
    speed_variability: float = 1.0
    lateral_wander_m: float = 0.25
    lane_change_prob: float = 0.3
    pedestrian_model: str = "social"
    outlier_rate: float = 0.02

    def __post_init__(self) -> None:
        for name in ("position_jitter_m", "heading_noise_rad", "velocity_noise_mps", "static_noise_share",
                     "speed_variability", "lateral_wander_m", "lane_change_prob", "outlier_rate"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and value >= 0 and math.isfinite(value)):
                raise ValueError(f"MotionRealism.{name} must be a finite number >= 0, got {value!r}")
        if self.lane_change_prob > 1 or self.static_noise_share > 1 or self.outlier_rate > 1:
            raise ValueError("MotionRealism.lane_change_prob, static_noise_share and outlier_rate must be <= 1")
        if self.pedestrian_model not in ("social", "kinematic"):
            raise ValueError(f"MotionRealism.pedestrian_model must be 'social' or 'kinematic', "
                             f"got {self.pedestrian_model!r}")

    @classmethod
    def clean(cls) -> "MotionRealism":
        """No observation noise, constant desired speeds, no wander, kinematic pedestrians."""
        return cls(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.3, "kinematic", 0.0)

    def scaled(self, factor: float) -> "MotionRealism":
        """Every noise / variability knob times ``factor`` (lane changes and pedestrian model kept)."""
        return replace(self, position_jitter_m=self.position_jitter_m * factor,
                       heading_noise_rad=self.heading_noise_rad * factor,
                       velocity_noise_mps=self.velocity_noise_mps * factor,
                       speed_variability=self.speed_variability * factor,
                       lateral_wander_m=self.lateral_wander_m * factor)


REALISM_LEVELS: Dict[str, MotionRealism] = {
    "clean": MotionRealism.clean(),
    "womd": MotionRealism(),
    "noisy": MotionRealism().scaled(2.0),
}
"""Named realism settings: ``clean`` (smooth, noise-free), ``womd`` (default, sized to the real scenario)
and ``noisy`` (twice the noise)."""


# ----------------------------------------------------------------------------------------------
# Road network
# ----------------------------------------------------------------------------------------------


@dataclass
class _Street:
    n_pos: int  # lanes in the street's canonical direction (+x for rows, +y for columns)
    n_neg: int
    width: float
    median: float
    limit_mph: float
    strip: float  # kerb-side parking strip width (0: none)


@dataclass
class _CRoad:
    """A straight road piece of the network; ``fwd`` lanes run along ``ref``."""

    ref: np.ndarray  # (P, 2), uniform spacing <= 0.5 m
    street: _Street
    n_fwd: int
    n_bwd: int
    start_node: int
    end_node: int  # -1: a stub leaving the map
    fwd_lanes: List[List[int]] = field(default_factory=list)  # per lane k: piece ids in travel order
    bwd_lanes: List[List[int]] = field(default_factory=list)
    right_kerb: Optional[np.ndarray] = None  # road edges along ref (right / left of ref)
    left_kerb: Optional[np.ndarray] = None

    def offset_of(self, forward: bool, k: int) -> float:
        d = self.street.median + (k + 0.5) * self.street.width
        return -d if forward else d

    def lane_path(self, forward: bool, k: int) -> np.ndarray:
        p = _offset(self.ref, self.offset_of(forward, k))
        return p if forward else p[::-1]

    def half_width(self, forward: bool) -> float:
        n = self.n_fwd if forward else self.n_bwd
        return self.street.median + n * self.street.width + self.street.strip + 0.3


@dataclass
class _RoadLane:
    """Routing unit: one lane of one road over its full length."""

    road: int
    forward: bool
    k: int
    pts: np.ndarray
    exits: List[Tuple[int, int]] = field(default_factory=list)  # (connector lane id, next road-lane index)
    stop: Tuple[int, int] = (0, -1)  # control at the end: (0 none / 1 signal / 2 stop, signal column)
    leaves_map: bool = False


@dataclass
class City:
    """A built network: the map features (in ``map``) plus what the agents need."""

    map: _s._MapBuilder
    roads: List[_CRoad]
    road_lanes: List[_RoadLane]
    connectors: Dict[int, np.ndarray]
    turn_of: Dict[int, float]  # connector id -> heading change (rad, left positive)
    signal_lanes: List[Tuple[int, int, np.ndarray]]
    signal_timing: List[Tuple[float, float, float]]  # per signal node: green A, green B, offset
    signal_node_of_lane: List[int]
    entries: List[int]  # road-lane indices that enter the map from a stub
    stalls: List[Tuple[np.ndarray, float]]  # parking positions, heading
    sidewalks: List[np.ndarray]
    lot_paths: List[np.ndarray]
    nodes: np.ndarray


def _street(rng: np.random.Generator, major: bool) -> _Street:
    n = (int(rng.integers(2, 5)), int(rng.integers(2, 5))) if major else (int(rng.integers(1, 3)),) * 2
    if not major and rng.random() < 0.3:
        n = (1, 1)
    median = float(rng.uniform(1.0, 3.0)) if (major and rng.random() < 0.35) else 0.0
    limit = float(rng.choice([35.0, 40.0, 45.0])) if major else float(rng.choice([25.0, 30.0, 35.0]))
    strip = 2.4 if rng.random() < (0.35 if major else 0.6) else 0.0
    return _Street(n[0], n[1], float(rng.uniform(3.3, 3.8)), median, limit, strip)


def _connected(n_nodes: int, edges: Sequence[Tuple[int, int]]) -> bool:
    adj: Dict[int, List[int]] = {i: [] for i in range(n_nodes)}
    for a, b in edges:
        adj[a].append(b)
        adj[b].append(a)
    seen, todo = {0}, [0]
    while todo:
        for m in adj[todo.pop()]:
            if m not in seen:
                seen.add(m)
                todo.append(m)
    return len(seen) == n_nodes


def _cut_pieces(n_pts: int, rng: np.random.Generator) -> List[Tuple[int, int]]:
    """Index ranges [a, b] (inclusive, sharing end points) cutting a lane of n_pts points into 1-6 pieces."""
    length = (n_pts - 1) * 0.5
    n_pieces = int(np.clip(round(length / float(rng.uniform(12.0, 30.0))), 1, 6))
    cuts = np.linspace(0, n_pts - 1, n_pieces + 1).round().astype(int)
    return [(int(cuts[i]), int(cuts[i + 1])) for i in range(n_pieces)]


def _add_road(mb: _s._MapBuilder, road: _CRoad, rng: np.random.Generator, sidewalks: List[np.ndarray]) -> None:
    """Lanes (cut into pieces), lane lines, centre line or median, kerbs and sidewalks of one road."""
    st = road.street
    w, med = st.width, st.median
    fwd_lines: List[Tuple[int, int]] = []  # (feature id, boundary type) left of fwd lane k
    bwd_lines: List[Tuple[int, int]] = []
    if med > 0:
        fwd_lines.append((mb.add_edge(_offset(road.ref, -med), _RE.TYPE_ROAD_EDGE_MEDIAN), _RL.TYPE_UNKNOWN))
        bwd_lines.append((mb.add_edge(_offset(road.ref, med)[::-1], _RE.TYPE_ROAD_EDGE_MEDIAN), _RL.TYPE_UNKNOWN))
    else:
        kind = _RL.TYPE_SOLID_DOUBLE_YELLOW if (road.n_fwd + road.n_bwd > 2 or rng.random() < 0.5) \
            else _RL.TYPE_SOLID_SINGLE_YELLOW
        cid = mb.add_line(road.ref, kind)
        fwd_lines.append((cid, kind))
        bwd_lines.append((cid, kind))
    for k in range(1, road.n_fwd):
        fwd_lines.append((mb.add_line(_offset(road.ref, -(med + k * w)), _RL.TYPE_BROKEN_SINGLE_WHITE),
                          _RL.TYPE_BROKEN_SINGLE_WHITE))
    for k in range(1, road.n_bwd):
        bwd_lines.append((mb.add_line(_offset(road.ref, med + k * w)[::-1], _RL.TYPE_BROKEN_SINGLE_WHITE),
                          _RL.TYPE_BROKEN_SINGLE_WHITE))
    outer: Dict[bool, Tuple[int, int]] = {}
    for forward, n in ((True, road.n_fwd), (False, road.n_bwd)):
        sign = -1.0 if forward else 1.0
        if st.strip > 0:  # solid white line at the lane edge, kerb beyond the parking strip
            line = _offset(road.ref, sign * (med + n * w))
            outer[forward] = (mb.add_line(line if forward else line[::-1], _RL.TYPE_SOLID_SINGLE_WHITE),
                              _RL.TYPE_SOLID_SINGLE_WHITE)
        kerb = _offset(road.ref, sign * road.half_width(forward))
        eid = mb.add_edge(kerb if forward else kerb[::-1], _RE.TYPE_ROAD_EDGE_BOUNDARY)
        if forward:
            road.right_kerb = kerb
        else:
            road.left_kerb = kerb
        if st.strip == 0:
            outer[forward] = (eid, _RL.TYPE_UNKNOWN)
        sidewalks.append(_offset(road.ref, sign * (road.half_width(forward) + 2.0)))

    n_pts = len(road.ref)
    pieces = _cut_pieces(n_pts, rng)
    for forward, n, lines in ((True, road.n_fwd, fwd_lines), (False, road.n_bwd, bwd_lines)):
        per_lane: List[List[_s._Lane]] = []
        for k in range(n):
            path = road.lane_path(forward, k)
            chain: List[_s._Lane] = []
            for a, b in pieces:
                lane = _s._Lane(mb.new_id(), path[a: b + 1].copy(), st.limit_mph)
                mb.lanes[lane.id] = lane
                last = b - a
                lane.left_boundaries.append((0, last, lines[k][0], lines[k][1]))
                right = lines[k + 1] if k + 1 < n else outer[forward]
                lane.right_boundaries.append((0, last, right[0], right[1]))
                if chain:
                    chain[-1].exit.append(lane.id)
                    lane.entry.append(chain[-1].id)
                chain.append(lane)
            per_lane.append(chain)
        for k in range(n):
            for p_i, me in enumerate(per_lane[k]):
                last = len(me.pts) - 1
                if k > 0:
                    nb = per_lane[k - 1][p_i]
                    me.left_neighbors.append((nb.id, 0, last, 0, len(nb.pts) - 1))
                if k + 1 < n:
                    nb = per_lane[k + 1][p_i]
                    me.right_neighbors.append((nb.id, 0, last, 0, len(nb.pts) - 1))
        ids = [[lane.id for lane in chain] for chain in per_lane]
        if forward:
            road.fwd_lanes = ids
        else:
            road.bwd_lanes = ids


def _grid(rng: np.random.Generator) -> Tuple[int, int]:
    options = [(2, 1), (3, 1), (2, 2), (3, 2)]
    return options[int(rng.choice(len(options), p=[0.3, 0.15, 0.4, 0.15]))]


def build_city(rng: np.random.Generator) -> City:
    """A random road network with its map features (local frame, metres)."""
    mb = _s._MapBuilder(rng)
    nx, ny = _grid(rng)
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(80.0, 135.0, size=nx - 1))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(70.0, 115.0, size=ny - 1))])
    nodes = np.array([[x, y] for y in ys for x in xs]) + rng.uniform(-3.0, 3.0, size=(nx * ny, 2))
    nodes -= nodes.mean(axis=0)
    node_id = {(i, j): j * nx + i for j in range(ny) for i in range(nx)}
    major_row = int(rng.integers(ny))
    rows = [_street(rng, j == major_row) for j in range(ny)]
    cols = [_street(rng, rng.random() < 0.3) for _ in range(nx)]

    # Edges between neighbouring nodes; an internal edge may be dropped (T-junctions) if every node keeps
    # >= 3 arms in total and the grid stays connected.
    edges: List[Tuple[int, int, _Street, bool]] = []  # a, b, street, canonical direction a -> b
    for j in range(ny):
        for i in range(nx - 1):
            edges.append((node_id[i, j], node_id[i + 1, j], rows[j], True))
    for i in range(nx):
        for j in range(ny - 1):
            edges.append((node_id[i, j], node_id[i, j + 1], cols[i], True))
    stubs: List[Tuple[int, np.ndarray, _Street, bool]] = []  # node, outward unit, street, outward = canonical
    for (i, j), nid in node_id.items():
        for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            if (i + di, j + dj) in node_id:
                continue
            street = rows[j] if dj == 0 else cols[i]
            stubs.append((nid, np.array([di, dj], dtype=float), street, (di + dj) > 0))
    arms = np.zeros(len(nodes), dtype=int)
    for a, b, _, _ in edges:
        arms[a] += 1
        arms[b] += 1
    for nid, _, _, _ in stubs:
        arms[nid] += 1
    keep_stub = []
    for st in stubs:  # drop some stubs (T-junctions at the border), keeping >= 3 arms per node
        if arms[st[0]] > 3 and rng.random() < 0.25:
            arms[st[0]] -= 1
            continue
        keep_stub.append(st)
    if len(edges) > 2 and rng.random() < 0.3:
        e = int(rng.integers(len(edges)))
        a, b = edges[e][0], edges[e][1]
        rest = [(x, y) for k, (x, y, _, _) in enumerate(edges) if k != e]
        if arms[a] > 3 and arms[b] > 3 and _connected(len(nodes), rest):
            arms[a] -= 1
            arms[b] -= 1
            edges.pop(e)

    # Mouth radius per node from the widest arm.
    half = np.zeros(len(nodes))
    for a, b, street, _ in edges:
        hw = street.median + max(street.n_pos, street.n_neg) * street.width + street.strip
        half[a], half[b] = max(half[a], hw), max(half[b], hw)
    for nid, _, street, _ in keep_stub:
        half[nid] = max(half[nid], street.median + max(street.n_pos, street.n_neg) * street.width + street.strip)
    mouth = half + rng.uniform(5.0, 8.0, size=len(nodes))

    roads: List[_CRoad] = []
    sidewalks: List[np.ndarray] = []
    node_arms: List[List[Tuple[int, bool, float]]] = [[] for _ in nodes]  # (road, road starts here, angle out)

    def straight(p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
        n = max(2, int(math.ceil(np.linalg.norm(p1 - p0) / 0.5 - 1e-9)) + 1)
        t = np.linspace(0.0, 1.0, n)[:, None]
        return p0 + t * (p1 - p0)

    for a, b, street, canon in edges:
        u = nodes[b] - nodes[a]
        u /= np.linalg.norm(u)
        ref = straight(nodes[a] + u * mouth[a], nodes[b] - u * mouth[b])
        road = _CRoad(ref, street, street.n_pos, street.n_neg, a, b)
        _add_road(mb, road, rng, sidewalks)
        roads.append(road)
        ang = math.atan2(u[1], u[0])
        node_arms[a].append((len(roads) - 1, True, ang))
        node_arms[b].append((len(roads) - 1, False, ang + math.pi))
    for nid, u, street, canon in keep_stub:
        length = float(rng.uniform(45.0, 85.0))
        ref = straight(nodes[nid] + u * mouth[nid], nodes[nid] + u * (mouth[nid] + length))
        n_f, n_b = (street.n_pos, street.n_neg) if canon else (street.n_neg, street.n_pos)
        road = _CRoad(ref, street, n_f, n_b, nid, -1)
        _add_road(mb, road, rng, sidewalks)
        roads.append(road)
        node_arms[nid].append((len(roads) - 1, True, math.atan2(u[1], u[0])))

    # Road lanes (routing units).
    road_lanes: List[_RoadLane] = []
    index_of: Dict[Tuple[int, bool, int], int] = {}
    entries: List[int] = []
    for r_i, road in enumerate(roads):
        for forward, n in ((True, road.n_fwd), (False, road.n_bwd)):
            for k in range(n):
                rl = _RoadLane(r_i, forward, k, road.lane_path(forward, k))
                rl.leaves_map = forward and road.end_node < 0
                index_of[r_i, forward, k] = len(road_lanes)
                if road.end_node < 0 and not forward:
                    entries.append(len(road_lanes))
                road_lanes.append(rl)

    # Intersections: control, connectors, stop signs, crosswalks, corner kerbs.
    signal_lanes: List[Tuple[int, int, np.ndarray]] = []
    signal_timing: List[Tuple[float, float, float]] = []
    signal_node_of_lane: List[int] = []
    connectors: Dict[int, np.ndarray] = {}
    coordinated = rng.random() < 0.6
    for nid, arm_list in enumerate(node_arms):
        control = str(rng.choice(["signal", "stop", "none"], p=[0.6, 0.25, 0.15]))
        if len(arm_list) == 3 and control == "none":
            control = "stop"
        sig_node = len(signal_timing)
        if control == "signal":
            # Rows (group 0, where the major street runs) get the longer green.
            timing = (float(rng.uniform(25, 45)), float(rng.uniform(10, 20)), float(rng.uniform(0, 80)))
            if coordinated and signal_timing:  # a green wave: every light runs the first one's plan
                timing = signal_timing[0]
            signal_timing.append(timing)
        widest = max((roads[r].n_fwd + roads[r].n_bwd) for r, _, _ in arm_list)
        all_way = rng.random() < 0.4 or all((roads[r].n_fwd + roads[r].n_bwd) == widest for r, _, _ in arm_list)
        for r_a, starts_a, ang_a in arm_list:
            ra = roads[r_a]
            in_fwd = not starts_a  # lanes arriving at this node
            n_in = ra.n_fwd if in_fwd else ra.n_bwd
            in_heading = ang_a + math.pi
            approach = []
            for r_b, starts_b, ang_b in arm_list:
                if r_b == r_a:
                    continue
                rb = roads[r_b]
                out_fwd = starts_b
                n_out = rb.n_fwd if out_fwd else rb.n_bwd
                turn = float(_wrap(ang_b - in_heading))
                if abs(turn) < np.deg2rad(35):
                    pairs = [(i, min(i, n_out - 1)) for i in range(n_in)]
                elif turn > 0:
                    pairs = [(0, 0)]
                else:
                    pairs = [(n_in - 1, n_out - 1)]
                for i, j in pairs:
                    src = index_of[r_a, in_fwd, i]
                    dst = index_of[r_b, out_fwd, j]
                    lin = mb.lanes[(ra.fwd_lanes if in_fwd else ra.bwd_lanes)[i][-1]]
                    lout = mb.lanes[(rb.fwd_lanes if out_fwd else rb.bwd_lanes)[j][0]]
                    curve = _resample(_hermite(lin.pts[-1], in_heading, lout.pts[0], ang_b, tangent_scale=0.55))
                    conn = _s._Lane(mb.new_id(), curve, ra.street.limit_mph)
                    mb.lanes[conn.id] = conn
                    conn.entry.append(lin.id)
                    conn.exit.append(lout.id)
                    lin.exit.append(conn.id)
                    lout.entry.append(conn.id)
                    connectors[conn.id] = curve
                    road_lanes[src].exits.append((conn.id, dst))
                    approach.append(lin.id)
                    if control == "signal":
                        group = int(round((ang_a % np.pi) / (np.pi / 2))) % 2
                        road_lanes[src].stop = (1, -1)
                        signal_lanes.append((conn.id, group, lin.pts[-1]))
                        signal_node_of_lane.append(sig_node)
                    elif control == "stop":
                        road_lanes[src].stop = (2, -1)
            minor = all_way or (ra.n_fwd + ra.n_bwd) < widest
            if control == "stop" and not minor:  # two-way stop: the wider street has priority
                for i in range(n_in):
                    road_lanes[index_of[r_a, in_fwd, i]].stop = (0, -1)
            if control == "stop" and approach and minor:
                kerb = (ra.right_kerb[-1] if in_fwd else ra.left_kerb[0])
                mb.stop_signs.append((mb.new_id(), sorted(set(approach)), kerb.copy()))
            # Crosswalk at this mouth.
            if rng.random() < (0.7 if control == "signal" else 0.35):
                depth = float(rng.uniform(3.0, 4.5))
                total = _arclength(ra.ref)[-1]
                s0 = 0.8 if starts_a else total - 0.8 - depth
                mb.add_crosswalk(_as_simple_road(ra), s0, depth)
        # Corner kerbs between consecutive arms (counter-clockwise).
        order = sorted(arm_list, key=lambda x: x[2] % (2 * np.pi))
        for (r_a, s_a, ang_a), (r_b, s_b, ang_b) in zip(order, order[1:] + order[:1]):
            if len(order) < 2:
                break
            ra, rb = roads[r_a], roads[r_b]
            p0 = ra.left_kerb[0] if s_a else ra.right_kerb[-1]  # arm a's outward-left kerb at the mouth
            p1 = rb.right_kerb[0] if s_b else rb.left_kerb[-1]  # arm b's outward-right kerb
            if ((ang_b - ang_a) % (2 * np.pi)) > np.deg2rad(150):
                mb.add_edge(np.stack([p0, p1]), _RE.TYPE_ROAD_EDGE_BOUNDARY)
            else:
                mb.add_edge(_hermite(p0, ang_a + np.pi, p1, ang_b, tangent_scale=0.6), _RE.TYPE_ROAD_EDGE_BOUNDARY)

    # Lane-graph columns of the signals, per road lane arriving at a signalised node.
    col_of_conn = {lane_id: c for c, (lane_id, _, _) in enumerate(signal_lanes)}
    for rl in road_lanes:
        if rl.stop[0] == 1:
            rl.stop = (1, col_of_conn[rl.exits[0][0]])

    turn_of = {cid: float(_wrap(math.atan2(*(c[-1] - c[-2])[::-1]) - math.atan2(*(c[1] - c[0])[::-1])))
               for cid, c in connectors.items()}
    city = City(mb, roads, road_lanes, connectors, turn_of, signal_lanes, signal_timing, signal_node_of_lane, entries,
                [], sidewalks, [], nodes)
    _add_parking(city, rng)
    for r_i, road in enumerate(roads):
        if road.end_node >= 0 and rng.random() < 0.2:
            total = _arclength(road.ref)[-1]
            mb.add_speed_bump(_as_simple_road(road), float(rng.uniform(0.3, 0.7)) * total, 1.5)
    return city


def _as_simple_road(road: _CRoad) -> _s._Road:
    """The base generator's road view (crosswalk / speed-bump helpers), kerb to kerb."""
    st = road.street
    extra = st.strip / st.width
    return _s._Road(road.ref, st.width, road.n_fwd + extra, road.n_bwd + extra, st.median)  # type: ignore[arg-type]


def _add_parking(city: City, rng: np.random.Generator) -> None:
    """Parking lots behind the kerb (outline, driveway, stalls) and kerb-side parking slots."""
    mb = city.map
    lane_pts = np.concatenate([lane.pts for lane in mb.lanes.values()])
    n_lots = int(rng.integers(0, 4))
    lots: List[Tuple[np.ndarray, float]] = []
    roads = [r for r in city.roads if r.end_node >= 0 and _arclength(r.ref)[-1] > 45.0] or city.roads
    for _ in range(n_lots):
        road = roads[int(rng.integers(len(roads)))]
        forward = bool(rng.random() < 0.5)  # side of the road (right of ref if forward)
        total = _arclength(road.ref)[-1]
        length = float(min(rng.uniform(25.0, 60.0), total - 10.0))
        if length < 20.0:
            continue
        s0 = float(rng.uniform(5.0, total - 5.0 - length))
        depth = float(rng.uniform(19.0, 36.0))
        setback = road.half_width(forward) + 3.5
        u = road.ref[-1] - road.ref[0]
        u /= np.linalg.norm(u)
        nrm = np.array([-u[1], u[0]]) * (-1.0 if forward else 1.0)  # points away from the road
        base = road.ref[0] + u * s0
        corners = [base + nrm * setback, base + u * length + nrm * setback,
                   base + u * length + nrm * (setback + depth), base + nrm * (setback + depth)]
        grid = np.array([c0 + t * (c1 - c0) for c0, c1 in zip(corners, corners[1:] + corners[:1])
                         for t in np.linspace(0, 1, 12)])
        d = np.min(np.linalg.norm(grid[:, None, :] - lane_pts[None, ::4, :], axis=2), axis=1)
        centre = base + u * (length / 2) + nrm * (setback + depth / 2)
        radius = 0.5 * math.hypot(length, depth)
        if d.min() < 6.0 or any(np.linalg.norm(centre - c) < radius + r + 2.0 for c, r in lots):
            continue
        lots.append((centre, radius))
        # Outline with a 7 m gap for the driveway in the middle of the road-side edge.
        gap_c = base + u * (length / 2) + nrm * setback
        outline = [gap_c + u * 3.5, corners[1], corners[2], corners[3], corners[0], gap_c - u * 3.5]
        mb.add_edge(np.concatenate([_resample(np.stack([p, q])) for p, q in zip(outline, outline[1:])]),
                    _RE.TYPE_ROAD_EDGE_BOUNDARY)
        kerb_c = base + u * (length / 2) + nrm * road.half_width(forward)
        mb.driveways.append((mb.new_id(), np.stack([kerb_c - u * 3.5, gap_c - u * 3.5, gap_c + u * 3.5,
                                                    kerb_c + u * 3.5])))
        # Stall rows: along the inner and outer edge of the lot, aisle in between.
        heading_in = math.atan2(nrm[1], nrm[0])
        n_stalls = int((length - 2.0) // 2.7)
        rows_at = [2.9, depth - 2.9]
        if depth > 30:
            rows_at += [depth / 2 - 2.8, depth / 2 + 2.8]
        for r_off in rows_at:
            for k in range(n_stalls):
                along = 1.0 + 2.7 * (k + 0.5)
                if abs(along - length / 2) < 4.5 and r_off < 6:
                    continue  # keep the entrance free
                pos = base + u * along + nrm * (setback + r_off)
                city.stalls.append((pos, heading_in + (math.pi if rng.random() < 0.5 else 0.0)))
        aisle = [base + u * 2.0 + nrm * (setback + depth / 2), base + u * (length - 2.0) + nrm * (setback + depth / 2)]
        city.lot_paths.append(_resample(np.stack(aisle)))
        if rng.random() < 0.3:
            mid = base + u * (length * 0.3) + nrm * (setback + depth / 2)
            mb.speed_bumps.append((mb.new_id(), np.stack([mid - nrm * 3.0, mid - nrm * 3.0 + u * 1.2,
                                                          mid + nrm * 3.0 + u * 1.2, mid + nrm * 3.0])))
    # Kerb-side parking strips.
    for road in city.roads:
        if road.street.strip <= 0:
            continue
        total = _arclength(road.ref)[-1]
        u = road.ref[-1] - road.ref[0]
        u /= np.linalg.norm(u)
        for forward in (True, False):
            off = road.half_width(forward) - 0.3 - road.street.strip / 2
            sign = -1.0 if forward else 1.0
            nrm = np.array([-u[1], u[0]]) * sign
            h = math.atan2(u[1], u[0]) + (0.0 if forward else math.pi)
            for along in np.arange(10.0, total - 10.0, 6.5):
                city.stalls.append((road.ref[0] + u * along + nrm * off, h))


# ----------------------------------------------------------------------------------------------
# Vehicles and cyclists
# ----------------------------------------------------------------------------------------------


@dataclass
class _CPlan:
    path: np.ndarray  # (P, 2), uniform spacing
    s0: float
    s_map: Tuple[float, float]  # mapped interval of the path (valid states)
    stops: List[Tuple[float, int, int]]  # (s of stop line, control 1 signal / 2 stop, signal column)
    kind: int
    dims: Tuple[float, float, float]
    base_speed: float
    info: str


def _extend_back(pts: np.ndarray, extra: float) -> np.ndarray:
    d = pts[0] - pts[1]
    d = d / max(np.linalg.norm(d), 1e-9)
    n = int(extra / 0.5)
    head = pts[0] + d * (np.arange(n, 0, -1)[:, None] * 0.5)
    return np.concatenate([head, pts], axis=0)


def _route(city: City, rng: np.random.Generator, start: int, need: float, lane_change_prob: float,
           kind: int, straight_weight: float = 8.0) -> Tuple[List[np.ndarray], List[Tuple[float, int, int]], str, bool]:
    """Random walk over the lane graph from road lane ``start`` until ``need`` metres are mapped.

    Returns the path parts, the stop lines (arc length from the route start), a label and whether the
    route leaves the map at its end.
    """
    parts: List[np.ndarray] = []
    stops: List[Tuple[float, int, int]] = []
    s_total = 0.0
    cur = start
    info = "lane"
    while True:
        rl = city.road_lanes[cur]
        pts = rl.pts
        road = city.roads[rl.road]
        n_same = road.n_fwd if rl.forward else road.n_bwd
        if kind == VEHICLE and n_same > 1 and rng.random() < lane_change_prob and len(pts) > 80:
            k1 = rl.k + (1 if rl.k == 0 else -1 if rl.k == n_same - 1 else int(rng.choice([-1, 1])))
            other = city.road_lanes[[i for i, x in enumerate(city.road_lanes)
                                     if x.road == rl.road and x.forward == rl.forward and x.k == k1][0]]
            s = _arclength(pts)
            span = float(min(rng.uniform(25.0, 45.0), 0.6 * s[-1]))
            start_s = float(rng.uniform(0.1, 0.9) * max(s[-1] - span - 10.0, 0.0))
            w = _smoothstep((s - start_s) / span)[:, None]
            pts = (1.0 - w) * pts + w * other.pts
            rl = other
            info = "lane_change"
        if kind == CYCLIST:
            pts = _offset(pts, -(road.street.width / 2 - 0.8))
        parts.append(pts if not parts else pts[1:])
        s_total += _arclength(pts)[-1]
        if rl.leaves_map:
            return parts, stops, info, True
        if not rl.exits:
            return parts, stops, info, True
        if rl.stop[0]:
            stops.append((s_total, rl.stop[0], rl.stop[1]))
        turns = [city.turn_of[c] for c, _ in rl.exits]
        weight = np.array([straight_weight if abs(t) < 0.6 else 1.0 for t in turns])
        pick = int(rng.choice(len(rl.exits), p=weight / weight.sum()))
        conn_id, nxt = rl.exits[pick]
        conn = city.connectors[conn_id]
        turn = turns[pick]
        if info == "lane" and abs(turn) > 0.6:
            info = "left" if turn > 0 else "right"
        if kind == CYCLIST:
            conn = _offset(conn, -(road.street.width / 2 - 0.8))
        parts.append(conn[1:])
        s_total += _arclength(conn)[-1]
        cur = nxt
        if s_total >= need:
            rl2 = city.road_lanes[cur]
            tail = rl2.pts if kind != CYCLIST else _offset(rl2.pts, -(city.roads[rl2.road].street.width / 2 - 0.8))
            parts.append(tail[1:])
            return parts, stops, info, True


def _plan_moving(city: City, rng: np.random.Generator, n: int, kind: int, realism: MotionRealism,
                 starts: List[np.ndarray], sdc: bool = False) -> List[_CPlan]:
    plans: List[_CPlan] = []
    n_rl = len(city.road_lanes)
    attempts = 0
    while len(plans) < n and attempts < (80 if sdc else 6 * n + 10):
        attempts += 1
        dims = _s._vehicle_dims(rng) if kind == VEHICLE else _s._cyclist_dims(rng)
        limit = 0.44704 * city.roads[0].street.limit_mph
        if kind == VEHICLE:
            spread = 0.15 * min(1.0, realism.speed_variability) + 0.02
            base = float(np.clip(rng.normal(1.0, spread), 0.6, 1.3))
        else:
            base = float(rng.uniform(3.0, 7.0))
        entering = (not sdc) and city.entries and rng.random() < 0.3
        start = int(city.entries[int(rng.integers(len(city.entries)))]) if entering else int(rng.integers(n_rl))
        limit = 0.44704 * city.roads[city.road_lanes[start].road].street.limit_mph
        v_base = base * limit if kind == VEHICLE else base
        parts, stops, info, leaves = _route(city, rng, start, v_base * 9.0 + 60.0, realism.lane_change_prob, kind)
        path = np.concatenate(parts)
        s_map_end = float(_arclength(path)[-1])
        first_len = float(_arclength(parts[0])[-1])
        back = 150.0
        path = _extend_back(path, back)
        path = _s._extend(path, 200.0)
        path = _resample(path)
        spacing = float(np.linalg.norm(path[1] - path[0]))
        s_map = (back, back + s_map_end)
        if entering:
            s0 = back - float(rng.uniform(5.0, 80.0))
        else:
            s0 = back + float(rng.uniform(0.0, 0.9 * first_len))
        if sdc:
            s0 = back + float(rng.uniform(0.0, 0.5 * first_len))
        i0 = int(min(len(path) - 1, s0 / spacing))
        p0 = path[i0]
        if starts and float(np.min(np.linalg.norm(np.asarray(starts) - p0, axis=1))) < 0.5 * dims[0] + 5.5:
            continue
        if sdc and s_map[1] - s0 < 1.35 * v_base * 9.0 + 10.0:
            continue
        starts.append(p0)
        plans.append(_CPlan(path, s0, s_map, [(back + s, c, col) for s, c, col in stops], kind, dims, v_base, info))
    return plans


def _signal_states(city: City) -> Optional[np.ndarray]:
    """(91, L) TrafficSignalLaneState values of every signal lane (two-phase cycle per node)."""
    if not city.signal_lanes:
        return None
    return _s._two_phase_states([city.signal_timing[node] for node in city.signal_node_of_lane],
                                [group for _, group, _ in city.signal_lanes])


def _simulate(plans: List[_CPlan], signals: Optional[np.ndarray], rng: np.random.Generator,
              realism: MotionRealism) -> Tuple[np.ndarray, np.ndarray]:
    """Path-following IDM traffic. Returns true states (N, 91, 5) = x, y, heading, vx, vy and s (N, 91)."""
    n = len(plans)
    if n == 0:
        return np.zeros((0, NUM_STEPS, 5)), np.zeros((0, NUM_STEPS))
    p_max = max(len(p.path) for p in plans)
    paths = np.zeros((n, p_max, 2))
    plen = np.array([len(p.path) for p in plans])
    for i, p in enumerate(plans):
        paths[i, : len(p.path)] = p.path
        paths[i, len(p.path):] = p.path[-1]
    spacing = np.linalg.norm(paths[:, 1] - paths[:, 0], axis=1)
    hdg = np.arctan2(np.gradient(paths[..., 1], axis=1), np.gradient(paths[..., 0], axis=1))
    dh = np.abs(_wrap(np.diff(hdg, axis=1)))
    kappa = np.concatenate([dh / spacing[:, None], np.zeros((n, 1))], axis=1)
    kappa = np.maximum.reduce([kappa, np.roll(kappa, 2, axis=1), np.roll(kappa, -2, axis=1)])
    s_path = spacing[:, None] * np.arange(p_max)[None, :]
    v_curve = np.sqrt(_s.LATERAL_ACCEL / np.maximum(kappa, 1e-4))
    c2 = v_curve ** 2 + 4.0 * s_path
    v_allow = np.sqrt(np.maximum(np.minimum.accumulate(c2[:, ::-1], axis=1)[:, ::-1] - 4.0 * s_path, 0.0))

    var = realism.speed_variability
    is_cyc = np.array([p.kind == CYCLIST for p in plans])
    length = np.array([p.dims[0] for p in plans])
    a_max = np.where(is_cyc, 1.0, 2.6) * np.exp(rng.normal(0.0, 0.2 * min(var, 2.0), size=n))
    b_comf = np.where(is_cyc, 1.5, 2.8) * np.exp(rng.normal(0.0, 0.15 * min(var, 2.0), size=n))
    headway = 1.4 * np.exp(rng.normal(0.0, 0.2 * min(var, 2.0), size=n))
    jam = 2.0
    base = np.array([p.base_speed for p in plans])
    # Desired speed: OU drift around the base speed (std 8 % x variability, tau 4 s).
    ou = np.zeros((n, NUM_STEPS))
    eps = rng.normal(0.0, 1.0, size=(n, NUM_STEPS))
    phi = math.exp(-DT / 4.0)
    ou[:, 0] = eps[:, 0]
    for t in range(1, NUM_STEPS):
        ou[:, t] = phi * ou[:, t - 1] + math.sqrt(1 - phi * phi) * eps[:, t]
    v_des = base[:, None] * np.maximum(0.3, 1.0 + 0.08 * var * ou)
    # Lateral wander as a smooth function of arc length: three sinusoids, wavelengths 40-160 m.
    wave_k = 2.0 * np.pi / rng.uniform(40.0, 160.0, size=(n, 3))
    wave_phase = rng.uniform(0.0, 2.0 * np.pi, size=(n, 3))
    wave_amp = realism.lateral_wander_m * math.sqrt(2.0 / 3.0) * np.where(is_cyc, 1.5, 1.0)

    k_max = max(1, max(len(p.stops) for p in plans))
    stop_s = np.full((n, k_max + 1), np.inf)
    stop_c = np.zeros((n, k_max + 1), dtype=np.int64)
    stop_col = np.zeros((n, k_max + 1), dtype=np.int64)
    for i, p in enumerate(plans):
        for k, (ss, c, col) in enumerate(p.stops):
            stop_s[i, k], stop_c[i, k], stop_col[i, k] = ss, c, col
    ptr = np.zeros(n, dtype=np.int64)
    waited = np.zeros(n)
    amber_seen = np.zeros(n, dtype=bool)  # saw the amber of its next light (and decided to stop)
    rows = np.arange(n)

    s = np.array([p.s0 for p in plans])
    v = base * rng.uniform(0.6, 1.05, size=n) * (rng.random(n) < 0.9)
    s_out = np.zeros((n, NUM_STEPS))
    for t in range(NUM_STEPS):
        fi = np.clip(s / spacing, 0, plen - 1.001)
        i0 = fi.astype(np.int64)
        x = paths[rows, i0, 0] + (fi - i0) * (paths[rows, i0 + 1, 0] - paths[rows, i0, 0])
        y = paths[rows, i0, 1] + (fi - i0) * (paths[rows, i0 + 1, 1] - paths[rows, i0, 1])
        h = hdg[rows, i0]
        # Leaders: agents whose position lies within 1.7 m of my path at their distance ahead.
        dx = x[None, :] - x[:, None]
        dy = y[None, :] - y[:, None]
        dist = np.hypot(dx, dy)
        ahead = (dx * np.cos(h)[:, None] + dy * np.sin(h)[:, None]) > 0
        cand = ahead & (dist < 60.0)
        np.fill_diagonal(cand, False)
        q = np.clip(i0[:, None] + np.round(dist / spacing[:, None]).astype(np.int64), 0, p_max - 1)
        lx = paths[rows[:, None], q, 0] - x[None, :]
        ly = paths[rows[:, None], q, 1] - y[None, :]
        same = np.cos(h[None, :] - hdg[rows[:, None], q]) > 0.5
        follow = cand & (np.hypot(lx, ly) < 1.7) & same
        gap_m = np.where(follow, dist - 0.5 * (length[:, None] + length[None, :]), np.inf)
        j = np.argmin(gap_m, axis=1)
        gap = gap_m[rows, j]
        v_lead = np.where(np.isfinite(gap), v[j], 0.0)
        # Stop lines: the next uncleared one.
        to_line = stop_s[rows, ptr] - s - 0.5 * length
        passed = to_line < -1.0
        ptr = np.minimum(ptr + passed, k_max)
        waited[passed] = 0.0
        amber_seen[passed] = False
        to_line = stop_s[rows, ptr] - s - 0.5 * length
        ctrl = stop_c[rows, ptr]
        blocking = np.zeros(n, dtype=bool)
        if signals is not None:
            state = signals[t, np.clip(stop_col[rows, ptr], 0, signals.shape[1] - 1)]
            green = (ctrl == 1) & (state == _SIG.LANE_STATE_GO)
            red = (ctrl == 1) & ~green
            # Amber: decide once, when it is first seen -- go if too close to stop at 3.5 m/s^2, else stop.
            first_amber = (ctrl == 1) & (state == _SIG.LANE_STATE_CAUTION) & ~amber_seen
            commit = first_amber & (to_line < v ** 2 / (2.0 * 3.5)) & (t > 0)  # at t = 0 speeds adapt instead
            stop_c[rows[commit], ptr[commit]] = 0  # go through
            amber_seen = np.where(green, False, amber_seen | first_amber)
            blocking |= red & ~commit
        at_sign = (ctrl == 2)
        waited += np.where(at_sign & (v < 0.4) & (to_line < 4.0), DT, 0.0)
        done = at_sign & (waited > float(1.2))
        stop_c[rows[done], ptr[done]] = 0
        blocking |= at_sign & ~done
        closer = blocking & (to_line + 1.0 < gap)
        gap = np.where(closer, np.maximum(to_line + 1.0, 0.05), gap)
        v_lead = np.where(closer, 0.0, v_lead)
        gap = np.maximum(gap, 0.05)
        v0 = np.maximum(np.minimum(v_des[:, t], v_allow[rows, i0]), 0.5)
        if t == 0:  # start consistent with the scene: able to follow, and to stop comfortably behind slow leaders
            room = np.maximum(0.0, gap - jam)
            v_safe = np.sqrt(np.where(np.isfinite(gap), v_lead ** 2 + 2.0 * b_comf * room, np.inf))
            v = np.minimum.reduce([v, v_allow[rows, i0], room / headway, v_safe])
        s_star = jam + np.maximum(0.0, v * headway + v * (v - v_lead) / (2.0 * np.sqrt(a_max * b_comf)))
        acc = a_max * (1.0 - (v / v0) ** 4 - np.where(np.isfinite(gap), (s_star / gap) ** 2, 0.0))
        acc = np.clip(acc, -_s.MAX_DECEL, _s.MAX_ACCEL)
        s_out[:, t] = s
        v_new = np.maximum(v + acc * DT, 0.0)
        s = s + 0.5 * (v + v_new) * DT
        v = v_new

    # Positions from s and the wander, headings from the wandering path, velocities from positions.
    fi = np.clip(s_out / spacing[:, None], 0, (plen - 1.001)[:, None])
    i0 = fi.astype(np.int64)
    frac = fi - i0
    r2 = rows[:, None]
    px = paths[r2, i0, 0] + frac * (paths[r2, i0 + 1, 0] - paths[r2, i0, 0])
    py = paths[r2, i0, 1] + frac * (paths[r2, i0 + 1, 1] - paths[r2, i0, 1])
    ph = hdg[r2, i0] + frac * _wrap(hdg[r2, i0 + 1] - hdg[r2, i0])
    arg = s_out[:, :, None] * wave_k[:, None, :] + wave_phase[:, None, :]
    off = wave_amp[:, None] * np.sin(arg).sum(axis=2)
    slope = wave_amp[:, None] * (wave_k[:, None, :] * np.cos(arg)).sum(axis=2)
    px = px - np.sin(ph) * off
    py = py + np.cos(ph) * off
    heading = ph + np.arctan(slope)
    vx = np.gradient(px, DT, axis=1)
    vy = np.gradient(py, DT, axis=1)
    out = np.stack([px, py, heading, vx, vy], axis=2)
    return out, s_out


# ----------------------------------------------------------------------------------------------
# Pedestrians and parked vehicles
# ----------------------------------------------------------------------------------------------


def _ou(rng: np.random.Generator, n: int, tau: float, smooth: int = 1) -> np.ndarray:
    """Unit-variance Ornstein-Uhlenbeck series (n,) with time constant ``tau`` s, optionally smoothed by a
    moving average of ``smooth`` steps (then rescaled to unit variance)."""
    phi = math.exp(-DT / tau)
    e = rng.normal(0.0, 1.0, size=n + smooth - 1)
    out = np.empty(len(e))
    out[0] = e[0]
    for t in range(1, len(e)):
        out[t] = phi * out[t - 1] + math.sqrt(1 - phi * phi) * e[t]
    if smooth > 1:
        out = np.convolve(out, np.full(smooth, 1.0 / smooth), mode="valid")
        out /= max(float(out.std()), 1e-6)
    return out


def _pedestrians(city: City, rng: np.random.Generator, n: int, realism: MotionRealism) -> List[_s._Agent]:
    mb = city.map
    social = realism.pedestrian_model == "social"
    out: List[_s._Agent] = []
    group_left = 0
    prev: Optional[Tuple[np.ndarray, float, float, int, bool, float]] = None
    for _ in range(n):
        if group_left > 0 and prev is not None:  # walk next to the previous pedestrian
            path, speed, pos0, wait, standing, lateral0 = prev
            lateral = lateral0 + float(rng.choice([-0.7, 0.7]))
            group_left -= 1
            info = "group"
        else:
            r = rng.random()
            if mb.crossings and r < 0.3:
                line = mb.crossings[int(rng.integers(len(mb.crossings)))]
                line = line if rng.random() < 0.5 else line[::-1]
                path, info = _resample(_s._extend(_extend_back(line, 6.0), 12.0)), "crossing"
            elif city.lot_paths and r < 0.45:
                line = city.lot_paths[int(rng.integers(len(city.lot_paths)))]
                path, info = (line if rng.random() < 0.5 else line[::-1]), "lot"
            else:
                side = city.sidewalks[int(rng.integers(len(city.sidewalks)))]
                path, info = _resample(side if rng.random() < 0.5 else side[::-1]), "sidewalk"
            standing = rng.random() < 0.3
            speed = 0.0 if standing else float(np.clip(rng.normal(1.35, 0.2), 0.7, 2.0))
            pos0 = float(rng.uniform(0.0, 0.7)) * _arclength(path)[-1]
            wait = int(rng.integers(0, 50)) if (info == "crossing" and rng.random() < 0.5) else 0
            lateral = float(rng.normal(0.0, 0.4))
            if rng.random() < 0.2:
                group_left = int(rng.integers(1, 3))
            prev = (path, speed, pos0, wait, standing, lateral)
        s_arr = _arclength(path)
        # Speed: OU fluctuation and occasional stops (phone, chat) for walkers.
        sp = np.full(NUM_STEPS, speed)
        if speed > 0:
            sp *= np.clip(1.0 + 0.12 * _ou(rng, NUM_STEPS, 2.0, smooth=5), 0.3, 1.6)
            sp[:wait] = 0.0
            if rng.random() < 0.15:
                t0 = int(rng.integers(0, 80))
                sp[t0: t0 + int(rng.integers(10, 40))] = 0.0
        pos = np.minimum(pos0 + np.concatenate([[0.0], np.cumsum(sp[:-1] * DT)]), s_arr[-1] - 0.01)
        x = np.interp(pos, s_arr, path[:, 0])
        y = np.interp(pos, s_arr, path[:, 1])
        tang = np.interp(pos, s_arr, np.unwrap(_s._headings(path)))
        wander = lateral + (0.15 * _ou(rng, NUM_STEPS, 3.0, smooth=9) if social else 0.0)
        x = x - np.sin(tang) * wander
        y = y + np.cos(tang) * wander
        if social and standing:  # sway while standing
            x = x + 0.03 * _ou(rng, NUM_STEPS, 0.3)
            y = y + 0.03 * _ou(rng, NUM_STEPS, 0.3)
        vx, vy = np.gradient(x, DT), np.gradient(y, DT)
        if social:
            body = tang + 0.05 * _ou(rng, NUM_STEPS, 1.5, smooth=5)
            if standing and rng.random() < 0.5:  # turns around now and then
                t0 = int(rng.integers(0, NUM_STEPS))
                body[t0:] += float(rng.uniform(-2.5, 2.5))
        else:
            body = np.where(np.hypot(vx, vy) > 0.2, np.arctan2(vy, vx), tang)
        traj = np.stack([x, y, body, vx, vy], axis=1)
        out.append(_s._Agent(PEDESTRIAN, _s._pedestrian_dims(rng), traj, moving=not standing and speed > 0,
                             route_info=info))
    return out


def _parked(city: City, rng: np.random.Generator, n: int) -> List[_s._Agent]:
    if not city.stalls or n <= 0:
        return []
    pick = rng.choice(len(city.stalls), size=min(n, len(city.stalls)), replace=False)
    out = []
    for k in np.sort(pick):
        pos, h = city.stalls[int(k)]
        dims = _s._vehicle_dims(rng)
        dims = (min(dims[0], 5.6), min(dims[1], 2.2), dims[2])
        traj = np.zeros((NUM_STEPS, 5))
        traj[:, 0:2] = pos + rng.normal(0.0, 0.15, size=2)
        traj[:, 2] = h + rng.normal(0.0, 0.03)
        out.append(_s._Agent(VEHICLE, dims, traj, moving=False, parked=True, route_info="parked"))
    return out


# ----------------------------------------------------------------------------------------------
# Observation noise, validity, scene assembly
# ----------------------------------------------------------------------------------------------


def _observe(agents: List[_s._Agent], rng: np.random.Generator, realism: MotionRealism) -> None:
    """Add per-track observation noise in place (positions, headings, velocities)."""
    for a in agents:
        scale = float(np.exp(rng.uniform(math.log(1 / 4), math.log(4))))
        if not a.moving and a.kind == VEHICLE:
            if rng.random() >= realism.static_noise_share:
                continue
            scale *= 0.25
        ped = a.kind == PEDESTRIAN
        sp = realism.position_jitter_m * scale
        sh = realism.heading_noise_rad * scale * (3.0 if ped else 1.0)
        sv = realism.velocity_noise_mps * scale * (0.6 if ped else 1.0)
        if sp > 0:
            a.traj[:, 0:2] += rng.normal(0.0, sp, size=(NUM_STEPS, 2))
        if sh > 0:
            a.traj[:, 2] += rng.normal(0.0, sh, size=NUM_STEPS)
        if sv > 0:
            noise = rng.normal(0.0, sv, size=(NUM_STEPS, 2))
            if realism.outlier_rate > 0:  # velocity glitches: 8 x the noise at a few steps
                noise[rng.random(NUM_STEPS) < realism.outlier_rate] *= 8.0
            a.traj[:, 3:5] += noise
        if ped and realism.outlier_rate > 0 and realism.pedestrian_model == "social":
            for t0 in np.flatnonzero(rng.random(NUM_STEPS) < 0.25 * realism.outlier_rate):
                jump = float(rng.uniform(0.6, np.pi)) * float(rng.choice([-1.0, 1.0]))
                a.traj[t0: t0 + int(rng.integers(1, 4)), 2] += jump  # the body heading estimate jumps


def _occlusion(rng: np.random.Generator, valid: np.ndarray, protected: np.ndarray) -> None:
    """Dropouts and short fragments (occlusions, range) in place on (n, 91) validity."""
    for i in range(len(valid)):
        if protected[i]:
            continue
        before = valid[i].copy()
        r = rng.random()
        if r < 0.22:  # a short fragment
            t0 = int(rng.integers(0, NUM_STEPS - 3))
            keep = np.zeros(NUM_STEPS, dtype=bool)
            keep[t0: t0 + int(rng.integers(3, 45))] = True
            valid[i] &= keep
        elif r < 0.3:
            valid[i, : int(rng.integers(1, 60))] = False
        elif r < 0.38:
            valid[i, int(rng.integers(20, 90)):] = False
        if rng.random() < 0.55:
            for _ in range(int(rng.integers(1, 4))):
                t0 = int(rng.integers(1, NUM_STEPS - 1))
                valid[i, t0: t0 + int(rng.geometric(0.2))] = False
        if not valid[i].any() and before.any():  # keep at least one observed step of a track that was there
            valid[i, int(np.flatnonzero(before)[0])] = True


def generate_city_scenario(seed: int, index: int, split: str, rng: np.random.Generator,
                           realism: MotionRealism) -> scenario_pb2.Scenario:
    """One WOMD-like city scene (see the module docstring); ``rng`` is the scenario's stream."""
    city = build_city(rng)
    signals = _signal_states(city)
    n_total = int(np.clip(rng.lognormal(math.log(110.0), 0.4), MIN_TRACKS, MAX_TRACKS))
    n_cyc = int(rng.integers(0, 5))
    n_veh = int(round((n_total - n_cyc) * rng.uniform(0.7, 0.95)))
    lane_len = sum((len(rl.pts) - 1) * 0.5 for rl in city.road_lanes)
    n_mov = int(min(round(n_veh * rng.uniform(0.35, 0.65)), lane_len / 28.0))
    n_static = min(n_veh - n_mov, len(city.stalls))
    starts: List[np.ndarray] = []
    sdc_plans = _plan_moving(city, rng, 1, VEHICLE, realism, starts, sdc=True)
    plans = sdc_plans + _plan_moving(city, rng, n_mov - len(sdc_plans), VEHICLE, realism, starts)
    plans += _plan_moving(city, rng, n_cyc, CYCLIST, realism, starts)
    true, s_out = _simulate(plans, signals, rng, realism)
    map_valid = [(s_out[i] >= p.s_map[0]) & (s_out[i] <= p.s_map[1]) for i, p in enumerate(plans)]
    seen = [i for i in range(len(plans)) if map_valid[i].any()]  # never on the map: not a track
    agents = [_s._Agent(plans[i].kind, plans[i].dims, true[i], moving=True, route_info=plans[i].info) for i in seen]
    map_valid = [map_valid[i] for i in seen]
    agents += _parked(city, rng, n_static)
    # Pedestrians: the rest of the budget, at most half of it unless the scene would fall below MIN_TRACKS.
    n_ped = max(0, min(n_total - len(agents), n_total // 2), MIN_TRACKS - len(agents))
    agents += _pedestrians(city, rng, n_ped, realism)
    map_valid += [np.ones(NUM_STEPS, dtype=bool)] * (len(agents) - len(map_valid))
    # "Moving" labels from the true motion (vehicles stopped for the whole scene count as static).
    for a in agents[: len(seen)]:
        ext = a.traj[:, 0:2].max(axis=0) - a.traj[:, 0:2].min(axis=0)
        a.moving = bool(np.hypot(*ext) >= 2.0)
    _observe(agents, rng, realism)

    n = len(agents)
    valid = np.stack(map_valid)
    # SDC: the first vehicle on the map for all 91 steps (the SDC plan, built for it, almost always).
    full = [i for i in range(len(seen)) if agents[i].kind == VEHICLE and valid[i].all()]
    if full:
        sdc_agent = full[0]
    else:  # no vehicle drives on the map all scene long (rare): the longest-observed vehicle
        vehicles = [i for i in range(n) if agents[i].kind == VEHICLE] or list(range(n))
        sdc_agent = max(vehicles, key=lambda i: int(valid[i].sum()))
    valid[sdc_agent] = True
    protected = np.zeros(n, dtype=bool)
    protected[sdc_agent] = True
    _occlusion(rng, valid, protected)
    order = rng.permutation(n)

    # Tracks to predict: valid now, mostly valid in the future, moving, mixed types.
    fut = valid[:, CUR + 1:].mean(axis=1)
    eligible = [i for i in range(n) if valid[i, CUR] and fut[i] >= 0.6 and valid[i, :CUR + 1].sum() >= 5]
    moving_el = [i for i in eligible if agents[i].moving]
    pool = {k: [i for i in rng.permutation(moving_el) if agents[int(i)].kind == k] for k in (VEHICLE, PEDESTRIAN, CYCLIST)}
    # Interesting vehicles first (turning or changing lanes), as WOMD's selection favours them.
    pool[VEHICLE].sort(key=lambda i: agents[int(i)].route_info not in ("left", "right", "lane_change"))
    n_ttp = int(rng.choice(np.arange(1, 9), p=np.array([1, 2, 3, 3, 3, 3, 3, 4]) / 22.0))
    chosen: List[int] = []
    chosen += [int(i) for i in pool[PEDESTRIAN][: int(rng.integers(0, 3))]]
    chosen += [int(i) for i in pool[CYCLIST][: int(rng.integers(0, 2))]]
    chosen += [int(i) for i in pool[VEHICLE][: max(0, n_ttp - len(chosen))]]
    if len(chosen) < n_ttp:
        rest = [i for i in eligible if i not in chosen]
        chosen += [int(i) for i in rng.permutation(rest)[: n_ttp - len(chosen)]] if rest else []
    chosen = chosen[: _s.MAX_TRACKS_TO_PREDICT] or [sdc_agent]
    return _s._emit_scenario(seed, index, split, rng, city.map, agents, valid, order, sdc_agent, chosen, signals,
                             city.signal_lanes)
