"""Distance from every map point to the nearest waypoint of every query trajectory (map collection).

MTR's decoder collects, for every motion query, the map polylines closest to any waypoint of the
query's current trajectory: ``min_t ||waypoint_t - centre_p||`` for all (query, polyline) pairs. Written
as one broadcast (upstream's way) this materialises an ``(N, Q, P, T, 2)`` difference tensor and an
``(N, Q, P, T)`` norm tensor (hundreds of MiB at MTR's sizes) and is bound by memory traffic.

The forms (:mod:`..kernels`): ``reference`` (here) upstream's expression, the ``(N, Q, P, T)`` norms of the
broadcast difference, then the minimum over T, and ``topk`` of those for the nearest points; ``device``
(:mod:`..kernels.device.point_distance`) ``torch.cdist`` in its exact mode on the whole batch, then ``topk``; ``cpu``
(:mod:`..kernels.cpu.point_distance`) cache-sized blocks and a ranking whose set is proven exact. Every form returns
the set of points exact distances give (ties at the k-th place aside: ``torch.topk``'s choice)."""

from __future__ import annotations

import torch

from ..kernels import form, register_form, resolve_path
from ._compat import autocast_off, eager_only

__all__ = [
    "min_waypoint_distance",
    "nearest_by_distance",
    "nearest_set_by_distance",
    "nearest_set_to_waypoints",
    "nearest_to_waypoints",
    "waypoint_distance",
]


