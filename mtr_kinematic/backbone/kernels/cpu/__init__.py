"""The ``cpu`` forms of the backbone's ops (CPU tensors only): cache-sized blocks, work spread over the threads
(:mod:`.threads`), hand-written backward passes, recomputation, 1-byte dropout masks. One module per op; importing
the package registers them (:func:`..register_form`)."""

from . import checks, dropout, feed_forward, knn, local_attention, map_collection, point_distance, polyline, rows

__all__ = [
    "checks",
    "dropout",
    "feed_forward",
    "knn",
    "local_attention",
    "map_collection",
    "point_distance",
    "polyline",
    "rows",
]
