"""The ``"simple"`` preset: one road or intersection, bicycle-model vehicles, no observation noise.

Vehicles follow lane routes (through turns at intersections, with lane changes on multi-lane roads) with a
kinematic bicycle model steered by pure pursuit and an IDM speed controller (:mod:`.simple_traffic`), so
heading equals the velocity direction and speeds, accelerations and yaw rates are bounded. Parked vehicles
stand at the kerb, cyclists ride at the right side of the outer lane, pedestrians walk on the sidewalks,
cross at crosswalks or stand. Unprotected tracks get validity gaps (late appearance, early disappearance,
short dropouts).
"""

from __future__ import annotations

from typing import Dict, List, Sequence

import numpy as np
from waymo_open_dataset.protos import scenario_pb2

from .agents import Agent
from .constants import CURRENT_TIME_INDEX, CYCLIST, MAX_TRACKS_TO_PREDICT, PEDESTRIAN, VEHICLE
from .proto_writer import Scene, write_scenario
from .signals import two_phase_states
from .simple_layouts import Layout, build_intersection, build_road
from .simple_traffic import parked_vehicles, pedestrians, plan_vehicles, simulate_bicycles, validity_mask


def generate_simple_scenario(seed: int, index: int, split: str, rng: np.random.Generator) -> scenario_pb2.Scenario:
    """One ``"simple"`` scene; ``rng`` is the scenario's stream (see :func:`~.generator.generate_scenario`)."""
    layout = build_intersection(rng) if rng.random() < 0.6 else build_road(rng)
    signals = _signal_states(layout) if layout.control == "signal" else None
    signal_col = {lane_id: j for j, (lane_id, _, _) in enumerate(layout.signal_lanes)}

    n_moving = int(rng.integers(8, 24))
    n_cyc = int(rng.integers(0, 4))
    plans = plan_vehicles(layout, rng, n_moving, n_cyc, signal_col)
    sim = simulate_bicycles(plans, signals, rng)
    agents = [Agent(p.kind, p.dims, sim[i], moving=True, route_info=p.info) for i, p in enumerate(plans)]
    agents += parked_vehicles(layout, rng, int(rng.integers(0, 6)))
    agents += pedestrians(layout, rng, int(rng.integers(0, 10)))

    sdc_agent = _choose_sdc(agents)
    n = len(agents)
    order = rng.permutation(n)  # track order in the proto
    protected = np.zeros(n, dtype=bool)
    protected[sdc_agent] = True
    valid = validity_mask(rng, n, protected)
    chosen = _choose_tracks_to_predict(agents, valid, sdc_agent, rng)
    scene = Scene(layout.map, agents, valid, order, sdc_agent, chosen, signals, layout.signal_lanes)
    return write_scenario(scene, seed, index, split, rng)


def _signal_states(layout: Layout) -> np.ndarray:
    """Signal state per (step, signal lane) as TrafficSignalLaneState enum values, (91, L) int."""
    return two_phase_states(
        [layout.signal_timing] * len(layout.signal_lanes), [group for _, group, _ in layout.signal_lanes]
    )


def _choose_sdc(agents: Sequence[Agent]) -> int:
    """The SDC: the first vehicle moving at > 1 m/s at step 10 (plans come in random order), else the first vehicle."""
    cand_sdc = [i for i, a in enumerate(agents) if a.kind == VEHICLE and a.moving and np.hypot(*a.traj[10, 3:5]) > 1.0]
    if not cand_sdc:
        cand_sdc = [i for i, a in enumerate(agents) if a.kind == VEHICLE] or [0]
    return cand_sdc[0]


def _choose_tracks_to_predict(
    agents: Sequence[Agent], valid: np.ndarray, sdc_agent: int, rng: np.random.Generator
) -> List[int]:
    """Agent indices of 1-8 tracks to predict: valid at step 10 with >= 5 valid past steps and >= half of the future
    valid; up to 2 pedestrians and 2 cyclists, then vehicles, moving ones first (the SDC if none qualifies)."""
    n = len(agents)
    fut_frac = valid[:, CURRENT_TIME_INDEX + 1 :].mean(axis=1)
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
    return chosen or [sdc_agent]
