"""The test helpers, in one place (tests, benchmarks and tools import them from here; ``tests/`` holds tests only).

Fixtures that need no data:

- :mod:`.batches`: :func:`make_random_batch` (a collated ``batch_dict`` as the dataset makes it),
  :func:`num_agent_attributes`, :data:`MAP_TYPE_IDS`, :data:`WOMD_PREDICTED_TYPES`;
- :mod:`.intention_points`: :func:`write_random_intention_points` (upstream's pickle format);
- :mod:`.results`: :func:`synthetic_result`, :func:`synthetic_track`, :func:`synthetic_predictions`;
- :mod:`.stepwise`: :func:`~.stepwise.rollout_stepwise`, the per-step oracle of the kinematic rollouts.

Helpers of particular tests (imported by their module name; not re-exported here):

- :mod:`.kernel_paths`: one model run per kernel path and its comparison (tests/test_kernels.py, test_cuda.py);
- :mod:`.launchers`: a tiny synthetic workspace and the launchers' argument lists, run as subprocesses;
- :mod:`.upstream`: upstream MTR importable on the CPU (stand-ins for its two compiled ops), its 2M config;
- :mod:`.womd_predictions`: prediction dicts from the real WOMD scenario in ``../shared`` (the evaluation tests);
- :mod:`.fingerprints`: float-tolerant fingerprints of synthetic scenarios (the generator's regression test).

Nothing here imports TensorFlow on import.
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
