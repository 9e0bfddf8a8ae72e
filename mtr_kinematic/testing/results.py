"""Synthetic ``result.pkl`` contents for tests and benchmarks: kinematic ground truth, perturbed predictions.

Ground truth: the objects of a scene start within 40 m of the scene's origin and drive a
constant-acceleration (speed clipped at 0), constant-yaw-rate path at 10 Hz for 91 steps (type dependent
speeds and box sizes, some steps invalid, some tracks ending early). Predictions: K modes, each the
ground truth plus an offset that grows with the horizon (the first mode's smaller) and a random walk;
scores from a Dirichlet draw; optional ``pred_covs`` (world frame, m^2).
"""

from __future__ import annotations

import numpy as np

from mtr_kinematic.evaluation.predictions import CURRENT_STEP

_TYPES = ("TYPE_VEHICLE", "TYPE_PEDESTRIAN", "TYPE_CYCLIST")
_TYPE_P = (0.6, 0.25, 0.15)
_SPEED = {"TYPE_VEHICLE": (0.0, 16.0), "TYPE_PEDESTRIAN": (0.0, 2.0), "TYPE_CYCLIST": (0.0, 7.0)}
_BOX = {"TYPE_VEHICLE": (4.5, 2.0, 1.6), "TYPE_PEDESTRIAN": (0.6, 0.6, 1.8), "TYPE_CYCLIST": (1.8, 0.7, 1.7)}


def synthetic_track(
    rng: np.random.Generator,
    object_type: str,
    num_steps: int = 91,
    dropout: float = 0.02,
    origin: tuple[float, float] = (0.0, 0.0),
) -> np.ndarray:
    """One ``(num_steps, 10)`` float32 world track ``[x, y, z, l, w, h, heading, vx, vy, valid]``, starting
    within 40 m of ``origin``; the current step (10) is always valid."""
    lo, hi = _SPEED[object_type]
    speed = rng.uniform(lo, hi)
    accel = rng.normal(0.0, 0.5)
    yaw_rate = rng.choice([0.0, rng.normal(0.0, 0.25)])
    heading0 = rng.uniform(-np.pi, np.pi)
    t = (np.arange(num_steps) - CURRENT_STEP) * 0.1
    v = np.clip(speed + accel * t, 0.0, None)
    heading = heading0 + yaw_rate * t
    vx, vy = v * np.cos(heading), v * np.sin(heading)
    x = origin[0] + rng.uniform(-40, 40) + np.cumsum(vx) * 0.1
    y = origin[1] + rng.uniform(-40, 40) + np.cumsum(vy) * 0.1
    track = np.zeros((num_steps, 10), np.float32)
    track[:, 0], track[:, 1], track[:, 2] = x, y, rng.normal(0, 1)
    track[:, 3:6] = _BOX[object_type]
    track[:, 6], track[:, 7], track[:, 8] = heading, vx, vy
    valid = rng.random(num_steps) > dropout
    if rng.random() < 0.1:  # leaves the scene early
        valid[rng.integers(CURRENT_STEP + 1, num_steps) :] = False
    valid[CURRENT_STEP] = True
    track[:, 9] = valid
    track[~valid, :9] = 0.0
    return track


def synthetic_predictions(
    rng: np.random.Generator,
    track: np.ndarray,
    num_modes: int = 6,
    noise: float = 0.5,
    with_covs: bool = True,
) -> dict[str, np.ndarray]:
    """``pred_trajs (K, 80, 2)``, ``pred_scores (K,)`` and (optionally) ``pred_covs (K, 80, 2, 2)`` for
    one ground-truth ``track`` (its invalid future steps hold the last valid position)."""
    fut = track[CURRENT_STEP + 1 :]
    ok = fut[:, 9] > 0
    cur = track[CURRENT_STEP]
    # invalid future steps hold the last valid position (the current one before any)
    last = np.maximum.accumulate(np.where(ok, np.arange(fut.shape[0]), -1))
    base = np.where((last >= 0)[:, None], fut[np.maximum(last, 0), 0:2], cur[None, 0:2]).astype(np.float64)
    h = float(cur[6])
    fwd, left = np.array([np.cos(h), np.sin(h)]), np.array([-np.sin(h), np.cos(h)])
    growth = np.arange(1, fut.shape[0] + 1) / fut.shape[0]
    trajs = np.empty((num_modes, fut.shape[0], 2))
    for k in range(num_modes):
        spread = 0.3 if k == 0 else 1.0
        shift = spread * (rng.normal(0.0, 4.0) * fwd + rng.normal(0.0, 2.5) * left)
        walk = np.cumsum(rng.normal(0.0, noise * 0.15, size=(fut.shape[0], 2)), axis=0)  # smooth noise
        trajs[k] = base + growth[:, None] * shift + walk
    scores = rng.dirichlet(np.ones(num_modes)).astype(np.float32)
    out = {"pred_trajs": trajs.astype(np.float32), "pred_scores": scores}
    if with_covs:
        sx = 0.2 + 2.0 * growth
        sy = 0.2 + 1.0 * growth
        rho = 0.2
        cov_agent = np.zeros((fut.shape[0], 2, 2))
        cov_agent[:, 0, 0], cov_agent[:, 1, 1] = sx**2, sy**2
        cov_agent[:, 0, 1] = cov_agent[:, 1, 0] = rho * sx * sy
        rot = np.array([[np.cos(h), -np.sin(h)], [np.sin(h), np.cos(h)]])
        cov = rot @ cov_agent @ rot.T
        out["pred_covs"] = np.broadcast_to(cov, (num_modes, *cov.shape)).astype(np.float32).copy()
    return out


def synthetic_result(
    num_scenarios: int,
    objects_per_scene: tuple[int, int] = (1, 8),
    num_modes: int = 6,
    seed: int = 0,
    with_covs: bool = True,
    with_future: bool = True,
) -> list[list[dict]]:
    """A ``result.pkl``-shaped list over ``num_scenarios`` scenes (``with_future=False``: the testing
    split, ground truth invalid after the current step)."""
    rng = np.random.default_rng(seed)
    result = []
    for s in range(num_scenarios):
        scene = []
        n = int(rng.integers(objects_per_scene[0], objects_per_scene[1] + 1))
        origin = tuple(rng.uniform(-5000, 5000, 2))
        for j in range(n):
            otype = _TYPES[int(rng.choice(3, p=_TYPE_P))]
            track = synthetic_track(rng, otype, origin=origin)
            pred = synthetic_predictions(rng, track, num_modes, with_covs=with_covs)
            if not with_future:
                track[CURRENT_STEP + 1 :] = 0.0
            scene.append(
                {
                    "scenario_id": f"{seed:04x}{s:012x}",
                    **pred,
                    "object_id": int(1000 + j),
                    "object_type": otype,
                    "gt_trajs": track,
                    "track_index_to_predict": np.array(j, dtype=np.int64),
                }
            )
        result.append(scene)
    return result
