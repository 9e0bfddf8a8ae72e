"""Agents of the ``"simple"`` preset: bicycle-model vehicles and cyclists on the layout's routes, parked
vehicles, pedestrians, and validity gaps (local frame, metres, rad, m/s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, List, Optional, Tuple

import numpy as np
from waymo_open_dataset.protos import map_pb2

from .agents import Agent, cyclist_dims, pedestrian_dims, vehicle_dims
from .constants import (
    CYCLIST,
    DT,
    LATERAL_ACCEL,
    MAX_ACCEL,
    MAX_DECEL,
    MAX_STEER,
    MAX_STEER_RATE,
    NUM_STEPS,
    PEDESTRIAN,
    VEHICLE,
)
from .geometry import PathTable, arclength, extend_forward, offset, resample, stack_paths, wrap_angle
from .simple_layouts import Layout

_SIG = map_pb2.TrafficSignalLaneState


@dataclass
class BicyclePlan:
    """What :func:`simulate_bicycles` drives: the path (P, 2), start arc length and speed, desired speed (91,), wheel
    base and length (m), the route's stop line (arc length, -1: none), control and signal column, type, box, label."""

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


def _path_table(plans: List[BicyclePlan]) -> PathTable:
    """The :class:`PathTable` of ``plans``: ``v_allow[p] = min over q >= p of sqrt(v_curve[q]^2 + 2 b (s_q - s_p))``,
    braking at b = 2 m/s^2 to the lateral-acceleration limit ``LATERAL_ACCEL`` of every curve ahead."""
    n = len(plans)
    paths, plen = stack_paths([p.path for p in plans])
    seg = np.linalg.norm(np.diff(paths, axis=1), axis=2)
    s_path = np.concatenate([np.zeros((n, 1)), np.cumsum(seg, axis=1)], axis=1)  # (N, P)
    hdg = np.arctan2(np.gradient(paths[..., 1], axis=1), np.gradient(paths[..., 0], axis=1))
    dh = wrap_angle(np.diff(hdg, axis=1))
    kappa = np.concatenate([np.abs(dh) / np.maximum(seg, 1e-3), np.zeros((n, 1))], axis=1)
    v_curve = np.sqrt(LATERAL_ACCEL / np.maximum(kappa, 1e-4))
    c2 = v_curve**2 + 2.0 * 2.0 * s_path
    v_allow = np.sqrt(np.maximum(np.minimum.accumulate(c2[:, ::-1], axis=1)[:, ::-1] - 4.0 * s_path, 0.0))
    spacing = np.maximum(s_path[:, 1], 1e-3)
    return PathTable(paths, plen, s_path, hdg, spacing, v_allow)


def simulate_bicycles(plans: List[BicyclePlan], signals: Optional[np.ndarray], rng: np.random.Generator) -> np.ndarray:
    """Joint simulation of all vehicles / cyclists for 91 steps of ``DT``; returns (N, 91, 5) = x, y, heading, vx, vy.

    Longitudinal: IDM towards ``min(desired speed, curve speed)`` with geometric leaders (:func:`_leaders`) and the
    stop line as a standing obstacle at a red light or an unserved stop sign (:func:`_stop_line_obstacles`), clipped
    to [-MAX_DECEL, MAX_ACCEL]. Lateral: pure pursuit on the path (look-ahead 4-20 m), steering within MAX_STEER and
    MAX_STEER_RATE. Motion: a kinematic bicycle (reference point on the box centre, heading = velocity direction).
    """
    n = len(plans)
    if n == 0:
        return np.zeros((0, NUM_STEPS, 5))
    pt = _path_table(plans)
    paths, plen, s_path = pt.paths, pt.plen, pt.s_path
    p_max = paths.shape[1]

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
    psi = np.array([pt.hdg[i, min(idx[i], plen[i] - 1)] for i in range(n)])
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
        v0 = np.minimum(v_des[:, t], pt.v_allow[rows, idx])
        v0 = np.maximum(v0, 0.5)
        gap, v_lead = _leaders(pt, idx, x, y, psi, v, length)
        to_line = stop_s - s - 0.5 * length
        _stop_line_obstacles(t, to_line, v, control, sig_col, signals, cleared, waited, gap, v_lead)
        gap = np.maximum(gap, 0.05)
        if t == 0:  # start consistent with the scene: no faster than the gap and the curves allow
            v = np.minimum(v, np.minimum(pt.v_allow[rows, idx], np.maximum(0.0, (gap - jam) / headway)))
        out[:, t] = np.stack([x, y, psi, v * np.cos(psi), v * np.sin(psi)], axis=1)
        dv = v - v_lead
        s_star = jam + np.maximum(0.0, v * headway + v * dv / (2.0 * np.sqrt(a_max * b_comf)))
        acc = a_max * (1.0 - (v / v0) ** 4 - np.where(np.isfinite(gap), (s_star / gap) ** 2, 0.0))
        acc = np.clip(acc, -MAX_DECEL, min(MAX_ACCEL, 3.0))
        # Lateral: pure pursuit on the path.
        ld = np.clip(0.9 * v + 3.0, 4.0, 20.0)
        look_idx = np.minimum(idx + np.ceil(ld / pt.spacing).astype(np.int64), plen - 1)
        tx = paths[rows, look_idx, 0] - x
        ty = paths[rows, look_idx, 1] - y
        alpha = wrap_angle(np.arctan2(ty, tx) - psi)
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


