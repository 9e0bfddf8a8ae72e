"""Traffic-light states of the synthetic scenes: two-phase cycles as ``TrafficSignalLaneState`` values."""

from __future__ import annotations

from typing import Sequence, Tuple

import numpy as np
from waymo_open_dataset.protos import map_pb2

from .constants import DT, NUM_STEPS

_SIG = map_pb2.TrafficSignalLaneState


def two_phase_states(timing: Sequence[Tuple[float, float, float]], groups: Sequence[int]) -> np.ndarray:
    """Two-phase signal cycle: (91, L) TrafficSignalLaneState values.

    Lane j belongs to phase ``groups[j]`` (0 or 1) of a controller with ``timing[j]`` = (green of phase 0 s,
    green of phase 1 s, cycle offset s); each green is followed by 3 s amber and 1.5 s all-red.
    """
    amber, all_red = 3.0, 1.5
    out = np.full((NUM_STEPS, len(groups)), _SIG.LANE_STATE_STOP, dtype=np.int64)
    for j, group in enumerate(groups):
        green_a, green_b, offset = timing[j]
        cycle = green_a + amber + all_red + green_b + amber + all_red
        t = (np.arange(NUM_STEPS) * DT + offset) % cycle
        start = 0.0 if group == 0 else green_a + amber + all_red
        green = green_a if group == 0 else green_b
        u = t - start
        out[(u >= 0) & (u < green), j] = _SIG.LANE_STATE_GO
        out[(u >= green) & (u < green + amber), j] = _SIG.LANE_STATE_CAUTION
    return out
