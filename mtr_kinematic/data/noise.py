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
* Not perturbed: ``z``, box sizes, heading, the velocity channels (WOMD reports velocity as its own
  field, so it is not recomputed from the noisy positions) and hence the acceleration channels derived
  from it; validity; every future step; ``center_gt_trajs_src`` (the clean world track used as the
  evaluation ground truth). The future/GT *world* positions are never touched; in the agent frame the
  GT is the clean future expressed in the (perturbed, by default) frame.
* Deterministic per scenario: the noise of a scenario depends only on ``SEED`` and its
  ``scenario_id`` (not on the worker, the batch or the sample order), see :func:`scenario_seed_sequence`.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

ALLOWED_KEYS: tuple[str, ...] = ("ENABLED", "STD", "SEED", "KEEP_CLEAN_FRAME")


@dataclass(frozen=True)
class InputNoiseConfig:
    """Parsed ``DATA_CONFIG.INPUT_NOISE``.

    Attributes:
        enabled: ``ENABLED`` (default ``False``).
        std: ``STD``, the noise standard deviation sigma in metres (default ``1.0``, the paper's value).
        seed: ``SEED``, a non-negative int combined with each ``scenario_id`` (default ``0``).
        keep_clean_frame: ``KEEP_CLEAN_FRAME`` (default ``False``): build the agent frame from the
            clean current state instead of the perturbed one.
    """

    enabled: bool = False
    std: float = 1.0
    seed: int = 0
    keep_clean_frame: bool = False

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
        keep = section.get("KEEP_CLEAN_FRAME", False)
        if not isinstance(keep, (bool, np.bool_)):
            raise TypeError(f"DATA_CONFIG.INPUT_NOISE.KEEP_CLEAN_FRAME must be True or False, got {keep!r}")
        return cls(enabled=bool(enabled), std=float(std), seed=int(seed), keep_clean_frame=bool(keep))


def scenario_seed_sequence(seed: int, scenario_id: str) -> np.random.SeedSequence:
    """A ``SeedSequence`` from ``seed`` and a stable (SHA-256) hash of ``scenario_id``.

    Python's ``hash`` is salted per process, so it is not used; the result is identical in every
    process, worker and run.
    """
    digest = hashlib.sha256(str(scenario_id).encode("utf-8")).digest()
    words = np.frombuffer(digest, dtype="<u4").tolist()
    return np.random.SeedSequence([int(seed), *words])


def history_position_noise(
    num_objects: int, num_steps: int, std: float, seed: int, scenario_id: str
) -> np.ndarray:
    """The noise of one scenario: ``(num_objects, num_steps, 2)`` float64, ``N(0, std^2)``, metres.

    Entry ``[i, t]`` belongs to track ``i`` (the scene pickle's track order) at history step ``t``.
    """
    rng = np.random.default_rng(scenario_seed_sequence(seed, scenario_id))
    return rng.standard_normal((int(num_objects), int(num_steps), 2)) * float(std)


def perturb_history_positions(
    trajs: np.ndarray, current_time_index: int, std: float, seed: int, scenario_id: str
) -> np.ndarray:
    """Return a copy of ``trajs`` with noisy history ``x, y`` at valid steps.

    Args:
        trajs: ``(num_objects, num_steps, 10)`` float32 world-frame tracks
            ``[x, y, z, length, width, height, heading, vx, vy, valid]`` (the scene pickle's
            ``track_infos['trajs']``).
        current_time_index: the current step (10 in WOMD); steps ``0..current_time_index`` are history.
        std, seed, scenario_id: see :func:`history_position_noise`.

    Returns:
        A new array of the same shape and dtype; channels other than 0, 1 and every step after
        ``current_time_index`` are bit-identical to the input.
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
    return out
