"""Intention-point files for tests and benchmarks: upstream's pickle format, random goal points (no data needed)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np

from mtr_kinematic.data.intention_points import INTENTION_TYPES, save_intention_points

__all__ = ["write_random_intention_points"]


def write_random_intention_points(
    path: str | os.PathLike,
    seed: int = 0,
    object_types: Sequence[str] = INTENTION_TYPES,
    num_points: int = 64,
    x_range: tuple[float, float] = (-5.0, 60.0),
    y_range: tuple[float, float] = (-20.0, 20.0),
) -> Path:
    """Write a well-formed intention-points pickle (upstream's format) and return its path.

    ``{type: float64 (num_points, 2)}`` goal points drawn uniformly in ``x_range`` x ``y_range`` (agent frame,
    metres), deterministic in ``seed``; for building models in tests and benchmarks without real data.
    """
    rng = np.random.default_rng(seed)
    points = {
        t: np.stack([rng.uniform(*x_range, num_points), rng.uniform(*y_range, num_points)], axis=-1)
        for t in object_types
    }
    return save_intention_points(points, path)
