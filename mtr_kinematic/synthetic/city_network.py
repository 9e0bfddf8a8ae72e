"""The road network of the ``"womd"`` preset: a jittered grid of 3- and 4-arm intersections with stub
arms, lanes cut into pieces, connector lanes, signals, stop signs, crosswalks, kerbs and parking
(:func:`build_city`; local frame, metres).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
from waymo_open_dataset.protos import map_pb2

from .geometry import arclength, hermite, offset, resample, wrap_angle
from .map_builder import Lane, MapBuilder, Road

_RL = map_pb2.RoadLine
_RE = map_pb2.RoadEdge


@dataclass
class Street:
    """The cross-section of a row or column of the grid: lanes each way, lane width, median half-width (0: a painted
    centre line), speed limit and kerb-side parking strip width (m, mph)."""

    n_pos: int  # lanes in the street's canonical direction (+x for rows, +y for columns)
    n_neg: int
    width: float
    median: float
    limit_mph: float
    strip: float  # kerb-side parking strip width (0: none)


@dataclass
class CityRoad:
    """A straight road piece of the network; ``fwd`` lanes run along ``ref``."""

    ref: np.ndarray  # (P, 2), uniform spacing <= 0.5 m
    street: Street
    n_fwd: int
    n_bwd: int
    start_node: int
    end_node: int  # -1: a stub leaving the map
    fwd_lanes: List[List[int]] = field(default_factory=list)  # per lane k: piece ids in travel order
    bwd_lanes: List[List[int]] = field(default_factory=list)
    right_kerb: Optional[np.ndarray] = None  # road edges along ref (right / left of ref)
    left_kerb: Optional[np.ndarray] = None

    def offset_of(self, forward: bool, k: int) -> float:
        """Signed offset (left positive) of lane k's centre from ``ref``."""
        d = self.street.median + (k + 0.5) * self.street.width
        return -d if forward else d

    def lane_path(self, forward: bool, k: int) -> np.ndarray:
        """Centre line (P, 2) of lane k in its travel direction."""
        p = offset(self.ref, self.offset_of(forward, k))
        return p if forward else p[::-1]

    def half_width(self, forward: bool) -> float:
        """Distance (m) from ``ref`` to the kerb on the ``forward`` lanes' side."""
        n = self.n_fwd if forward else self.n_bwd
        return self.street.median + n * self.street.width + self.street.strip + 0.3


@dataclass
class RoadLane:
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

    map: MapBuilder
    roads: List[CityRoad]
    road_lanes: List[RoadLane]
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


def _street(rng: np.random.Generator, major: bool) -> Street:
    """A random cross-section: a major street has 2-4 lanes each way, a median at 35 % and 35-45 mph, a minor one
    1-2 (30 % one each way) and 25-35 mph; parking strips on 35 % (major) or 60 % (minor)."""
    n = (int(rng.integers(2, 5)), int(rng.integers(2, 5))) if major else (int(rng.integers(1, 3)),) * 2
    if not major and rng.random() < 0.3:
        n = (1, 1)
    median = float(rng.uniform(1.0, 3.0)) if (major and rng.random() < 0.35) else 0.0
    limit = float(rng.choice([35.0, 40.0, 45.0])) if major else float(rng.choice([25.0, 30.0, 35.0]))
    strip = 2.4 if rng.random() < (0.35 if major else 0.6) else 0.0
    return Street(n[0], n[1], float(rng.uniform(3.3, 3.8)), median, limit, strip)


def _connected(n_nodes: int, edges: Sequence[Tuple[int, int]]) -> bool:
    """Whether the undirected graph on nodes 0..n_nodes-1 with ``edges`` is connected."""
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


