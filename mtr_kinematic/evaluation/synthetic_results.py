"""Alias of :mod:`mtr_kinematic.testing.results` (synthetic ``result.pkl`` contents for tests and benchmarks),
kept for the import path ``mtr_kinematic.evaluation.synthetic_results`` that tests, benchmarks and docs named
earlier; import from ``mtr_kinematic.testing`` in new code.
"""
from __future__ import annotations

from mtr_kinematic.testing.results import synthetic_predictions, synthetic_result, synthetic_track

__all__ = ["synthetic_result", "synthetic_track", "synthetic_predictions"]
