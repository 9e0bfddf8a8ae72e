"""WOMD enum values as the strings and global polyline ids that upstream MTR's pickles use.

The preprocessed pickles store enums as their proto names (e.g. ``'TYPE_VEHICLE'``), and map polyline
channel 6 holds a *global* polyline type id that merges lane, road-line, road-edge, stop-sign,
crosswalk and speed-bump types into one number space. These tables fix both, with exactly the values
upstream MTR uses, so that pickles written by either tool are interchangeable.

Every table is a read-only mapping. The canonical names are upper case; the lower-case aliases at the
bottom carry upstream's module-level names (``object_type``, ``polyline_type``, ...) for code ported
from it.

Global polyline ids (map channel 6):

=========================  ====  ===========================
string                      id    feature
=========================  ====  ===========================
TYPE_UNDEFINED              -1    lane, undefined type
TYPE_FREEWAY                 1    lane
TYPE_SURFACE_STREET          2    lane
TYPE_BIKE_LANE               3    lane
TYPE_UNKNOWN                -1    road line / road edge, unknown
TYPE_BROKEN_SINGLE_WHITE     6    road line
...                          ...  (road lines 6..13, in proto order)
TYPE_ROAD_EDGE_BOUNDARY     15    road edge
TYPE_ROAD_EDGE_MEDIAN       16    road edge
TYPE_STOP_SIGN              17    stop sign (one point)
TYPE_CROSSWALK              18    crosswalk polygon
TYPE_SPEED_BUMP             19    speed bump polygon
=========================  ====  ===========================

Ids 0, 4, 5 and 14 are unused. Driveways (WOMD >= v1.2) have no id: the preprocessing drops them.
"""

from __future__ import annotations

from types import MappingProxyType
from typing import Mapping, Sequence

__all__ = [
    "OBJECT_TYPE",
    "LANE_TYPE",
    "ROAD_LINE_TYPE",
    "ROAD_EDGE_TYPE",
    "SIGNAL_STATE",
    "SIGNAL_STATE_TO_ID",
    "POLYLINE_TYPE",
    "DIFFICULTY_LEVEL",
    "enum_name",
]


def _enumerate_names(names: Sequence[str]) -> Mapping[int, str]:
    return MappingProxyType({value: name for value, name in enumerate(names)})


#: ``Track.object_type`` (scenario.proto ``Track.ObjectType``), value -> name.
OBJECT_TYPE: Mapping[int, str] = _enumerate_names(
    ("TYPE_UNSET", "TYPE_VEHICLE", "TYPE_PEDESTRIAN", "TYPE_CYCLIST", "TYPE_OTHER")
)

#: ``LaneCenter.type`` (map.proto ``LaneCenter.LaneType``), value -> name.
LANE_TYPE: Mapping[int, str] = _enumerate_names(
    ("TYPE_UNDEFINED", "TYPE_FREEWAY", "TYPE_SURFACE_STREET", "TYPE_BIKE_LANE")
)

#: ``RoadLine.type`` and ``BoundarySegment.boundary_type`` (map.proto ``RoadLine.RoadLineType``).
ROAD_LINE_TYPE: Mapping[int, str] = _enumerate_names(
    (
        "TYPE_UNKNOWN",
        "TYPE_BROKEN_SINGLE_WHITE",
        "TYPE_SOLID_SINGLE_WHITE",
        "TYPE_SOLID_DOUBLE_WHITE",
        "TYPE_BROKEN_SINGLE_YELLOW",
        "TYPE_BROKEN_DOUBLE_YELLOW",
        "TYPE_SOLID_SINGLE_YELLOW",
        "TYPE_SOLID_DOUBLE_YELLOW",
        "TYPE_PASSING_DOUBLE_YELLOW",
    )
)

#: ``RoadEdge.type`` (map.proto ``RoadEdge.RoadEdgeType``): a boundary has no traffic beyond it
#: (curb), a median separates opposing traffic.
ROAD_EDGE_TYPE: Mapping[int, str] = _enumerate_names(
    ("TYPE_UNKNOWN", "TYPE_ROAD_EDGE_BOUNDARY", "TYPE_ROAD_EDGE_MEDIAN")
)

#: ``TrafficSignalLaneState.state`` (map.proto): arrow states 1-3, round lights 4-6, flashing 7-8.
SIGNAL_STATE: Mapping[int, str] = _enumerate_names(
    (
        "LANE_STATE_UNKNOWN",
        "LANE_STATE_ARROW_STOP",
        "LANE_STATE_ARROW_CAUTION",
        "LANE_STATE_ARROW_GO",
        "LANE_STATE_STOP",
        "LANE_STATE_CAUTION",
        "LANE_STATE_GO",
        "LANE_STATE_FLASHING_STOP",
        "LANE_STATE_FLASHING_CAUTION",
    )
)

#: Inverse of :data:`SIGNAL_STATE`, name -> value.
SIGNAL_STATE_TO_ID: Mapping[str, int] = MappingProxyType({name: value for value, name in SIGNAL_STATE.items()})

#: ``RequiredPrediction.difficulty`` (the pickles keep the raw int; listed for documentation).
DIFFICULTY_LEVEL: Mapping[int, str] = _enumerate_names(("NONE", "LEVEL_1", "LEVEL_2"))


def _polyline_type_table() -> Mapping[str, int]:
    table = {"TYPE_UNDEFINED": -1, "TYPE_UNKNOWN": -1}
    # Lanes keep their proto value (1..3).
    for value, name in LANE_TYPE.items():
        if value > 0:
            table[name] = value
    # Road lines start at 6 (proto value + 5).
    for value, name in ROAD_LINE_TYPE.items():
        if value > 0:
            table[name] = value + 5
    # Road edges start at 15 (proto value + 14).
    for value, name in ROAD_EDGE_TYPE.items():
        if value > 0:
            table[name] = value + 14
    table["TYPE_STOP_SIGN"] = 17
    table["TYPE_CROSSWALK"] = 18
    table["TYPE_SPEED_BUMP"] = 19
    return MappingProxyType(table)


#: Type string -> global polyline type id stored in map channel 6 (see the module docstring).
POLYLINE_TYPE: Mapping[str, int] = _polyline_type_table()


def enum_name(table: Mapping[int, str], value: int, field: str) -> str:
    """The name of enum ``value`` in ``table``; a clear error for values this table does not know.

    Args:
        table: one of the value -> name tables above.
        value: the raw proto enum value.
        field: the proto field, for the message (e.g. ``"Track.object_type"``).

    Raises:
        ValueError: naming the field, the value and the allowed values.
    """
    try:
        return table[value]
    except KeyError:
        allowed = ", ".join(f"{k}={v}" for k, v in table.items())
        raise ValueError(
            f"{field}: unknown enum value {value!r} (allowed: {allowed}); the data may come from a newer "
            "WOMD release than this code knows"
        ) from None


# Upstream MTR's module-level names, for ported code.
object_type = OBJECT_TYPE
lane_type = LANE_TYPE
road_line_type = ROAD_LINE_TYPE
road_edge_type = ROAD_EDGE_TYPE
signal_state = SIGNAL_STATE
signal_state_to_id = SIGNAL_STATE_TO_ID
polyline_type = POLYLINE_TYPE