_LOOK = np.arange(1, 121, 3)  # path points (~60 m, every 1.5 m) searched for leaders


def _leaders(
    pt: PathTable, idx: np.ndarray, x: np.ndarray, y: np.ndarray, psi: np.ndarray, v: np.ndarray, length: np.ndarray
) -> Tuple[np.ndarray, np.ndarray]:
    """Bumper gap (N,) m to each agent's leader along its path and the leader's speed (N,) (inf and 0 without one).

    A leader is another agent within 1.8 m of a point of my path ahead (the ~60 m after path index ``idx``, every
    1.5 m) that moves the same way (its heading within 60 degrees of my path's there).
    """
    paths, s_path, hdg = pt.paths, pt.s_path, pt.hdg
    p_max = paths.shape[1]
    rows = np.arange(len(v))
    s = s_path[rows, idx]
    wi = np.clip(idx[:, None] + _LOOK[None, :], 0, p_max - 1)  # (N, W)
    ddx = paths[..., 0][rows[:, None], wi][:, None, :] - x[None, :, None]
    ddy = paths[..., 1][rows[:, None], wi][:, None, :] - y[None, :, None]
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
    return gap, v_lead


def _stop_line_obstacles(
    t: int,
    to_line: np.ndarray,
    v: np.ndarray,
    control: List[str],
    sig_col: np.ndarray,
    signals: Optional[np.ndarray],
    cleared: np.ndarray,
    waited: np.ndarray,
    gap: np.ndarray,
    v_lead: np.ndarray,
) -> None:
    """In place: the stop line (``to_line`` (N,) m ahead of the front) as a standing obstacle 1 m past it in ``gap`` /
    ``v_lead`` while it blocks; updates ``cleared`` and ``waited`` (N,).

    A line is cleared once passed by 1 m; a signal blocks unless green, except for an agent too close to stop at
    3.5 m/s^2 (it commits and goes); a stop sign blocks until the agent has waited 1.5 s below 0.4 m/s within 4 m.
    """
    for i in range(len(to_line)):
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


def _desired_speed(rng: np.random.Generator, base: float) -> np.ndarray:
    """Desired speed per step with an occasional change (speed up / slow down) mid-scenario."""
    v = np.full(NUM_STEPS, base)
    if rng.random() < 0.45:
        t0 = int(rng.integers(5, 70))
        v[t0:] = base * float(rng.uniform(0.4, 1.35))
    return v


