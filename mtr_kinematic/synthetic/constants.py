"""Constants of the synthetic scenarios: WOMD's time axis, the splits and presets, the proto enum values
of the object types, and the bounds the simulated vehicle controllers keep.
"""

from __future__ import annotations

from waymo_open_dataset.protos import map_pb2, scenario_pb2

NUM_STEPS = 91
CURRENT_TIME_INDEX = 10
DT = 0.1
SPLITS = ("training", "validation", "testing")
PRESETS = ("womd", "simple")
POINT_SPACING = 0.5  # metres between map polyline points (upper bound)
MAX_TRACKS_TO_PREDICT = 8


# Proto enum values (WOMD).
VEHICLE = scenario_pb2.Track.TYPE_VEHICLE
PEDESTRIAN = scenario_pb2.Track.TYPE_PEDESTRIAN
CYCLIST = scenario_pb2.Track.TYPE_CYCLIST
LANE_SURFACE = map_pb2.LaneCenter.TYPE_SURFACE_STREET
LANE_FREEWAY = map_pb2.LaneCenter.TYPE_FREEWAY


# Bounds the vehicle controllers enforce (also checked by the tests).
MAX_ACCEL = 3.0  # m/s^2
MAX_DECEL = 7.0  # m/s^2
MAX_STEER = 0.6  # rad
MAX_STEER_RATE = 1.0  # rad/s
LATERAL_ACCEL = 2.5  # m/s^2, comfortable lateral acceleration used for curve speeds
