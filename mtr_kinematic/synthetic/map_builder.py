"""The map model shared by both presets: lanes (:class:`Lane`), two-way roads (:class:`Road`) and the
:class:`MapBuilder` that collects map features with WOMD-style ids (local frame, metres).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import numpy as np
from waymo_open_dataset.protos import map_pb2

from .constants import LANE_SURFACE
from .geometry import arclength, offset, resample, smoothstep

_RL = map_pb2.RoadLine
_RE = map_pb2.RoadEdge


@dataclass
class Lane:
    """A lane centre (WOMD ``LaneCenter``): points (P, 2) at <= 0.5 m, speed limit, type, the ids of its entry and
    exit lanes, neighbours ``(id, self start, self end, neighbour start, neighbour end)`` and boundaries ``(start, end,
    feature id, boundary type)`` by point index."""

    id: int
    pts: np.ndarray  # (P, 2) resampled at <= 0.5 m
    speed_limit_mph: float
    lane_type: int = LANE_SURFACE
    entry: List[int] = field(default_factory=list)
    exit: List[int] = field(default_factory=list)
    left_neighbors: List[Tuple[int, int, int, int, int]] = field(default_factory=list)  # id, s0, s1, n0, n1
    right_neighbors: List[Tuple[int, int, int, int, int]] = field(default_factory=list)
    left_boundaries: List[Tuple[int, int, int, int]] = field(default_factory=list)  # start, end, feature, type
    right_boundaries: List[Tuple[int, int, int, int]] = field(default_factory=list)


@dataclass
class Road:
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
        p = offset(self.ref, self.lane_offset(forward, k))
        return p if forward else p[::-1]

    def change_path(self, forward: bool, k0: int, k1: int, s_start: float, length: float) -> np.ndarray:
        """Path that starts in lane k0 and moves to lane k1 between s_start and s_start + length."""
        ref = self.ref if forward else self.ref[::-1]
        s = arclength(ref)
        d0 = self.median + (k0 + 0.5) * self.width
        d1 = self.median + (k1 + 0.5) * self.width
        d = d0 + (d1 - d0) * smoothstep((s - s_start) / max(length, 1e-3))
        return offset(ref, -d)  # travel direction: lanes are to the right


class MapBuilder:
    """Accumulates map features and converts them to protos."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self._next_id = int(rng.integers(1, 400))
        self.lanes: Dict[int, Lane] = {}
        self.lines: List[Tuple[int, int, np.ndarray]] = []  # id, type, pts
        self.edges: List[Tuple[int, int, np.ndarray]] = []
        self.crosswalks: List[Tuple[int, np.ndarray]] = []
        self.speed_bumps: List[Tuple[int, np.ndarray]] = []
        self.driveways: List[Tuple[int, np.ndarray]] = []  # polygons (WOMD >= v1.2; preprocessing drops them)
        self.stop_signs: List[Tuple[int, List[int], np.ndarray]] = []
        self.sidewalks: List[np.ndarray] = []  # pedestrian paths (not map features in WOMD)
        self.crossings: List[np.ndarray] = []  # crosswalk centre lines, kerb to kerb

    def new_id(self) -> int:
        """The next feature id (increasing by 1-3, drawn from ``rng``)."""
        self._next_id += int(self.rng.integers(1, 4))
        return self._next_id

    def add_lane(self, pts: np.ndarray, speed_limit_mph: float, lane_type: int = LANE_SURFACE) -> Lane:
        """A new lane along ``pts`` (resampled); returns it."""
        lane = Lane(self.new_id(), resample(pts), speed_limit_mph, lane_type)
        self.lanes[lane.id] = lane
        return lane

    def add_line(self, pts: np.ndarray, kind: int) -> int:
        """A road line of ``RoadLine`` type ``kind`` along ``pts`` (resampled); returns its id."""
        fid = self.new_id()
        self.lines.append((fid, kind, resample(pts)))
        return fid

    def add_edge(self, pts: np.ndarray, kind: int) -> int:
        """A road edge of ``RoadEdge`` type ``kind`` along ``pts`` (resampled); returns its id."""
        fid = self.new_id()
        self.edges.append((fid, kind, resample(pts)))
        return fid

    def add_road(
        self,
        road: Road,
        speed_limit_mph: float,
        lane_type: int = LANE_SURFACE,
        divider_type: int = _RL.TYPE_SOLID_DOUBLE_YELLOW,
    ) -> None:
        """Adds the road's lanes, lane lines, centre line / median and edges."""
        w, med = road.width, road.median
        fwd_lines: List[int] = []  # line left of fwd lane k (k=0: centre line / median edge)
        bwd_lines: List[int] = []
        if med > 0:
            fwd_lines.append(self.add_edge(offset(road.ref, -med), _RE.TYPE_ROAD_EDGE_MEDIAN))
            bwd_lines.append(self.add_edge(offset(road.ref, med)[::-1], _RE.TYPE_ROAD_EDGE_MEDIAN))
            centre_type = _RL.TYPE_UNKNOWN
        else:
            cid = self.add_line(road.ref, divider_type)
            fwd_lines.append(cid)
            bwd_lines.append(cid)
            centre_type = divider_type
        for k in range(1, road.n_fwd):
            fwd_lines.append(self.add_line(offset(road.ref, -(med + k * w)), _RL.TYPE_BROKEN_SINGLE_WHITE))
        for k in range(1, road.n_bwd):
            bwd_lines.append(self.add_line(offset(road.ref, med + k * w)[::-1], _RL.TYPE_BROKEN_SINGLE_WHITE))
        shoulder = 0.3
        road.right_edge = offset(road.ref, -(med + road.n_fwd * w + shoulder))
        road.left_edge = offset(road.ref, med + road.n_bwd * w + shoulder)
        r_edge = self.add_edge(road.right_edge, _RE.TYPE_ROAD_EDGE_BOUNDARY)
        l_edge = self.add_edge(road.left_edge[::-1], _RE.TYPE_ROAD_EDGE_BOUNDARY)
        self.sidewalks.append(offset(road.ref, -(med + road.n_fwd * w + 2.2)))
        self.sidewalks.append(offset(road.ref, med + road.n_bwd * w + 2.2))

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

    def add_crosswalk(self, road: Road, s0: float, depth: float) -> None:
        """Crosswalk polygon across ``road`` between arc lengths s0 and s0 + depth (kerb to kerb + 0.5 m)."""
        s = arclength(road.ref)
        i0, i1 = np.searchsorted(s, [s0, s0 + depth])
        i1 = min(i1, len(s) - 1)
        half_r = road.median + road.n_fwd * road.width + 0.8
        half_l = road.median + road.n_bwd * road.width + 0.8
        a = offset(road.ref, -half_r)
        b = offset(road.ref, half_l)
        poly = np.stack([a[i0], a[i1], b[i1], b[i0]])
        self.crosswalks.append((self.new_id(), poly))
        mid = (i0 + i1) // 2
        self.crossings.append(np.stack([offset(road.ref, -(half_r + 1.4))[mid], offset(road.ref, half_l + 1.4)[mid]]))

    def add_speed_bump(self, road: Road, s0: float, depth: float) -> None:
        """Speed-bump polygon across ``road``'s lanes between arc lengths s0 and s0 + depth."""
        s = arclength(road.ref)
        i0, i1 = np.searchsorted(s, [s0, s0 + depth])
        i1 = min(i1, len(s) - 1)
        a = offset(road.ref, -(road.median + road.n_fwd * road.width))
        b = offset(road.ref, road.median + road.n_bwd * road.width)
        self.speed_bumps.append((self.new_id(), np.stack([a[i0], a[i1], b[i1], b[i0]])))
