"""Observation noise and validity gaps of the ``"womd"`` preset, applied in place to a scene's agents and
``(n, 91)`` validity.
"""

from __future__ import annotations

import math
from typing import List

import numpy as np

from .agents import Agent
from .constants import NUM_STEPS, PEDESTRIAN, VEHICLE
from .realism import MotionRealism


def add_observation_noise(agents: List[Agent], rng: np.random.Generator, realism: MotionRealism) -> None:
    """Add per-track observation noise in place (positions, headings, velocities)."""
    for a in agents:
        scale = float(np.exp(rng.uniform(math.log(1 / 4), math.log(4))))
        if not a.moving and a.kind == VEHICLE:
            if rng.random() >= realism.static_noise_share:
                continue
            scale *= 0.25
        ped = a.kind == PEDESTRIAN
        sp = realism.position_jitter_m * scale
        sh = realism.heading_noise_rad * scale * (3.0 if ped else 1.0)
        sv = realism.velocity_noise_mps * scale * (0.6 if ped else 1.0)
        if sp > 0:
            a.traj[:, 0:2] += rng.normal(0.0, sp, size=(NUM_STEPS, 2))
        if sh > 0:
            a.traj[:, 2] += rng.normal(0.0, sh, size=NUM_STEPS)
        if sv > 0:
            noise = rng.normal(0.0, sv, size=(NUM_STEPS, 2))
            if realism.outlier_rate > 0:  # velocity glitches: 8 x the noise at a few steps
                noise[rng.random(NUM_STEPS) < realism.outlier_rate] *= 8.0
            a.traj[:, 3:5] += noise
        if ped and realism.outlier_rate > 0 and realism.pedestrian_model == "social":
            for t0 in np.flatnonzero(rng.random(NUM_STEPS) < 0.25 * realism.outlier_rate):
                jump = float(rng.uniform(0.6, np.pi)) * float(rng.choice([-1.0, 1.0]))
                a.traj[t0 : t0 + int(rng.integers(1, 4)), 2] += jump  # the body heading estimate jumps


def add_occlusion_gaps(rng: np.random.Generator, valid: np.ndarray, protected: np.ndarray) -> None:
    """Dropouts and short fragments (occlusions, range) in place on (n, 91) validity."""
    for i in range(len(valid)):
        if protected[i]:
            continue
        before = valid[i].copy()
        r = rng.random()
        if r < 0.22:  # a short fragment
            t0 = int(rng.integers(0, NUM_STEPS - 3))
            keep = np.zeros(NUM_STEPS, dtype=bool)
            keep[t0 : t0 + int(rng.integers(3, 45))] = True
            valid[i] &= keep
        elif r < 0.3:
            valid[i, : int(rng.integers(1, 60))] = False
        elif r < 0.38:
            valid[i, int(rng.integers(20, 90)) :] = False
        if rng.random() < 0.55:
            for _ in range(int(rng.integers(1, 4))):
                t0 = int(rng.integers(1, NUM_STEPS - 1))
                valid[i, t0 : t0 + int(rng.geometric(0.2))] = False
        if not valid[i].any() and before.any():  # keep at least one observed step of a track that was there
            valid[i, int(np.flatnonzero(before)[0])] = True
