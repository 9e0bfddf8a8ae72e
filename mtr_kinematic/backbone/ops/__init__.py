"""Pure-PyTorch replacements for MTR's two compiled CUDA ops (kNN and local attention), and the decoder's
waypoint-to-polyline distances."""

from .knn import batch_offsets_from_counts, knn_batch_mlogk, knn_dense, knn_stacked
from .local_attention import (
    DENSE_RATIO,
    LocalAttentionKernel,
    attention_value_computation,
    attention_weight_computation,
    choose_kernel,
    local_attention_values,
    local_attention_weights,
)
from .point_distance import min_waypoint_distance, nearest_set_to_waypoints, nearest_to_waypoints

__all__ = [
    "DENSE_RATIO",
    "LocalAttentionKernel",
    "attention_value_computation",
    "attention_weight_computation",
    "batch_offsets_from_counts",
    "choose_kernel",
    "knn_batch_mlogk",
    "knn_dense",
    "knn_stacked",
    "local_attention_values",
    "local_attention_weights",
    "min_waypoint_distance",
    "nearest_set_to_waypoints",
    "nearest_to_waypoints",
]
