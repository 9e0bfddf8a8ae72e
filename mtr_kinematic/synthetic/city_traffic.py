"""Vehicles and cyclists of the ``"womd"`` preset: random routes over the city's lane graph and a
path-following IDM simulation (car following, signals, stop signs, curve speeds, lateral wander).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Optional, Tuple

import numpy as np
from waymo_open_dataset.protos import map_pb2

from .agents import cyclist_dims, vehicle_dims
from .city_network import City
from .constants import CYCLIST, DT, LATERAL_ACCEL, MAX_ACCEL, MAX_DECEL, NUM_STEPS, VEHICLE
from .geometry import (
    PathTable,
    arclength,
    extend_back,
    extend_forward,
    offset,
    resample,
    smoothstep,
    stack_paths,
    wrap_angle,
)
from .realism import MotionRealism
from .signals import two_phase_states

_SIG = map_pb2.TrafficSignalLaneState


@dataclass
class CityPlan:
    """What :func:`simulate_traffic` drives: the route's path (P, 2) extended 150 m before and 200 m after the mapped
    part, the start arc length, the mapped interval of arc length (states outside it are invalid), the stop lines,
    type, box, base speed (m/s) and route label."""

    path: np.ndarray  # (P, 2), uniform spacing
    s0: float
    s_map: Tuple[float, float]  # mapped interval of the path (valid states)
    stops: List[Tuple[float, int, int]]  # (s of stop line, control 1 signal / 2 stop, signal column)
    kind: int
    dims: Tuple[float, float, float]
    base_speed: float
    info: str


def _route(
    city: City,
    rng: np.random.Generator,
    start: int,
    need: float,
    lane_change_prob: float,
    kind: int,
    straight_weight: float = 8.0,
) -> Tuple[List[np.ndarray], List[Tuple[float, int, int]], str, bool]:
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
            other = city.road_lanes[
                [
                    i
                    for i, x in enumerate(city.road_lanes)
                    if x.road == rl.road and x.forward == rl.forward and x.k == k1
                ][0]
            ]
            s = arclength(pts)
            span = float(min(rng.uniform(25.0, 45.0), 0.6 * s[-1]))
            start_s = float(rng.uniform(0.1, 0.9) * max(s[-1] - span - 10.0, 0.0))
            w = smoothstep((s - start_s) / span)[:, None]
            pts = (1.0 - w) * pts + w * other.pts
            rl = other
            info = "lane_change"
        if kind == CYCLIST:
            pts = offset(pts, -(road.street.width / 2 - 0.8))
        parts.append(pts if not parts else pts[1:])
        s_total += arclength(pts)[-1]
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
            conn = offset(conn, -(road.street.width / 2 - 0.8))
        parts.append(conn[1:])
        s_total += arclength(conn)[-1]
        cur = nxt
        if s_total >= need:
            rl2 = city.road_lanes[cur]
            tail = rl2.pts if kind != CYCLIST else offset(rl2.pts, -(city.roads[rl2.road].street.width / 2 - 0.8))
            parts.append(tail[1:])
            return parts, stops, info, True


def plan_moving(
    city: City,
    rng: np.random.Generator,
    n: int,
    kind: int,
    realism: MotionRealism,
    starts: List[np.ndarray],
    sdc: bool = False,
) -> List[CityPlan]:
    """Up to ``n`` vehicles or cyclists (``kind``) on random routes, each starting >= half its length + 5.5 m from
    every earlier start in ``starts`` (appended to).

    Vehicles want 60-130 % of the limit of the road they start on (spread by ``speed_variability``), cyclists 3-7 m/s;
    30 % of the non-SDC agents enter from a stub later (they start before the mapped part). ``sdc``: one vehicle that
    starts in the first half of its first lane with enough mapped route ahead for 9 s at 1.35 x its base speed + 10 m.
    """
    plans: List[CityPlan] = []
    n_rl = len(city.road_lanes)
    attempts = 0
    while len(plans) < n and attempts < (80 if sdc else 6 * n + 10):
        attempts += 1
        dims = vehicle_dims(rng) if kind == VEHICLE else cyclist_dims(rng)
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
        s_map_end = float(arclength(path)[-1])
        first_len = float(arclength(parts[0])[-1])
        back = 150.0
        path = extend_back(path, back)
        path = extend_forward(path, 200.0)
        path = resample(path)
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
        plans.append(CityPlan(path, s0, s_map, [(back + s, c, col) for s, c, col in stops], kind, dims, v_base, info))
    return plans


def signal_states(city: City) -> Optional[np.ndarray]:
    """(91, L) TrafficSignalLaneState values of every signal lane (two-phase cycle per node)."""
    if not city.signal_lanes:
        return None
    return two_phase_states(
        [city.signal_timing[node] for node in city.signal_node_of_lane], [group for _, group, _ in city.signal_lanes]
    )


def _path_table(plans: List[CityPlan]) -> PathTable:
    """The :class:`PathTable` of ``plans``: ``v_allow`` from braking at 2 m/s^2 to the curve speeds ahead (lateral
    acceleration ``LATERAL_ACCEL`` at the curvature, taken as the largest within 2 points)."""
    n = len(plans)
    paths, plen = stack_paths([p.path for p in plans])
    p_max = paths.shape[1]
    spacing = np.linalg.norm(paths[:, 1] - paths[:, 0], axis=1)
    hdg = np.arctan2(np.gradient(paths[..., 1], axis=1), np.gradient(paths[..., 0], axis=1))
    dh = np.abs(wrap_angle(np.diff(hdg, axis=1)))
    kappa = np.concatenate([dh / spacing[:, None], np.zeros((n, 1))], axis=1)
    kappa = np.maximum.reduce([kappa, np.roll(kappa, 2, axis=1), np.roll(kappa, -2, axis=1)])
    s_path = spacing[:, None] * np.arange(p_max)[None, :]
    v_curve = np.sqrt(LATERAL_ACCEL / np.maximum(kappa, 1e-4))
    c2 = v_curve**2 + 4.0 * s_path
    v_allow = np.sqrt(np.maximum(np.minimum.accumulate(c2[:, ::-1], axis=1)[:, ::-1] - 4.0 * s_path, 0.0))
    return PathTable(paths, plen, s_path, hdg, spacing, v_allow)


@dataclass
class _Drivers:
    """Per-agent driver parameters (N,): IDM's ``a_max``, ``b_comf`` (m/s^2) and ``headway`` (s), box ``length`` (m),
    the desired speed ``v_des`` (N, 91) m/s and the lateral wander's wave numbers, phases (N, 3) and amplitude (N,)."""

    length: np.ndarray
    a_max: np.ndarray
    b_comf: np.ndarray
    headway: np.ndarray
    v_des: np.ndarray
    wave_k: np.ndarray
    wave_phase: np.ndarray
    wave_amp: np.ndarray
    jam: float = 2.0