def _add_road(mb: MapBuilder, road: CityRoad, rng: np.random.Generator, sidewalks: List[np.ndarray]) -> None:
    """Lanes (cut into pieces), lane lines, centre line or median, kerbs and sidewalks of one road."""
    st = road.street
    w, med = st.width, st.median
    fwd_lines: List[Tuple[int, int]] = []  # (feature id, boundary type) left of fwd lane k
    bwd_lines: List[Tuple[int, int]] = []
    if med > 0:
        fwd_lines.append((mb.add_edge(offset(road.ref, -med), _RE.TYPE_ROAD_EDGE_MEDIAN), _RL.TYPE_UNKNOWN))
        bwd_lines.append((mb.add_edge(offset(road.ref, med)[::-1], _RE.TYPE_ROAD_EDGE_MEDIAN), _RL.TYPE_UNKNOWN))
    else:
        kind = (
            _RL.TYPE_SOLID_DOUBLE_YELLOW
            if (road.n_fwd + road.n_bwd > 2 or rng.random() < 0.5)
            else _RL.TYPE_SOLID_SINGLE_YELLOW
        )
        cid = mb.add_line(road.ref, kind)
        fwd_lines.append((cid, kind))
        bwd_lines.append((cid, kind))
    for k in range(1, road.n_fwd):
        fwd_lines.append(
            (mb.add_line(offset(road.ref, -(med + k * w)), _RL.TYPE_BROKEN_SINGLE_WHITE), _RL.TYPE_BROKEN_SINGLE_WHITE)
        )
    for k in range(1, road.n_bwd):
        bwd_lines.append(
            (
                mb.add_line(offset(road.ref, med + k * w)[::-1], _RL.TYPE_BROKEN_SINGLE_WHITE),
                _RL.TYPE_BROKEN_SINGLE_WHITE,
            )
        )
    outer: Dict[bool, Tuple[int, int]] = {}
    for forward, n in ((True, road.n_fwd), (False, road.n_bwd)):
        sign = -1.0 if forward else 1.0
        if st.strip > 0:  # solid white line at the lane edge, kerb beyond the parking strip
            line = offset(road.ref, sign * (med + n * w))
            outer[forward] = (
                mb.add_line(line if forward else line[::-1], _RL.TYPE_SOLID_SINGLE_WHITE),
                _RL.TYPE_SOLID_SINGLE_WHITE,
            )
        kerb = offset(road.ref, sign * road.half_width(forward))
        eid = mb.add_edge(kerb if forward else kerb[::-1], _RE.TYPE_ROAD_EDGE_BOUNDARY)
        if forward:
            road.right_kerb = kerb
        else:
            road.left_kerb = kerb
        if st.strip == 0:
            outer[forward] = (eid, _RL.TYPE_UNKNOWN)
        sidewalks.append(offset(road.ref, sign * (road.half_width(forward) + 2.0)))

    n_pts = len(road.ref)
    pieces = _cut_pieces(n_pts, rng)
    for forward, n, lines in ((True, road.n_fwd, fwd_lines), (False, road.n_bwd, bwd_lines)):
        per_lane: List[List[Lane]] = []
        for k in range(n):
            path = road.lane_path(forward, k)
            chain: List[Lane] = []
            for a, b in pieces:
                lane = Lane(mb.new_id(), path[a : b + 1].copy(), st.limit_mph)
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
    """Nodes per row and column of the grid: (2, 1), (3, 1), (2, 2) or (3, 2)."""
    options = [(2, 1), (3, 1), (2, 2), (3, 2)]
    return options[int(rng.choice(len(options), p=[0.3, 0.15, 0.4, 0.15]))]


_Edge = Tuple[int, int, Street, bool]  # node a, node b, street, canonical direction a -> b
_Stub = Tuple[int, np.ndarray, Street, bool]  # node, outward unit vector (2,), street, outward = canonical
_Arm = Tuple[int, bool, float]  # road index, the road starts at this node, angle out of the node (rad)


@dataclass
class _Skeleton:
    """The network before its roads are laid: node positions (n, 2), edges, stubs and each node's mouth radius (n,)."""

    nodes: np.ndarray
    edges: List[_Edge]
    stubs: List[_Stub]
    mouth: np.ndarray


