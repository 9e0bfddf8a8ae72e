"""Input perturbation for the robustness study: Gaussian noise on the observed history positions.

The paper evaluates models on inputs whose trajectories are perturbed by ``N(0, 1)`` noise (metres).
:func:`perturb_history_positions` adds i.i.d. ``N(0, STD^2)`` noise to the world-frame ``x`` and ``y``
of every agent at every valid history step ``0..current_time_index``, *before* the agent-centric
transform. It is configured by ``DATA_CONFIG.INPUT_NOISE`` (see :class:`InputNoiseConfig`) and is off
by default.

Semantics (what changes and what does not):

* Perturbed: history ``x, y`` (track channels 0, 1, steps ``0..current``) of all agents, valid steps
  only. Consequently ``obj_trajs[..., 0:2]``, ``obj_trajs_pos``, ``obj_trajs_last_pos`` and the map
  selection / map frame.
* Frame: by default the agent-centric frame is built from the *perturbed* current state (what a noisy
  perception stack would report), so the centre object still sits at the origin at the current step,
  and ``center_objects_world[:, 0:2]`` holds the perturbed position; heading is not perturbed.
  With ``KEEP_CLEAN_FRAME: True`` the frame (and ``center_objects_world``) comes from the clean state
  instead, and the centre object is then off the origin by its noise.
* Velocities: by default not perturbed (WOMD reports velocity as its own field), nor hence the
  acceleration channels derived from them. With ``CONSISTENT_VELOCITY: True`` they are made consistent
  with the noisy positions, as a tracker that differentiates its positions would report them: each valid
  history step's world ``vx, vy`` gets the finite difference of the position noise,
  ``(n_t - n_s) / ((t - s) dt)`` with ``s`` the latest valid step at least ``VELOCITY_WINDOW`` steps
  earlier (the earliest one at least that many steps later for the first steps of a track; none, and no
  change, for a track with one valid step). Per component that is ``N(0, 2 STD^2 / (w dt)^2)``: 14.1 m/s
  for STD 1 m, w = 1, dt = 0.1 s. The velocity channels, the acceleration channels derived from them and
  the kinematic heads' initial state (read from the velocity channels) all follow.
* Not perturbed: ``z``, box sizes, heading; validity; every future step; ``center_gt_trajs_src`` (the
  clean world track used as the evaluation ground truth). The future/GT *world* positions are never touched; in the agent frame the
  GT is the clean future expressed in the (perturbed, by default) frame.
* Deterministic per scenario: the noise of a scenario depends only on ``SEED`` and its
  ``scenario_id`` (not on the worker, the batch or the sample order), see :func:`scenario_seed_sequence`.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

ALLOWED_KEYS: tuple[str, ...] = ("ENABLED", "STD", "SEED", "KEEP_CLEAN_FRAME", "CONSISTENT_VELOCITY", "VELOCITY_WINDOW")
DT: float = 0.1
"""Seconds between WOMD steps (the finite differences of ``CONSISTENT_VELOCITY``)."""


@dataclass(frozen=True)
class InputNoiseConfig:
    """Parsed ``DATA_CONFIG.INPUT_NOISE``.

    Attributes:
        enabled: ``ENABLED`` (default ``False``).
        std: ``STD``, the noise standard deviation sigma in metres (default ``1.0``, the paper's value).
        seed: ``SEED``, a non-negative int combined with each ``scenario_id`` (default ``0``).
        keep_clean_frame: ``KEEP_CLEAN_FRAME`` (default ``False``): build the agent frame from the
            clean current state instead of the perturbed one.
        consistent_velocity: ``CONSISTENT_VELOCITY`` (default ``False``): perturb the velocities as the
            finite differences of the noisy positions would be (see the module docstring).
        velocity_window: ``VELOCITY_WINDOW`` (default 1), the steps between the two positions of those
            differences.
    """

    enabled: bool = False
    std: float = 1.0
    seed: int = 0
    keep_clean_frame: bool = False
    consistent_velocity: bool = False
    velocity_window: int = 1

    def section(self) -> dict:
        """The ``DATA_CONFIG.INPUT_NOISE`` mapping of these settings (every key)."""
        return {
            "ENABLED": self.enabled,
            "STD": self.std,
            "SEED": self.seed,
            "KEEP_CLEAN_FRAME": self.keep_clean_frame,
            "CONSISTENT_VELOCITY": self.consistent_velocity,
            "VELOCITY_WINDOW": self.velocity_window,
        }

    @classmethod
    def from_config(cls, section: Mapping[str, Any] | None) -> "InputNoiseConfig":
        """Validate and parse ``DATA_CONFIG.INPUT_NOISE`` (``None`` or absent means disabled)."""
        if section is None:
            return cls()
        if not isinstance(section, Mapping):
            raise TypeError(
                f"DATA_CONFIG.INPUT_NOISE must be a mapping with keys {list(ALLOWED_KEYS)}, "
                f"got {type(section).__name__}: {section!r}"
            )
        unknown = sorted(set(section) - set(ALLOWED_KEYS))
        if unknown:
            raise KeyError(f"DATA_CONFIG.INPUT_NOISE: unknown key(s) {unknown}; allowed keys: {list(ALLOWED_KEYS)}")
        enabled = section.get("ENABLED", False)
        if not isinstance(enabled, (bool, np.bool_)):
            raise TypeError(f"DATA_CONFIG.INPUT_NOISE.ENABLED must be True or False, got {enabled!r}")
        std = section.get("STD", 1.0)
        if isinstance(std, bool) or not isinstance(std, (int, float)) or not np.isfinite(std) or std < 0:
            raise ValueError(f"DATA_CONFIG.INPUT_NOISE.STD must be a finite number >= 0 (metres), got {std!r}")
        seed = section.get("SEED", 0)
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"DATA_CONFIG.INPUT_NOISE.SEED must be an int >= 0, got {seed!r}")
        flags = {}
        for key in ("KEEP_CLEAN_FRAME", "CONSISTENT_VELOCITY"):
            flags[key] = section.get(key, False)
            if not isinstance(flags[key], (bool, np.bool_)):
                raise TypeError(f"DATA_CONFIG.INPUT_NOISE.{key} must be True or False, got {flags[key]!r}")
        window = section.get("VELOCITY_WINDOW", 1)
        if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 1:
            raise ValueError(f"DATA_CONFIG.INPUT_NOISE.VELOCITY_WINDOW must be an int >= 1 (steps), got {window!r}")
        return cls(
            enabled=bool(enabled),
            std=float(std),
            seed=int(seed),
            keep_clean_frame=bool(flags["KEEP_CLEAN_FRAME"]),
            consistent_velocity=bool(flags["CONSISTENT_VELOCITY"]),
            velocity_window=int(window),
        )


def default_section() -> dict:
    """Every ``DATA_CONFIG.INPUT_NOISE`` key at its default (what ``--set`` accepts on a config without them)."""
    return InputNoiseConfig().section()


def scenario_seed_sequence(seed: int, scenario_id: str) -> np.random.SeedSequence:
    """A ``SeedSequence`` from ``seed`` and a stable (SHA-256) hash of ``scenario_id``.

    Python's ``hash`` is salted per process, so it is not used; the result is identical in every
    process, worker and run.
    """
    digest = hashlib.sha256(str(scenario_id).encode("utf-8")).digest()
    words = np.frombuffer(digest, dtype="<u4").tolist()
    return np.random.SeedSequence([int(seed), *words])


def history_position_noise(num_objects: int, num_steps: int, std: float, seed: int, scenario_id: str) -> np.ndarray:
    """The noise of one scenario: ``(num_objects, num_steps, 2)`` float64, ``N(0, std^2)``, metres.

    Entry ``[i, t]`` belongs to track ``i`` (the scene pickle's track order) at history step ``t``.
    """
    rng = np.random.default_rng(scenario_seed_sequence(seed, scenario_id))
    return rng.standard_normal((int(num_objects), int(num_steps), 2)) * float(std)


def finite_difference_noise(noise: np.ndarray, valid: np.ndarray, window: int = 1, dt: float = DT) -> np.ndarray:
    """The velocity error of finite differences of noisy positions: ``(A, H, 2)`` noise, ``(A, H)`` valid ->
    ``(A, H, 2)`` m/s, zero at invalid steps (see the module docstring for the pairing of steps).

    ``out[i, t] = (noise[i, t] - noise[i, s]) / ((t - s) dt)`` with ``s`` the latest valid step ``<= t - window``,
    else the earliest valid step ``>= t + window``; 0 where neither exists.
    """
    num_agents, num_steps = valid.shape
    steps = np.arange(num_steps)
    last = np.maximum.accumulate(np.where(valid, steps, -1), axis=1)  # latest valid step <= t
    first = np.minimum.accumulate(np.where(valid, steps, num_steps)[:, ::-1], axis=1)[:, ::-1]  # earliest >= t
    back = np.where(steps - window >= 0, last[:, np.clip(steps - window, 0, None)], -1)
    ahead = np.where(steps + window < num_steps, first[:, np.clip(steps + window, None, num_steps - 1)], num_steps)
    partner = np.where(back >= 0, back, np.where(ahead < num_steps, ahead, -1))
    has = valid & (partner >= 0)
    rows = np.arange(num_agents)[:, None]
    pair = noise[rows, np.clip(partner, 0, None)]
    gap = np.where(has, steps - partner, 1).astype(np.float64)
    out = (noise - pair) / (gap[..., None] * dt)
    return np.where(has[..., None], out, 0.0)


def perturb_history_positions(
    trajs: np.ndarray,
    current_time_index: int,
    std: float,
    seed: int,
    scenario_id: str,
    consistent_velocity: bool = False,
    velocity_window: int = 1,
    dt: float = DT,
) -> np.ndarray:
    """Return a copy of ``trajs`` with noisy history ``x, y`` at valid steps (and, with
    ``consistent_velocity``, velocities consistent with them).

    Args:
        trajs: ``(num_objects, num_steps, 10)`` float32 world-frame tracks
            ``[x, y, z, length, width, height, heading, vx, vy, valid]`` (the scene pickle's
            ``track_infos['trajs']``).
        current_time_index: the current step (10 in WOMD); steps ``0..current_time_index`` are history.
        std, seed, scenario_id: see :func:`history_position_noise`.
        consistent_velocity, velocity_window, dt: add :func:`finite_difference_noise` of the same noise to
            the history ``vx, vy`` (channels 7, 8).

    Returns:
        A new array of the same shape and dtype; channels other than 0, 1 (and 7, 8 with
        ``consistent_velocity``) and every step after ``current_time_index`` are bit-identical to the input.
    """
    trajs = np.asarray(trajs)
    if trajs.ndim != 3 or trajs.shape[-1] != 10:
        raise ValueError(f"perturb_history_positions: trajs must be (num_objects, num_steps, 10), got {trajs.shape}")
    num_hist = int(current_time_index) + 1
    if not 0 < num_hist <= trajs.shape[1]:
        raise ValueError(
            f"perturb_history_positions: current_time_index={current_time_index} is outside the "
            f"{trajs.shape[1]} steps of the tracks"
        )
    out = trajs.copy()
    noise = history_position_noise(trajs.shape[0], num_hist, std, seed, scenario_id)
    valid = trajs[:, :num_hist, 9] > 0
    hist = out[:, :num_hist, 0:2]
    noisy = (hist.astype(np.float64) + noise).astype(trajs.dtype)
    hist[valid] = noisy[valid]
    if consistent_velocity:
        vel = out[:, :num_hist, 7:9]
        noisy_vel = (vel.astype(np.float64) + finite_difference_noise(noise, valid, velocity_window, dt)).astype(
            trajs.dtype
        )
        vel[valid] = noisy_vel[valid]
    return out