def _drivers(plans: List[CityPlan], rng: np.random.Generator, realism: MotionRealism) -> _Drivers:
    """Driver parameters spread log-normally (scaled by ``speed_variability``, at most 2); the desired speed drifts
    around the base speed as an OU process (std 8 % x variability, tau 4 s); the lateral wander is a smooth function
    of arc length: three sinusoids of wavelength 40-160 m (cyclists 1.5 x)."""
    n = len(plans)
    var = realism.speed_variability
    is_cyc = np.array([p.kind == CYCLIST for p in plans])
    length = np.array([p.dims[0] for p in plans])
    a_max = np.where(is_cyc, 1.0, 2.6) * np.exp(rng.normal(0.0, 0.2 * min(var, 2.0), size=n))
    b_comf = np.where(is_cyc, 1.5, 2.8) * np.exp(rng.normal(0.0, 0.15 * min(var, 2.0), size=n))
    headway = 1.4 * np.exp(rng.normal(0.0, 0.2 * min(var, 2.0), size=n))
    base = np.array([p.base_speed for p in plans])
    ou = np.zeros((n, NUM_STEPS))
    eps = rng.normal(0.0, 1.0, size=(n, NUM_STEPS))
    phi = math.exp(-DT / 4.0)
    ou[:, 0] = eps[:, 0]
    for t in range(1, NUM_STEPS):
        ou[:, t] = phi * ou[:, t - 1] + math.sqrt(1 - phi * phi) * eps[:, t]
    v_des = base[:, None] * np.maximum(0.3, 1.0 + 0.08 * var * ou)
    wave_k = 2.0 * np.pi / rng.uniform(40.0, 160.0, size=(n, 3))
    wave_phase = rng.uniform(0.0, 2.0 * np.pi, size=(n, 3))
    wave_amp = realism.lateral_wander_m * math.sqrt(2.0 / 3.0) * np.where(is_cyc, 1.5, 1.0)
    return _Drivers(length, a_max, b_comf, headway, v_des, wave_k, wave_phase, wave_amp)