@dataclass
class _Control:
    """What the intersections add to the lane graph: connector lanes and the signals' columns."""

    connectors: Dict[int, np.ndarray] = field(default_factory=dict)
    signal_lanes: List[Tuple[int, int, np.ndarray]] = field(default_factory=list)
    signal_timing: List[Tuple[float, float, float]] = field(default_factory=list)
    signal_node_of_lane: List[int] = field(default_factory=list)


def build_city(rng: np.random.Generator) -> City:
    """A random road network with its map features (local frame, metres); see :mod:`.city`."""
    mb = MapBuilder(rng)
    skeleton = _skeleton(rng)
    roads, sidewalks, node_arms = _lay_roads(mb, skeleton, rng)
    road_lanes, index_of, entries = _routing_lanes(roads)
    control = _Control()
    coordinated = rng.random() < 0.6
    for arm_list in node_arms:
        _build_intersection(mb, rng, roads, road_lanes, index_of, arm_list, control, coordinated)

    # Lane-graph columns of the signals, per road lane arriving at a signalised node.
    col_of_conn = {lane_id: c for c, (lane_id, _, _) in enumerate(control.signal_lanes)}
    for rl in road_lanes:
        if rl.stop[0] == 1:
            rl.stop = (1, col_of_conn[rl.exits[0][0]])

    turn_of = {
        cid: float(wrap_angle(math.atan2(*(c[-1] - c[-2])[::-1]) - math.atan2(*(c[1] - c[0])[::-1])))
        for cid, c in control.connectors.items()
    }
    city = City(
        mb,
        roads,
        road_lanes,
        control.connectors,
        turn_of,
        control.signal_lanes,
        control.signal_timing,
        control.signal_node_of_lane,
        entries,
        [],
        sidewalks,
        [],
        skeleton.nodes,
    )
    _add_parking(city, rng)
    for road in roads:
        if road.end_node >= 0 and rng.random() < 0.2:
            total = arclength(road.ref)[-1]
            mb.add_speed_bump(_as_simple_road(road), float(rng.uniform(0.3, 0.7)) * total, 1.5)
    return city


def _skeleton(rng: np.random.Generator) -> _Skeleton:
    """Nodes on a jittered grid (centred), streets per row / column (one major row), edges between neighbours, stubs
    at the border; some stubs and at most one internal edge are dropped (T-junctions) while every node keeps >= 3 arms
    and the grid stays connected; mouth radius per node = its widest arm's half width + 5-8 m."""
    nx, ny = _grid(rng)
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(80.0, 135.0, size=nx - 1))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(70.0, 115.0, size=ny - 1))])
    nodes = np.array([[x, y] for y in ys for x in xs]) + rng.uniform(-3.0, 3.0, size=(nx * ny, 2))
    nodes -= nodes.mean(axis=0)
    node_id = {(i, j): j * nx + i for j in range(ny) for i in range(nx)}
    major_row = int(rng.integers(ny))
    rows = [_street(rng, j == major_row) for j in range(ny)]
    cols = [_street(rng, rng.random() < 0.3) for _ in range(nx)]

    edges: List[_Edge] = []
    for j in range(ny):
        for i in range(nx - 1):
            edges.append((node_id[i, j], node_id[i + 1, j], rows[j], True))
    for i in range(nx):
        for j in range(ny - 1):
            edges.append((node_id[i, j], node_id[i, j + 1], cols[i], True))
    stubs: List[_Stub] = []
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

    half = np.zeros(len(nodes))
    for a, b, street, _ in edges:
        hw = street.median + max(street.n_pos, street.n_neg) * street.width + street.strip
        half[a], half[b] = max(half[a], hw), max(half[b], hw)
    for nid, _, street, _ in keep_stub:
        half[nid] = max(half[nid], street.median + max(street.n_pos, street.n_neg) * street.width + street.strip)
    mouth = half + rng.uniform(5.0, 8.0, size=len(nodes))
    return _Skeleton(nodes, edges, keep_stub, mouth)


