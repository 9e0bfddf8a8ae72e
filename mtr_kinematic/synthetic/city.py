"""The ``"womd"`` preset: WOMD-like city scenes, a grid of connected intersections with parking, dense traffic and
observation noise; :func:`generate_city_scenario`.

Everything is built in a local frame (metres, rad) and handed to :func:`~.proto_writer.write_scenario`, which
places it in a world frame.

Map (:func:`~.city_network.build_city`):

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
  leave the scene (their states become invalid), vehicles may enter from the stubs later
  (:mod:`.city_traffic`);
- parked vehicles in the lots and the kerb strips (most of a scene's static tracks);
- pedestrians on sidewalks, crosswalks and in lots, walking, stopping or standing, with a non-kinematic
  body heading (see :class:`~.realism.MotionRealism`) (:mod:`.city_agents`);
- observation noise per track (position jitter, heading noise, velocity noise) and validity gaps
  (dropouts, short fragments) (:mod:`.observation`).
"""

from __future__ import annotations

import math
from typing import Dict, List, Sequence, Tuple

import numpy as np
from waymo_open_dataset.protos import scenario_pb2

from .agents import Agent
from .city_agents import parked_in_stalls, pedestrians
from .city_network import City, build_city
from .city_traffic import plan_moving, signal_states, simulate_traffic
from .constants import CURRENT_TIME_INDEX, CYCLIST, MAX_TRACKS_TO_PREDICT, NUM_STEPS, PEDESTRIAN, VEHICLE
from .observation import add_observation_noise, add_occlusion_gaps
from .proto_writer import Scene, write_scenario
from .realism import MotionRealism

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


def generate_city_scenario(
    seed: int, index: int, split: str, rng: np.random.Generator, realism: MotionRealism
) -> scenario_pb2.Scenario:
    """One WOMD-like city scene (see the module docstring); ``rng`` is the scenario's stream."""
    city = build_city(rng)
    signals = signal_states(city)
    agents, map_valid, n_moving = _populate(city, signals, rng, realism)
    add_observation_noise(agents, rng, realism)

    n = len(agents)
    valid = np.stack(map_valid)
    sdc_agent = _choose_sdc(agents, valid, n_moving)
    valid[sdc_agent] = True
    protected = np.zeros(n, dtype=bool)
    protected[sdc_agent] = True
    add_occlusion_gaps(rng, valid, protected)
    order = rng.permutation(n)
    chosen = _choose_tracks_to_predict(agents, valid, sdc_agent, rng)
    scene = Scene(city.map, agents, valid, order, sdc_agent, chosen, signals, city.signal_lanes)
    return write_scenario(scene, seed, index, split, rng)