def simulate_traffic(
    plans: List[CityPlan], signals: Optional[np.ndarray], rng: np.random.Generator, realism: MotionRealism
) -> Tuple[np.ndarray, np.ndarray]:
    """Path-following IDM traffic of all plans together, 91 steps of ``DT``.

    Each step: the leader of every agent (:func:`_leaders`), the next uncleared stop line as a standing obstacle when
    its signal is not green or its stop sign not yet served (:class:`_StopLines`), then IDM's acceleration towards
    ``min(desired speed, curve speed)``, clipped to [-MAX_DECEL, MAX_ACCEL]. Positions follow the path plus the
    lateral wander (:func:`_states_on_paths`).

    Returns:
        true states (N, 91, 5) = x, y, heading, vx, vy (local frame) and the arc length along each path s (N, 91).
    """
    n = len(plans)
    if n == 0:
        return np.zeros((0, NUM_STEPS, 5)), np.zeros((0, NUM_STEPS))
    pt = _path_table(plans)
    dr = _drivers(plans, rng, realism)
    stops = _StopLines(plans)
    rows = np.arange(n)
    length, a_max, b_comf, headway, jam = dr.length, dr.a_max, dr.b_comf, dr.headway, dr.jam

    base = np.array([p.base_speed for p in plans])
    s = np.array([p.s0 for p in plans])
    v = base * rng.uniform(0.6, 1.05, size=n) * (rng.random(n) < 0.9)
    s_out = np.zeros((n, NUM_STEPS))
    for t in range(NUM_STEPS):
        fi = np.clip(s / pt.spacing, 0, pt.plen - 1.001)
        i0 = fi.astype(np.int64)
        gap, v_lead = _leaders(pt, fi, i0, v, length)
        gap, v_lead = stops.obstacles(t, s, v, length, signals, gap, v_lead)
        gap = np.maximum(gap, 0.05)
        v0 = np.maximum(np.minimum(dr.v_des[:, t], pt.v_allow[rows, i0]), 0.5)
        if t == 0:  # start consistent with the scene: able to follow, and to stop comfortably behind slow leaders
            room = np.maximum(0.0, gap - jam)
            v_safe = np.sqrt(np.where(np.isfinite(gap), v_lead**2 + 2.0 * b_comf * room, np.inf))
            v = np.minimum.reduce([v, pt.v_allow[rows, i0], room / headway, v_safe])
        s_star = jam + np.maximum(0.0, v * headway + v * (v - v_lead) / (2.0 * np.sqrt(a_max * b_comf)))
        acc = a_max * (1.0 - (v / v0) ** 4 - np.where(np.isfinite(gap), (s_star / gap) ** 2, 0.0))
        acc = np.clip(acc, -MAX_DECEL, MAX_ACCEL)
        s_out[:, t] = s
        v_new = np.maximum(v + acc * DT, 0.0)
        s = s + 0.5 * (v + v_new) * DT
        v = v_new
    return _states_on_paths(pt, dr, s_out), s_out


def _leaders(
    pt: PathTable, fi: np.ndarray, i0: np.ndarray, v: np.ndarray, length: np.ndarray
) -> Tuple[np.ndarray, np.ndarray]:
    """Bumper gap (N,) m to each agent's leader and the leader's speed (N,) (inf and 0 without one).

    A leader is an agent ahead within 60 m whose position lies within 1.7 m of my path at its distance along it and
    that drives the same way (heading within 60 degrees of my path's there). ``fi`` (N,) is each agent's fractional
    path index, ``i0`` its integer part.
    """
    paths, hdg, spacing = pt.paths, pt.hdg, pt.spacing
    p_max = paths.shape[1]
    rows = np.arange(len(v))
    x = paths[rows, i0, 0] + (fi - i0) * (paths[rows, i0 + 1, 0] - paths[rows, i0, 0])
    y = paths[rows, i0, 1] + (fi - i0) * (paths[rows, i0 + 1, 1] - paths[rows, i0, 1])
    h = hdg[rows, i0]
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
    return gap, v_lead