def _common_precision(waypoints: torch.Tensor, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Both inputs detached, contiguous, in their promoted dtype and at least float32 (16-bit waypoints come
    from autocast regions)."""
    dtype = torch.promote_types(waypoints.dtype, points.dtype)
    if dtype in (torch.float16, torch.bfloat16):
        dtype = torch.float32
    return waypoints.detach().to(dtype).contiguous(), points.detach().to(dtype).contiguous()


@register_form("waypoint_distance", "reference")
def waypoint_distance(waypoints: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """The op ``waypoint_distance`` (what :func:`min_waypoint_distance` runs on inputs checked, non-empty and in
    their common precision; no gradient): ``(N, Q, T, 2)``, ``(N, P, 2)`` -> ``(N, Q, P)``, upstream's expression."""
    return torch.linalg.vector_norm(waypoints[:, :, None, :, :] - points[:, None, :, None, :], dim=-1).amin(dim=-1)


@register_form("nearest_to_waypoints", "reference")
def nearest_by_distance(waypoints: torch.Tensor, points: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The op ``nearest_to_waypoints``: ``topk`` of :func:`waypoint_distance` (ascending)."""
    return waypoint_distance(waypoints, points).topk(k, dim=-1, largest=False)


@register_form("nearest_set_to_waypoints", "reference")
def nearest_set_by_distance(
    waypoints: torch.Tensor, points: torch.Tensor, k: int, max_distance: float | None
) -> torch.Tensor:
    """The op ``nearest_set_to_waypoints``: :func:`nearest_by_distance`'s indices, -1 beyond ``max_distance``."""
    dist, idx = nearest_by_distance(waypoints, points, k)
    return idx if max_distance is None else idx.masked_fill_(dist > max_distance, -1)


@eager_only  # data-dependent shapes and Python loops: always eager (a graph break)
def min_waypoint_distance(waypoints: torch.Tensor, points: torch.Tensor, kernels: str = "auto") -> torch.Tensor:
    """For every query and point, the Euclidean distance to the query's nearest waypoint.

    Args:
        waypoints: ``(N, Q, T, 2)`` float, T waypoints (x, y) of each of Q queries per sample.
        points: ``(N, P, 2)`` float, P points (x, y) per sample, same frame and unit.
        kernels: the requested kernel path (one of :data:`..kernels.KERNELS`).

    Returns:
        ``(N, Q, P)``: ``min_t ||waypoints[n, q, t] - points[n, p]||``, same dtype. No gradient.
    """
    if waypoints.dim() != 4 or waypoints.shape[-1] != 2 or points.dim() != 3 or points.shape[-1] != 2:
        raise ValueError(
            f"min_waypoint_distance: waypoints must be (N, Q, T, 2) and points (N, P, 2), got "
            f"{tuple(waypoints.shape)} and {tuple(points.shape)}"
        )
    if waypoints.shape[0] != points.shape[0]:
        raise ValueError(
            f"min_waypoint_distance: {waypoints.shape[0]} waypoint samples vs {points.shape[0]} point samples"
        )
    n, q, t, _ = waypoints.shape
    p = points.shape[1]
    path = resolve_path(kernels, waypoints)
    with torch.no_grad(), autocast_off(waypoints.device.type):
        waypoints, points = _common_precision(waypoints, points)
        out = waypoints.new_empty(n, q, p)
        if n == 0 or q == 0 or p == 0:
            return out
        if t == 0:
            raise ValueError("min_waypoint_distance: every query needs at least one waypoint (T >= 1)")
        return form("waypoint_distance", path)(waypoints, points)


def _check_nearest_args(name: str, waypoints: torch.Tensor, points: torch.Tensor, k: int) -> None:
    if waypoints.dim() != 4 or waypoints.shape[-1] != 2 or points.dim() != 3 or points.shape[-1] != 2:
        raise ValueError(
            f"{name}: waypoints must be (N, Q, T, 2) and points (N, P, 2), got "
            f"{tuple(waypoints.shape)} and {tuple(points.shape)}"
        )
    num_points = points.shape[1]
    if not 1 <= k <= num_points:
        raise ValueError(f"{name}: k must be in [1, {num_points}] (the number of points), got {k}")
    if waypoints.shape[2] == 0:
        raise ValueError(f"{name}: every query needs at least one waypoint (T >= 1)")


@eager_only  # data-dependent shapes and Python loops: always eager (a graph break)
def nearest_to_waypoints(
    waypoints: torch.Tensor, points: torch.Tensor, k: int, kernels: str = "auto"
) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` points nearest to any waypoint of each query (MTR's dynamic map collection).

    Args:
        waypoints: ``(N, Q, T, 2)`` float, T >= 1.
        points: ``(N, P, 2)`` float.
        k: points per query, ``1 <= k <= P``.
        kernels: the requested kernel path (one of :data:`..kernels.KERNELS`).

    Returns:
        ``(distances (N, Q, k), indices (N, Q, k) int64)``, ascending; the index set is exactly the top-k
        of :func:`min_waypoint_distance` (distances within a few ulps of it; see the module docstring for
        how the set is proven). No gradient. Where only the set is needed, :func:`nearest_set_to_waypoints`
        skips the chosen points' distances and the sort.
    """
    _check_nearest_args("nearest_to_waypoints", waypoints, points, k)
    path = resolve_path(kernels, waypoints)
    with torch.no_grad(), autocast_off(waypoints.device.type):
        waypoints, points = _common_precision(waypoints, points)
        return form("nearest_to_waypoints", path)(waypoints, points, k)


@eager_only  # data-dependent shapes and Python loops: always eager (a graph break)
def nearest_set_to_waypoints(
    waypoints: torch.Tensor,
    points: torch.Tensor,
    k: int,
    max_distance: float | None = None,
    kernels: str = "auto",
) -> torch.Tensor:
    """The *set* of :func:`nearest_to_waypoints` (what the decoder's map collection needs: it sorts the
    indices itself), without computing the chosen points' distances.

    The set is proven from the ranking's bounds alone: a query's set stands where every chosen point's upper
    bound (``approx + bound``) is below every other point's lower bound; elsewhere the row is recomputed
    with :func:`min_waypoint_distance`. So the set is the one :func:`nearest_to_waypoints` returns (ties at
    the k-th place aside: ``torch.topk``'s choice in both).

    Args:
        waypoints: ``(N, Q, T, 2)`` float, T >= 1.
        points: ``(N, P, 2)`` float.
        k: points per query, ``1 <= k <= P``.
        max_distance: when given, chosen points whose distance exceeds it are returned as -1 (as
            ``idx.masked_fill(dist > max_distance, -1)`` on :func:`nearest_to_waypoints`' output; decided from
            the bounds, the exact distance computed where they do not decide).
        kernels: the requested kernel path (one of :data:`..kernels.KERNELS`).

    Returns:
        ``(N, Q, k)`` int64 indices into ``points``, in no particular order. No gradient.
    """
    _check_nearest_args("nearest_set_to_waypoints", waypoints, points, k)
    path = resolve_path(kernels, waypoints)
    with torch.no_grad(), autocast_off(waypoints.device.type):
        waypoints, points = _common_precision(waypoints, points)
        return form("nearest_set_to_waypoints", path)(waypoints, points, k, max_distance)