def _straight(p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """Points (P, 2) from p0 to p1 at a uniform spacing <= 0.5 m."""
    n = max(2, int(math.ceil(np.linalg.norm(p1 - p0) / 0.5 - 1e-9)) + 1)
    t = np.linspace(0.0, 1.0, n)[:, None]
    return p0 + t * (p1 - p0)


def _lay_roads(
    mb: MapBuilder, sk: _Skeleton, rng: np.random.Generator
) -> Tuple[List[CityRoad], List[np.ndarray], List[List[_Arm]]]:
    """A straight road from mouth to mouth per edge and one of 45-85 m per stub, with their map features.

    Returns the roads (edges first, then stubs), the sidewalks and, per node, its arms.
    """
    nodes, mouth = sk.nodes, sk.mouth
    roads: List[CityRoad] = []
    sidewalks: List[np.ndarray] = []
    node_arms: List[List[_Arm]] = [[] for _ in nodes]
    for a, b, street, _canon in sk.edges:
        u = nodes[b] - nodes[a]
        u /= np.linalg.norm(u)
        ref = _straight(nodes[a] + u * mouth[a], nodes[b] - u * mouth[b])
        road = CityRoad(ref, street, street.n_pos, street.n_neg, a, b)
        _add_road(mb, road, rng, sidewalks)
        roads.append(road)
        ang = math.atan2(u[1], u[0])
        node_arms[a].append((len(roads) - 1, True, ang))
        node_arms[b].append((len(roads) - 1, False, ang + math.pi))
    for nid, u, street, canon in sk.stubs:
        length = float(rng.uniform(45.0, 85.0))
        ref = _straight(nodes[nid] + u * mouth[nid], nodes[nid] + u * (mouth[nid] + length))
        n_f, n_b = (street.n_pos, street.n_neg) if canon else (street.n_neg, street.n_pos)
        road = CityRoad(ref, street, n_f, n_b, nid, -1)
        _add_road(mb, road, rng, sidewalks)
        roads.append(road)
        node_arms[nid].append((len(roads) - 1, True, math.atan2(u[1], u[0])))
    return roads, sidewalks, node_arms


def _routing_lanes(roads: Sequence[CityRoad]) -> Tuple[List[RoadLane], Dict[Tuple[int, bool, int], int], List[int]]:
    """One routing unit per lane of every road; ``index_of[road, forward, k]`` -> its index; the indices of the lanes
    that enter the map from a stub."""
    road_lanes: List[RoadLane] = []
    index_of: Dict[Tuple[int, bool, int], int] = {}
    entries: List[int] = []
    for r_i, road in enumerate(roads):
        for forward, n in ((True, road.n_fwd), (False, road.n_bwd)):
            for k in range(n):
                rl = RoadLane(r_i, forward, k, road.lane_path(forward, k))
                rl.leaves_map = forward and road.end_node < 0
                index_of[r_i, forward, k] = len(road_lanes)
                if road.end_node < 0 and not forward:
                    entries.append(len(road_lanes))
                road_lanes.append(rl)
    return road_lanes, index_of, entries


def _build_intersection(
    mb: MapBuilder,
    rng: np.random.Generator,
    roads: Sequence[CityRoad],
    road_lanes: List[RoadLane],
    index_of: Dict[Tuple[int, bool, int], int],
    arm_list: Sequence[_Arm],
    control: _Control,
    coordinated: bool,
) -> None:
    """One node: its control (signal 60 %, stop 25 %, none 15 %; a T-junction is never uncontrolled), connector lanes
    from every arriving lane to the other arms, stop signs, crosswalks at the mouths and corner kerbs.

    A signal's timing: rows (group 0, where the major street runs) get the longer green; with ``coordinated`` every
    light runs the first one's plan (a green wave). Stop control is all-way at 40 % of the nodes and where every arm is
    equally wide, else two-way (the widest streets have priority).
    """
    kind = str(rng.choice(["signal", "stop", "none"], p=[0.6, 0.25, 0.15]))
    if len(arm_list) == 3 and kind == "none":
        kind = "stop"
    sig_node = len(control.signal_timing)
    if kind == "signal":
        timing = (float(rng.uniform(25, 45)), float(rng.uniform(10, 20)), float(rng.uniform(0, 80)))
        if coordinated and control.signal_timing:
            timing = control.signal_timing[0]
        control.signal_timing.append(timing)
    widest = max((roads[r].n_fwd + roads[r].n_bwd) for r, _, _ in arm_list)
    all_way = rng.random() < 0.4 or all((roads[r].n_fwd + roads[r].n_bwd) == widest for r, _, _ in arm_list)
    for r_a, starts_a, ang_a in arm_list:
        ra = roads[r_a]
        in_fwd = not starts_a  # lanes arriving at this node
        n_in = ra.n_fwd if in_fwd else ra.n_bwd
        approach = _connect_arm(
            mb, roads, road_lanes, index_of, arm_list, (r_a, starts_a, ang_a), kind, sig_node, control
        )
        minor = all_way or (ra.n_fwd + ra.n_bwd) < widest
        if kind == "stop" and not minor:  # two-way stop: the wider street has priority
            for i in range(n_in):
                road_lanes[index_of[r_a, in_fwd, i]].stop = (0, -1)
        if kind == "stop" and approach and minor:
            kerb = ra.right_kerb[-1] if in_fwd else ra.left_kerb[0]
            mb.stop_signs.append((mb.new_id(), sorted(set(approach)), kerb.copy()))
        # Crosswalk at this mouth.
        if rng.random() < (0.7 if kind == "signal" else 0.35):
            depth = float(rng.uniform(3.0, 4.5))
            total = arclength(ra.ref)[-1]
            s0 = 0.8 if starts_a else total - 0.8 - depth
            mb.add_crosswalk(_as_simple_road(ra), s0, depth)
    _corner_kerbs(mb, roads, arm_list)


def _connect_arm(
    mb: MapBuilder,
    roads: Sequence[CityRoad],
    road_lanes: List[RoadLane],
    index_of: Dict[Tuple[int, bool, int], int],
    arm_list: Sequence[_Arm],
    arm: _Arm,
    kind: str,
    sig_node: int,
    control: _Control,
) -> List[int]:
    """Connector lanes from the lanes of ``arm`` arriving at the node to the other arms: every lane straight on, the
    leftmost turns left, the rightmost right. Marks the arriving routing lanes' control (``kind``) and, at a signal,
    adds one signal column per connector. Returns the ids of the arriving lane pieces (one per connector)."""
    r_a, starts_a, ang_a = arm
    ra = roads[r_a]
    in_fwd = not starts_a
    n_in = ra.n_fwd if in_fwd else ra.n_bwd
    in_heading = ang_a + math.pi
    approach = []
    for r_b, starts_b, ang_b in arm_list:
        if r_b == r_a:
            continue
        rb = roads[r_b]
        out_fwd = starts_b
        n_out = rb.n_fwd if out_fwd else rb.n_bwd
        turn = float(wrap_angle(ang_b - in_heading))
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
            curve = resample(hermite(lin.pts[-1], in_heading, lout.pts[0], ang_b, tangent_scale=0.55))
            conn = Lane(mb.new_id(), curve, ra.street.limit_mph)
            mb.lanes[conn.id] = conn
            conn.entry.append(lin.id)
            conn.exit.append(lout.id)
            lin.exit.append(conn.id)
            lout.entry.append(conn.id)
            control.connectors[conn.id] = curve
            road_lanes[src].exits.append((conn.id, dst))
            approach.append(lin.id)
            if kind == "signal":
                group = int(round((ang_a % np.pi) / (np.pi / 2))) % 2
                road_lanes[src].stop = (1, -1)
                control.signal_lanes.append((conn.id, group, lin.pts[-1]))
                control.signal_node_of_lane.append(sig_node)
            elif kind == "stop":
                road_lanes[src].stop = (2, -1)
    return approach


def _corner_kerbs(mb: MapBuilder, roads: Sequence[CityRoad], arm_list: Sequence[_Arm]) -> None:
    """Road edges between consecutive arms (counter-clockwise): a curve, or a straight kerb across a T's far side."""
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
            mb.add_edge(hermite(p0, ang_a + np.pi, p1, ang_b, tangent_scale=0.6), _RE.TYPE_ROAD_EDGE_BOUNDARY)


def _as_simple_road(road: CityRoad) -> Road:
    """The base generator's road view (crosswalk / speed-bump helpers), kerb to kerb."""
    st = road.street
    extra = st.strip / st.width
    return Road(road.ref, st.width, road.n_fwd + extra, road.n_bwd + extra, st.median)  # type: ignore[arg-type]


def _add_parking(city: City, rng: np.random.Generator) -> None:
    """Parking lots behind the kerb (outline, driveway, stalls) and kerb-side parking slots."""
    mb = city.map
    lane_pts = np.concatenate([lane.pts for lane in mb.lanes.values()])
    n_lots = int(rng.integers(0, 4))
    lots: List[Tuple[np.ndarray, float]] = []
    roads = [r for r in city.roads if r.end_node >= 0 and arclength(r.ref)[-1] > 45.0] or city.roads
    for _ in range(n_lots):
        road = roads[int(rng.integers(len(roads)))]
        forward = bool(rng.random() < 0.5)  # side of the road (right of ref if forward)
        total = arclength(road.ref)[-1]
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
        corners = [
            base + nrm * setback,
            base + u * length + nrm * setback,
            base + u * length + nrm * (setback + depth),
            base + nrm * (setback + depth),
        ]
        grid = np.array(
            [c0 + t * (c1 - c0) for c0, c1 in zip(corners, corners[1:] + corners[:1]) for t in np.linspace(0, 1, 12)]
        )
        d = np.min(np.linalg.norm(grid[:, None, :] - lane_pts[None, ::4, :], axis=2), axis=1)
        centre = base + u * (length / 2) + nrm * (setback + depth / 2)
        radius = 0.5 * math.hypot(length, depth)
        if d.min() < 6.0 or any(np.linalg.norm(centre - c) < radius + r + 2.0 for c, r in lots):
            continue
        lots.append((centre, radius))
        # Outline with a 7 m gap for the driveway in the middle of the road-side edge.
        gap_c = base + u * (length / 2) + nrm * setback
        outline = [gap_c + u * 3.5, corners[1], corners[2], corners[3], corners[0], gap_c - u * 3.5]
        mb.add_edge(
            np.concatenate([resample(np.stack([p, q])) for p, q in zip(outline, outline[1:])]),
            _RE.TYPE_ROAD_EDGE_BOUNDARY,
        )
        kerb_c = base + u * (length / 2) + nrm * road.half_width(forward)
        mb.driveways.append(
            (mb.new_id(), np.stack([kerb_c - u * 3.5, gap_c - u * 3.5, gap_c + u * 3.5, kerb_c + u * 3.5]))
        )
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
        city.lot_paths.append(resample(np.stack(aisle)))
        if rng.random() < 0.3:
            mid = base + u * (length * 0.3) + nrm * (setback + depth / 2)
            mb.speed_bumps.append(
                (
                    mb.new_id(),
                    np.stack([mid - nrm * 3.0, mid - nrm * 3.0 + u * 1.2, mid + nrm * 3.0 + u * 1.2, mid + nrm * 3.0]),
                )
            )
    # Kerb-side parking strips.
    for road in city.roads:
        if road.street.strip <= 0:
            continue
        total = arclength(road.ref)[-1]
        u = road.ref[-1] - road.ref[0]
        u /= np.linalg.norm(u)
        for forward in (True, False):
            off = road.half_width(forward) - 0.3 - road.street.strip / 2
            sign = -1.0 if forward else 1.0
            nrm = np.array([-u[1], u[0]]) * sign
            h = math.atan2(u[1], u[0]) + (0.0 if forward else math.pi)
            for along in np.arange(10.0, total - 10.0, 6.5):
                city.stalls.append((road.ref[0] + u * along + nrm * off, h))
