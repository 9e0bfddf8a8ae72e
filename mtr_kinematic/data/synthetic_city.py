"""Alias of the ``"womd"`` preset's public names, kept for the import path issues and docs gave.

The code lives in the :mod:`mtr_kinematic.data.synthetic` package (:mod:`~mtr_kinematic.data.synthetic.realism`,
:mod:`~mtr_kinematic.data.synthetic.city_network`, :mod:`~mtr_kinematic.data.synthetic.city`, ...); import
from there in new code.
"""
from __future__ import annotations

from mtr_kinematic.data.synthetic import (MAX_TRACKS, MIN_TRACKS, REALISM_LEVELS, SCENE_RANGES, City, MotionRealism,
                                          build_city, generate_city_scenario)

__all__ = ["MotionRealism", "REALISM_LEVELS", "MIN_TRACKS", "MAX_TRACKS", "SCENE_RANGES", "generate_city_scenario",
           "build_city", "City"]
