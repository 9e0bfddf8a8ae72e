"""Pedestrians and parked vehicles of the ``"womd"`` preset (local frame, metres, rad, m/s)."""

from __future__ import annotations

import math
from typing import List, Optional, Tuple

import numpy as np

from .agents import Agent, pedestrian_dims, vehicle_dims
from .city_network import City
from .constants import DT, NUM_STEPS, PEDESTRIAN, VEHICLE
from .geometry import arclength, extend_back, extend_forward, headings, resample
from .realism import MotionRealism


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


def pedestrians(city: City, rng: np.random.Generator, n: int, realism: MotionRealism) -> List[Agent]:
    """``n`` pedestrians on crosswalks (30 %), lot aisles (15 %) or sidewalks, 30 % standing, 20 % leading a group
    of 1-2 who walk beside them; walkers' speed fluctuates (OU) and sometimes stops. ``realism.pedestrian_model``:
    ``"social"`` gives a body heading apart from the walking direction, lateral wander and sway while standing;
    ``"kinematic"`` heading = walking direction."""
    mb = city.map
    social = realism.pedestrian_model == "social"
    out: List[Agent] = []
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
                path, info = resample(extend_forward(extend_back(line, 6.0), 12.0)), "crossing"
            elif city.lot_paths and r < 0.45:
                line = city.lot_paths[int(rng.integers(len(city.lot_paths)))]
                path, info = (line if rng.random() < 0.5 else line[::-1]), "lot"
            else:
                side = city.sidewalks[int(rng.integers(len(city.sidewalks)))]
                path, info = resample(side if rng.random() < 0.5 else side[::-1]), "sidewalk"
            standing = rng.random() < 0.3
            speed = 0.0 if standing else float(np.clip(rng.normal(1.35, 0.2), 0.7, 2.0))
            pos0 = float(rng.uniform(0.0, 0.7)) * arclength(path)[-1]
            wait = int(rng.integers(0, 50)) if (info == "crossing" and rng.random() < 0.5) else 0
            lateral = float(rng.normal(0.0, 0.4))
            if rng.random() < 0.2:
                group_left = int(rng.integers(1, 3))
            prev = (path, speed, pos0, wait, standing, lateral)
        s_arr = arclength(path)
        # Speed: OU fluctuation and occasional stops (phone, chat) for walkers.
        sp = np.full(NUM_STEPS, speed)
        if speed > 0:
            sp *= np.clip(1.0 + 0.12 * _ou(rng, NUM_STEPS, 2.0, smooth=5), 0.3, 1.6)
            sp[:wait] = 0.0
            if rng.random() < 0.15:
                t0 = int(rng.integers(0, 80))
                sp[t0 : t0 + int(rng.integers(10, 40))] = 0.0
        pos = np.minimum(pos0 + np.concatenate([[0.0], np.cumsum(sp[:-1] * DT)]), s_arr[-1] - 0.01)
        x = np.interp(pos, s_arr, path[:, 0])
        y = np.interp(pos, s_arr, path[:, 1])
        tang = np.interp(pos, s_arr, np.unwrap(headings(path)))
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
        out.append(Agent(PEDESTRIAN, pedestrian_dims(rng), traj, moving=not standing and speed > 0, route_info=info))
    return out


def parked_in_stalls(city: City, rng: np.random.Generator, n: int) -> List[Agent]:
    """Up to ``n`` vehicles (at most 5.6 x 2.2 m) in distinct random stalls of ``city``, exactly still."""
    if not city.stalls or n <= 0:
        return []
    pick = rng.choice(len(city.stalls), size=min(n, len(city.stalls)), replace=False)
    out = []
    for k in np.sort(pick):
        pos, h = city.stalls[int(k)]
        dims = vehicle_dims(rng)
        dims = (min(dims[0], 5.6), min(dims[1], 2.2), dims[2])
        traj = np.zeros((NUM_STEPS, 5))
        traj[:, 0:2] = pos + rng.normal(0.0, 0.15, size=2)
        traj[:, 2] = h + rng.normal(0.0, 0.03)
        out.append(Agent(VEHICLE, dims, traj, moving=False, parked=True, route_info="parked"))
    return out