def plan_vehicles(
    layout: Layout, rng: np.random.Generator, n_moving: int, n_cyclists: int, signal_col: Dict[int, int]
) -> List[BicyclePlan]:
    """Up to ``n_moving`` vehicles and ``n_cyclists`` cyclists on random routes of ``layout`` (12 tries per agent).

    Vehicles change lanes on 40 % of the multi-lane road routes; cyclists ride 0.9 m inside the right edge of their
    lane (not on right-turn connectors) and take no left turns. A start lies between 70 m before and 10 m after the
    route's stop line (else up to 60 m before the route's end), at least 0.6 length + 7 m from every earlier start;
    desired speeds are 70-115 % of the limit (cyclists 3-7 m/s).
    ``signal_col`` maps a signal lane id to its column in the signal states.
    """
    plans: List[BicyclePlan] = []
    starts: List[np.ndarray] = []
    mb = layout.map

    def free(p: np.ndarray, radius: float) -> bool:
        """No earlier start within ``radius`` m of p."""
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
                k = route.lane_k
                k1 = k + (1 if k == 0 else -1 if k == n_lanes - 1 else int(rng.choice([-1, 1])))
                total_len = arclength(path)[-1]
                path = road.change_path(
                    route.forward,
                    route.lane_k,
                    k1,
                    float(rng.uniform(0.15, 0.55)) * total_len,
                    float(rng.uniform(25.0, 50.0)),
                )
                info = "lane_change"
        if kind == CYCLIST:
            if route.road is None and route.turn == "left":
                continue
            # Ride at the right side of the lane.
            road = route.road if route.road is not None else layout.roads[0]
            path = offset(path, -(road.width / 2 - 0.9)) if route.turn != "right" else path
        dims = vehicle_dims(rng) if kind == VEHICLE else cyclist_dims(rng)
        path = resample(extend_forward(path))
        s_arr = arclength(path)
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
        wheelbase = 0.6 * dims[0] if kind == VEHICLE else 1.05
        plans.append(
            BicyclePlan(
                path,
                s0,
                v_init,
                _desired_speed(rng, base),
                wheelbase,
                dims[0],
                route.stop_s,
                route.control,
                signal_col.get(route.signal_lane, -1),
                kind,
                dims,
                info,
            )
        )
    return plans


def parked_vehicles(layout: Layout, rng: np.random.Generator, n: int) -> List[Agent]:
    """``n`` vehicles parked at the kerb of random roads, still up to centimetre noise."""
    out = []
    for _ in range(n):
        road = layout.roads[int(rng.integers(len(layout.roads)))]
        dims = vehicle_dims(rng)
        forward = bool(rng.random() < 0.5)
        off = road.median + (road.n_fwd if forward else road.n_bwd) * road.width + 0.3 - dims[1] / 2 - 0.2
        line = offset(road.ref, -off if forward else off)
        if not forward:
            line = line[::-1]
        s = arclength(line)
        s0 = float(rng.uniform(15.0, max(16.0, s[-1] - 5.0)))
        i = int(np.searchsorted(s, s0))
        i = min(max(i, 1), len(line) - 2)
        h = math.atan2(line[i + 1, 1] - line[i - 1, 1], line[i + 1, 0] - line[i - 1, 0])
        traj = np.zeros((NUM_STEPS, 5))
        traj[:, 0:2] = line[i] + rng.normal(0.0, 0.01, size=(NUM_STEPS, 2))
        traj[:, 2] = h + rng.normal(0.0, 0.002, size=NUM_STEPS)
        traj[:, 3:5] = rng.normal(0.0, 0.01, size=(NUM_STEPS, 2))
        out.append(Agent(VEHICLE, dims, traj, moving=False, parked=True, route_info="parked"))
    return out


def pedestrians(layout: Layout, rng: np.random.Generator, n: int) -> List[Agent]:
    """``n`` pedestrians: crossing at a crosswalk (35 %, some waiting first) or walking on a sidewalk, 25 % standing;
    speed and heading wander as AR(1) noise, heading therefore not exactly the walking direction."""
    mb = layout.map
    out = []
    for _ in range(n):
        r = rng.random()
        if mb.crossings and r < 0.35:
            line = mb.crossings[int(rng.integers(len(mb.crossings)))]
            if rng.random() < 0.5:
                line = line[::-1]
            path = resample(extend_forward(line, 20.0))
            start_frac, info = float(rng.uniform(-0.3, 0.6)), "crossing"
        else:
            side = mb.sidewalks[int(rng.integers(len(mb.sidewalks)))]
            path = side if rng.random() < 0.5 else side[::-1]
            path = resample(extend_forward(path, 20.0))
            start_frac, info = float(rng.uniform(0.0, 0.8)), "sidewalk"
        s = arclength(path)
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
        out.append(Agent(PEDESTRIAN, pedestrian_dims(rng), traj, moving=not standing, route_info=info))
    return out


def validity_mask(rng: np.random.Generator, n: int, protected: np.ndarray) -> np.ndarray:
    """Validity mask (n, 91): late appearance, early disappearance and short dropouts for unprotected tracks."""
    valid = np.ones((n, NUM_STEPS), dtype=bool)
    for i in range(n):
        if protected[i]:
            continue
        r = rng.random()
        if r < 0.2:
            valid[i, : int(rng.integers(1, 60))] = False
        elif r < 0.35:
            valid[i, int(rng.integers(15, 90)) :] = False
        elif r < 0.5:
            t0 = int(rng.integers(1, 85))
            valid[i, t0 : t0 + int(rng.integers(1, 8))] = False
    return valid
