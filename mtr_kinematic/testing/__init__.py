"""Test fixtures that need no data: random MTR batches, intention-point files and ``result.pkl`` contents.

- :mod:`.batches`: :func:`make_random_batch` (a collated ``batch_dict`` as the dataset makes it),
  :func:`num_agent_attributes`, :data:`MAP_TYPE_IDS`, :data:`WOMD_PREDICTED_TYPES`;
- :mod:`.intention_points`: :func:`write_random_intention_points` (upstream's pickle format);
- :mod:`.results`: :func:`synthetic_result`, :func:`synthetic_track`, :func:`synthetic_predictions`;
- :mod:`.stepwise`: :func:`~.stepwise.rollout_stepwise`, the per-step oracle of the kinematic rollouts.

Nothing here imports TensorFlow.
"""

from __future__ import annotations

from .batches import MAP_TYPE_IDS, WOMD_PREDICTED_TYPES, make_random_batch, num_agent_attributes
from .intention_points import write_random_intention_points
from .results import synthetic_predictions, synthetic_result, synthetic_track

__all__ = [
    "WOMD_PREDICTED_TYPES",
    "MAP_TYPE_IDS",
    "make_random_batch",
    "num_agent_attributes",
    "write_random_intention_points",
    "synthetic_result",
    "synthetic_track",
    "synthetic_predictions",
]
