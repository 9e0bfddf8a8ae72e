""":func:`generate_scenario`: one synthetic WOMD scenario by seed, index, split and preset."""

from __future__ import annotations

from typing import Any

import numpy as np
from waymo_open_dataset.protos import scenario_pb2

from .city import generate_city_scenario
from .constants import PRESETS, SPLITS
from .realism import REALISM_LEVELS, MotionRealism
from .simple import generate_simple_scenario


def check_split(split: str) -> None:
    """Raise ``ValueError`` unless ``split`` is one of ``SPLITS``."""
    if split not in SPLITS:
        raise ValueError(f"split={split!r} is not one of {SPLITS}")


def check_realism(preset: str, realism: Any) -> MotionRealism:
    """The :class:`MotionRealism` that ``realism`` names (None: ``REALISM_LEVELS["womd"]``) after checking ``preset``.

    Raises ``ValueError`` for an unknown preset or level name, ``TypeError`` for anything else than None, a name or a
    ``MotionRealism``.
    """
    if preset not in PRESETS:
        raise ValueError(f"preset={preset!r} is not one of {PRESETS}")
    if realism is None:
        return REALISM_LEVELS["womd"]
    if isinstance(realism, str):
        if realism not in REALISM_LEVELS:
            raise ValueError(f"realism={realism!r} is not one of {tuple(REALISM_LEVELS)}")
        return REALISM_LEVELS[realism]
    if not isinstance(realism, MotionRealism):
        raise TypeError(f"realism must be None, a name in REALISM_LEVELS or a MotionRealism, got {type(realism)}")
    return realism


def generate_scenario(
    seed: int, index: int, split: str = "training", preset: str = "womd", realism: Any = None
) -> scenario_pb2.Scenario:
    """One synthetic WOMD scenario.

    Args:
        seed: dataset seed; with ``index`` it fixes the scenario completely.
        index: scenario index within the dataset (>= 0).
        split: ``"training"`` / ``"validation"`` (full 91-step tracks) or ``"testing"`` (the same
            91 states per track, but every state after ``current_time_index`` 10 is invalid and zeroed,
            as in WOMD's test set, whose future is withheld).
        preset: ``"womd"`` (default: city networks, WOMD-like density, parked traffic and observation
            noise, :mod:`mtr_kinematic.synthetic.city`) or ``"simple"`` (one road or intersection,
            bicycle-model vehicles, no noise; small and fast, for tests).
        realism: motion/observation knobs of the ``"womd"`` preset: None (the default level), a name of
            ``realism.REALISM_LEVELS`` (``"clean"``, ``"womd"``, ``"noisy"``) or a
            ``realism.MotionRealism``; ignored by ``"simple"``.

    Returns:
        A ``scenario_pb2.Scenario`` in a world frame (metres, rad), see the module docstring.
    """
    check_split(split)
    realism = check_realism(preset, realism)
    if index < 0 or seed < 0:
        raise ValueError(f"seed and index must be >= 0, got seed={seed}, index={index}")
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, int(seed) >> 32, int(index)])
    if preset == "womd":
        return generate_city_scenario(seed, index, split, rng, realism)
    return generate_simple_scenario(seed, index, split, rng)
