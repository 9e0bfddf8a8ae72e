"""Synthetic WOMD ``Scenario`` protos, deterministic by seed (no TensorFlow).

:func:`generate_scenario` ``(seed, index, split, preset, realism)`` builds one scenario;
:func:`write_synthetic_shards` writes many into WOMD-named TFRecord shards. Two presets:

- ``"womd"`` (default): WOMD-like city scenes -- several connected intersections, parking, 60-250 tracks,
  observation noise (the ``realism`` argument: :class:`MotionRealism` or a name of :data:`REALISM_LEVELS`);
  sized against real WOMD with ``tools/womd_stats.py``.
- ``"simple"``: one road or intersection, bicycle-model vehicles, no noise; small and fast, for tests.

Every scenario follows WOMD's field conventions:

- 91 steps at 10 Hz (``timestamps_seconds`` = 0.0, 0.1, ..., 9.0), ``current_time_index`` = 10.
- World frame, metres; ``heading`` in rad (world frame, wrapped to [-pi, pi)); ``velocity_x/y`` in m/s
  (world frame); box ``length/width/height`` per object type; ``center_z`` = ground + height / 2.
- Invalid states are all-zero with ``valid = False``; the ``testing`` split has no valid state after step 10.
- Map features sampled at <= 0.5 m spacing: lane centres (with entry/exit lanes, left/right neighbours
  and boundaries), road lines, road edges, crosswalk polygons, stop signs, speed bumps, driveways and
  traffic-light ``dynamic_map_states`` (one per step, 91) at signalised intersections.
- The SDC is a vehicle valid at all 91 steps; 1 to 8 ``tracks_to_predict`` of mixed types (valid at step 10
  and for most of the future); ``objects_of_interest`` (0 or 2 ids).

Determinism: every scenario draws from ``numpy.random.default_rng([seed, index])``, so
``generate_scenario(seed, index)`` is independent of the order and the process in which scenarios are
made, and :func:`write_synthetic_shards` gives byte-identical shards for any worker count.

Modules (each imports only the ones above it in this list):

- :mod:`.constants`: time axis, splits, presets, object types, controller bounds;
- :mod:`.geometry`: polyline geometry (local frame);
- :mod:`.map_builder`: lanes, two-way roads, the map-feature collector;
- :mod:`.agents`: a track before it is written, box sizes;
- :mod:`.signals`: two-phase traffic-light cycles;
- :mod:`.proto_writer`: a local-frame scene -> ``Scenario`` proto (world placement, wire format);
- :mod:`.simple_layouts`, :mod:`.simple_traffic`, :mod:`.simple`: the ``"simple"`` preset;
- :mod:`.realism`: the ``"womd"`` preset's motion / observation knobs;
- :mod:`.city_network`, :mod:`.city_traffic`, :mod:`.city_agents`, :mod:`.observation`, :mod:`.city`: the
  ``"womd"`` preset;
- :mod:`.generator`: :func:`generate_scenario`;
- :mod:`.shards`: :func:`write_synthetic_shards`, :func:`shard_file_names`;
- :mod:`.workspace`: :func:`~.workspace.build_synthetic_workspace`, a generated set preprocessed and clustered, ready
  to train (not imported by this package: it loads the preprocessing on use).

The data flows one way: this package uses :mod:`mtr_kinematic.data`'s writers and preprocessing
(:mod:`.shards` the TFRecord writer, :mod:`.workspace` the preprocessing and intention points), and
:mod:`mtr_kinematic.data` never imports it.
"""

from __future__ import annotations

from .city import MAX_TRACKS, MIN_TRACKS, SCENE_RANGES, generate_city_scenario
from .city_network import City, build_city
from .constants import (
    CURRENT_TIME_INDEX,
    CYCLIST,
    DT,
    LATERAL_ACCEL,
    MAX_ACCEL,
    MAX_DECEL,
    MAX_STEER,
    MAX_STEER_RATE,
    MAX_TRACKS_TO_PREDICT,
    NUM_STEPS,
    PEDESTRIAN,
    POINT_SPACING,
    PRESETS,
    SPLITS,
    VEHICLE,
)
from .generator import generate_scenario
from .proto_writer import scenario_id_for
from .realism import REALISM_LEVELS, MotionRealism
from .shards import shard_file_names, write_synthetic_shards

__all__ = [
    "NUM_STEPS",
    "CURRENT_TIME_INDEX",
    "DT",
    "SPLITS",
    "PRESETS",
    "POINT_SPACING",
    "MAX_TRACKS_TO_PREDICT",
    "VEHICLE",
    "PEDESTRIAN",
    "CYCLIST",
    "MAX_ACCEL",
    "MAX_DECEL",
    "MAX_STEER",
    "MAX_STEER_RATE",
    "LATERAL_ACCEL",
    "MIN_TRACKS",
    "MAX_TRACKS",
    "SCENE_RANGES",
    "MotionRealism",
    "REALISM_LEVELS",
    "City",
    "build_city",
    "generate_scenario",
    "generate_city_scenario",
    "scenario_id_for",
    "write_synthetic_shards",
    "shard_file_names",
]
