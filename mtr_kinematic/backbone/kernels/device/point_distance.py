"""The ``device`` forms of the waypoint distances: ``torch.cdist`` in its exact (elementwise, ``sqrt(dx*dx + dy*dy)``)
mode on ``(N, Q * T, 2)`` x ``(N, P, 2)``, then the minimum over T: the reference's values without its
``(N, Q, P, T, 2)`` difference, in blocks of whole samples (:func:`.blocks.sample_blocks`; one block unless the
batch's ``(Q * T, P)`` distances exceed the device's share); the nearest points by one ``topk`` (no bounds, no host
sync)."""

from __future__ import annotations

import torch

from .. import register_form
from .blocks import sample_blocks

__all__ = ["nearest_set_to_waypoints", "nearest_to_waypoints", "waypoint_distance"]


@register_form("waypoint_distance", "device")
def waypoint_distance(waypoints: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """``(N, Q, T, 2)``, ``(N, P, 2)`` -> ``(N, Q, P)``, the minimum over T of the exact ``cdist``."""
    n, q, t, _ = waypoints.shape
    p = points.shape[1]
    parts = []
    for s0, s1 in sample_blocks(n, q * t * p * waypoints.element_size(), waypoints.device):
        d = torch.cdist(
            waypoints[s0:s1].reshape(s1 - s0, q * t, 2), points[s0:s1], compute_mode="donot_use_mm_for_euclid_dist"
        )
        parts.append(d.view(s1 - s0, q, t, p).amin(dim=2))
    return parts[0] if len(parts) == 1 else torch.cat(parts, dim=0)


@register_form("nearest_to_waypoints", "device")
def nearest_to_waypoints(waypoints: torch.Tensor, points: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``topk`` of :func:`waypoint_distance` (ascending)."""
    return waypoint_distance(waypoints, points).topk(k, dim=-1, largest=False)


@register_form("nearest_set_to_waypoints", "device")
def nearest_set_to_waypoints(
    waypoints: torch.Tensor, points: torch.Tensor, k: int, max_distance: float | None
) -> torch.Tensor:
    """:func:`nearest_to_waypoints`' indices, -1 beyond ``max_distance``."""
    dist, idx = nearest_to_waypoints(waypoints, points, k)
    return idx if max_distance is None else idx.masked_fill_(dist > max_distance, -1)
