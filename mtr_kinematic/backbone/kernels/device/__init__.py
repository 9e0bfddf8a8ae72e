"""The ``device`` forms of the backbone's ops (what a GPU runs; any device): whole-batch vectorised ops, few kernel
launches, host synchronisations only where an output shape depends on the data, blocks of whole samples only where
a batch's temporaries exceed a share of the device's memory (:mod:`.blocks`). One module per op; importing the
package registers them (:func:`..register_form`)."""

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
