"""Agents of a synthetic scene before they are written (local frame) and their box sizes per type."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple

import numpy as np


@dataclass
class Agent:
    """One track before it is written: type (``VEHICLE`` / ``PEDESTRIAN`` / ``CYCLIST``), box (length, width, height)
    in m, states ``traj`` (91, 5) = x, y, heading, vx, vy in the local frame (m, rad, m/s), whether it moves, whether
    it is parked, and a route label (``"lane"``, ``"left"``, ``"right"``, ``"lane_change"``, ``"crossing"``, ...)."""

    kind: int
    dims: Tuple[float, float, float]
    traj: np.ndarray  # (91, 5): x, y, heading, vx, vy (local frame)
    moving: bool
    parked: bool = False
    route_info: str = ""


def vehicle_dims(rng: np.random.Generator) -> Tuple[float, float, float]:
    """A vehicle box (length, width, height) in m: a truck or bus 8 % of the time, else a car of about 4.8 x 2.05 x
    1.7."""
    if rng.random() < 0.08:  # truck / bus
        return float(rng.uniform(7.5, 13.0)), float(rng.uniform(2.4, 2.9)), float(rng.uniform(2.9, 3.8))
    return (
        float(np.clip(rng.normal(4.8, 0.35), 3.9, 6.0)),
        float(np.clip(rng.normal(2.05, 0.1), 1.8, 2.35)),
        float(np.clip(rng.normal(1.7, 0.15), 1.4, 2.3)),
    )


def cyclist_dims(rng: np.random.Generator) -> Tuple[float, float, float]:
    """A cyclist box (length, width, height) in m."""
    return float(rng.uniform(1.55, 1.9)), float(rng.uniform(0.65, 0.95)), float(rng.uniform(1.6, 1.85))


def pedestrian_dims(rng: np.random.Generator) -> Tuple[float, float, float]:
    """A pedestrian box (length, width, height) in m."""
    return float(rng.uniform(0.5, 1.1)), float(rng.uniform(0.45, 1.0)), float(rng.uniform(1.45, 1.95))