def _populate(
    city: City, signals, rng: np.random.Generator, realism: MotionRealism
) -> Tuple[List[Agent], List[np.ndarray], int]:
    """The scene's agents (true motion, local frame) and each one's (91,) on-map validity.

    Track budget: log-normal around 110 in [MIN_TRACKS, MAX_TRACKS]; 0-4 cyclists; 70-95 % of the rest vehicles,
    35-65 % of those moving (at most one per 28 m of lane), the others parked; pedestrians fill the budget (at most
    half of it unless the scene would fall below MIN_TRACKS). Returns ``(agents, map_valid, n_moving)``: the first
    ``n_moving`` agents are the simulated vehicles and cyclists that were on the map at some step, their ``moving``
    label set from their true motion (an extent of >= 2 m).
    """
    n_total = int(np.clip(rng.lognormal(math.log(110.0), 0.4), MIN_TRACKS, MAX_TRACKS))
    n_cyc = int(rng.integers(0, 5))
    n_veh = int(round((n_total - n_cyc) * rng.uniform(0.7, 0.95)))
    lane_len = sum((len(rl.pts) - 1) * 0.5 for rl in city.road_lanes)
    n_mov = int(min(round(n_veh * rng.uniform(0.35, 0.65)), lane_len / 28.0))
    n_static = min(n_veh - n_mov, len(city.stalls))
    starts: List[np.ndarray] = []
    sdc_plans = plan_moving(city, rng, 1, VEHICLE, realism, starts, sdc=True)
    plans = sdc_plans + plan_moving(city, rng, n_mov - len(sdc_plans), VEHICLE, realism, starts)
    plans += plan_moving(city, rng, n_cyc, CYCLIST, realism, starts)
    true, s_out = simulate_traffic(plans, signals, rng, realism)
    map_valid = [(s_out[i] >= p.s_map[0]) & (s_out[i] <= p.s_map[1]) for i, p in enumerate(plans)]
    seen = [i for i in range(len(plans)) if map_valid[i].any()]  # never on the map: not a track
    agents = [Agent(plans[i].kind, plans[i].dims, true[i], moving=True, route_info=plans[i].info) for i in seen]
    map_valid = [map_valid[i] for i in seen]
    agents += parked_in_stalls(city, rng, n_static)
    n_ped = max(0, min(n_total - len(agents), n_total // 2), MIN_TRACKS - len(agents))
    agents += pedestrians(city, rng, n_ped, realism)
    map_valid += [np.ones(NUM_STEPS, dtype=bool)] * (len(agents) - len(map_valid))
    # "Moving" labels from the true motion (vehicles stopped for the whole scene count as static).
    for a in agents[: len(seen)]:
        ext = a.traj[:, 0:2].max(axis=0) - a.traj[:, 0:2].min(axis=0)
        a.moving = bool(np.hypot(*ext) >= 2.0)
    return agents, map_valid, len(seen)


def _choose_sdc(agents: Sequence[Agent], valid: np.ndarray, n_moving: int) -> int:
    """The SDC: the first moving vehicle on the map for all 91 steps (the SDC plan, built for it, almost always), else
    (rare) the longest-observed vehicle."""
    full = [i for i in range(n_moving) if agents[i].kind == VEHICLE and valid[i].all()]
    if full:
        return full[0]
    vehicles = [i for i in range(len(agents)) if agents[i].kind == VEHICLE] or list(range(len(agents)))
    return max(vehicles, key=lambda i: int(valid[i].sum()))


def _choose_tracks_to_predict(
    agents: Sequence[Agent], valid: np.ndarray, sdc_agent: int, rng: np.random.Generator
) -> List[int]:
    """Agent indices of 1-8 tracks to predict: valid at step 10 with >= 5 valid past steps and >= 60 % of the future
    valid; moving ones of mixed types first (up to 2 pedestrians, 1 cyclist, vehicles turning or changing lanes
    before the others, as WOMD's selection favours them), then other eligible ones (the SDC if none qualifies)."""
    n, cur = len(agents), CURRENT_TIME_INDEX
    fut = valid[:, cur + 1 :].mean(axis=1)
    eligible = [i for i in range(n) if valid[i, cur] and fut[i] >= 0.6 and valid[i, : cur + 1].sum() >= 5]
    moving_el = [i for i in eligible if agents[i].moving]
    pool = {
        k: [i for i in rng.permutation(moving_el) if agents[int(i)].kind == k] for k in (VEHICLE, PEDESTRIAN, CYCLIST)
    }
    pool[VEHICLE].sort(key=lambda i: agents[int(i)].route_info not in ("left", "right", "lane_change"))
    n_ttp = int(rng.choice(np.arange(1, 9), p=np.array([1, 2, 3, 3, 3, 3, 3, 4]) / 22.0))
    chosen: List[int] = []
    chosen += [int(i) for i in pool[PEDESTRIAN][: int(rng.integers(0, 3))]]
    chosen += [int(i) for i in pool[CYCLIST][: int(rng.integers(0, 2))]]
    chosen += [int(i) for i in pool[VEHICLE][: max(0, n_ttp - len(chosen))]]
    if len(chosen) < n_ttp:
        rest = [i for i in eligible if i not in chosen]
        chosen += [int(i) for i in rng.permutation(rest)[: n_ttp - len(chosen)]] if rest else []
    return chosen[:MAX_TRACKS_TO_PREDICT] or [sdc_agent]