class _StopLines:
    """Every agent's stop lines in route order, (N, K + 1) arrays (a last column at infinity), and the controller's
    state at them: which one is next (``ptr``), time waited at a stop sign, whether the next light's amber was seen."""

    def __init__(self, plans: List[CityPlan]) -> None:
        n = len(plans)
        self.k_max = max(1, max(len(p.stops) for p in plans))
        self.stop_s = np.full((n, self.k_max + 1), np.inf)
        self.stop_c = np.zeros((n, self.k_max + 1), dtype=np.int64)
        self.stop_col = np.zeros((n, self.k_max + 1), dtype=np.int64)
        for i, p in enumerate(plans):
            for k, (ss, c, col) in enumerate(p.stops):
                self.stop_s[i, k], self.stop_c[i, k], self.stop_col[i, k] = ss, c, col
        self.ptr = np.zeros(n, dtype=np.int64)
        self.waited = np.zeros(n)
        self.amber_seen = np.zeros(n, dtype=bool)  # saw the amber of its next light (and decided to stop)

    def obstacles(
        self,
        t: int,
        s: np.ndarray,
        v: np.ndarray,
        length: np.ndarray,
        signals: Optional[np.ndarray],
        gap: np.ndarray,
        v_lead: np.ndarray,
    ) -> Tuple[np.ndarray, np.ndarray]:
        """``(gap, v_lead)`` with the next uncleared stop line as a standing obstacle 1 m past it where it blocks.

        A red light blocks; at the first sight of amber an agent too close to stop at 3.5 m/s^2 goes through (from
        step 1 on; at step 0 speeds adapt instead); a stop sign blocks until the agent has waited 1.2 s below 0.4 m/s
        within 4 m of the line. Advances to the next line once the front has passed one by 1 m.
        """
        rows = np.arange(len(s))
        stop_s, stop_c, ptr = self.stop_s, self.stop_c, self.ptr
        to_line = stop_s[rows, ptr] - s - 0.5 * length
        passed = to_line < -1.0
        ptr = self.ptr = np.minimum(ptr + passed, self.k_max)
        self.waited[passed] = 0.0
        self.amber_seen[passed] = False
        to_line = stop_s[rows, ptr] - s - 0.5 * length
        ctrl = stop_c[rows, ptr]
        blocking = np.zeros(len(s), dtype=bool)
        if signals is not None:
            state = signals[t, np.clip(self.stop_col[rows, ptr], 0, signals.shape[1] - 1)]
            green = (ctrl == 1) & (state == _SIG.LANE_STATE_GO)
            red = (ctrl == 1) & ~green
            first_amber = (ctrl == 1) & (state == _SIG.LANE_STATE_CAUTION) & ~self.amber_seen
            commit = first_amber & (to_line < v**2 / (2.0 * 3.5)) & (t > 0)
            stop_c[rows[commit], ptr[commit]] = 0  # go through
            self.amber_seen = np.where(green, False, self.amber_seen | first_amber)
            blocking |= red & ~commit
        at_sign = ctrl == 2
        self.waited += np.where(at_sign & (v < 0.4) & (to_line < 4.0), DT, 0.0)
        done = at_sign & (self.waited > float(1.2))
        stop_c[rows[done], ptr[done]] = 0
        blocking |= at_sign & ~done
        closer = blocking & (to_line + 1.0 < gap)
        gap = np.where(closer, np.maximum(to_line + 1.0, 0.05), gap)
        v_lead = np.where(closer, 0.0, v_lead)
        return gap, v_lead


def _states_on_paths(pt: PathTable, dr: _Drivers, s_out: np.ndarray) -> np.ndarray:
    """States (N, 91, 5) = x, y, heading, vx, vy from the arc lengths s_out (N, 91): the path point plus the lateral
    wander (left positive), headings from the wandering path, velocities as central differences of the positions."""
    paths, hdg, spacing, plen = pt.paths, pt.hdg, pt.spacing, pt.plen
    fi = np.clip(s_out / spacing[:, None], 0, (plen - 1.001)[:, None])
    i0 = fi.astype(np.int64)
    frac = fi - i0
    r2 = np.arange(len(paths))[:, None]
    px = paths[r2, i0, 0] + frac * (paths[r2, i0 + 1, 0] - paths[r2, i0, 0])
    py = paths[r2, i0, 1] + frac * (paths[r2, i0 + 1, 1] - paths[r2, i0, 1])
    ph = hdg[r2, i0] + frac * wrap_angle(hdg[r2, i0 + 1] - hdg[r2, i0])
    arg = s_out[:, :, None] * dr.wave_k[:, None, :] + dr.wave_phase[:, None, :]
    off = dr.wave_amp[:, None] * np.sin(arg).sum(axis=2)
    slope = dr.wave_amp[:, None] * (dr.wave_k[:, None, :] * np.cos(arg)).sum(axis=2)
    px = px - np.sin(ph) * off
    py = py + np.cos(ph) * off
    heading = ph + np.arctan(slope)
    vx = np.gradient(px, DT, axis=1)
    vy = np.gradient(py, DT, axis=1)
    return np.stack([px, py, heading, vx, vy], axis=2)
