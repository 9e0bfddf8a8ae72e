"""Distance from every map point to the nearest waypoint of every query trajectory (map collection).

MTR's decoder collects, for every motion query, the map polylines closest to any waypoint of the
query's current trajectory: ``min_t ||waypoint_t - centre_p||`` for all (query, polyline) pairs. Written
as one broadcast (upstream's way) this materialises an ``(N, Q, P, T, 2)`` difference tensor and an
``(N, Q, P, T)`` norm tensor (hundreds of MiB at MTR's sizes) and is bound by memory traffic.

Here the pairs are visited in blocks of a few queries of one sample (or a few whole samples when
trajectories are short), each block through ``torch.cdist`` in its exact (non matrix-product) mode,
which computes ``sqrt(dx*dx + dy*dy)`` without temporaries; a block holds about ``_BLOCK_ELEMS`` floats
and stays in cache. The values are bit-identical to ``torch.linalg.vector_norm(diff, dim=-1)`` of the
broadcast difference (tested), so the polylines a query collects are exactly upstream's, ties included.

:func:`nearest_to_waypoints` (what the decoder calls) is faster still: it ranks the pairs by a running
minimum over the waypoints of ``dx*dx + dy*dy`` on cache-sized blocks (a few ulps from the exact
values) and then proves the selection exact: wherever the k-th and (k+1)-th smallest values of a query
are not separated by far more than that rounding, the query's row is recomputed with
:func:`min_waypoint_distance`. So the *set* of returned indices is always the one exact distances give;
only the order of exactly equal distances at the k-th place is up to ``torch.topk`` (as upstream).
"""
from __future__ import annotations

import torch

from ._threads import spread_blocks
from ._compat import eager_only, smallest_k

__all__ = ["min_waypoint_distance", "nearest_to_waypoints"]

#: Floats in one (rows x points) distance block.
_BLOCK_ELEMS = 1 << 18


def _common_precision(waypoints: torch.Tensor, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Both inputs detached, contiguous, in their promoted dtype and at least float32 (16-bit waypoints come
    from autocast regions)."""
    dtype = torch.promote_types(waypoints.dtype, points.dtype)
    if dtype in (torch.float16, torch.bfloat16):
        dtype = torch.float32
    return waypoints.detach().to(dtype).contiguous(), points.detach().to(dtype).contiguous()


@eager_only  # data-dependent shapes and Python loops: always eager (a graph break)
def min_waypoint_distance(waypoints: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """For every query and point, the Euclidean distance to the query's nearest waypoint.

    Args:
        waypoints: ``(N, Q, T, 2)`` float, T waypoints (x, y) of each of Q queries per sample.
        points: ``(N, P, 2)`` float, P points (x, y) per sample, same frame and unit.

    Returns:
        ``(N, Q, P)``: ``min_t ||waypoints[n, q, t] - points[n, p]||``, same dtype. No gradient.
    """
    if waypoints.dim() != 4 or waypoints.shape[-1] != 2 or points.dim() != 3 or points.shape[-1] != 2:
        raise ValueError(f"min_waypoint_distance: waypoints must be (N, Q, T, 2) and points (N, P, 2), got "
                         f"{tuple(waypoints.shape)} and {tuple(points.shape)}")
    if waypoints.shape[0] != points.shape[0]:
        raise ValueError(f"min_waypoint_distance: {waypoints.shape[0]} waypoint samples vs {points.shape[0]} point samples")
    n, q, t, _ = waypoints.shape
    p = points.shape[1]
    with torch.no_grad(), torch.autocast(waypoints.device.type, enabled=False):
        waypoints, points = _common_precision(waypoints, points)
        out = waypoints.new_empty(n, q, p)
        if n == 0 or q == 0 or p == 0:
            return out
        if t == 0:
            raise ValueError("min_waypoint_distance: every query needs at least one waypoint (T >= 1)")
        per_sample = q * t * p
        if per_sample <= _BLOCK_ELEMS:  # short trajectories: several whole samples per block
            step = max(1, _BLOCK_ELEMS // per_sample)
            for s0 in range(0, n, step):
                s1 = min(n, s0 + step)
                d = torch.cdist(waypoints[s0:s1].view(s1 - s0, q * t, 2), points[s0:s1],
                                compute_mode="donot_use_mm_for_euclid_dist")
                torch.amin(d.view(s1 - s0, q, t, p), dim=2, out=out[s0:s1])
            return out
        rows = max(1, _BLOCK_ELEMS // (t * p))  # queries per block
        for s in range(n):
            for r0 in range(0, q, rows):
                r1 = min(q, r0 + rows)
                d = torch.cdist(waypoints[s, r0:r1].reshape((r1 - r0) * t, 2), points[s],
                                compute_mode="donot_use_mm_for_euclid_dist")
                torch.amin(d.view(r1 - r0, t, p), dim=1, out=out[s, r0:r1])
        return out


#: Relative separation (in units of the dtype's epsilon) above which the fast ranking is provably exact.
_SEPARATION_EPS = 64.0


def _min_squared_blocked(waypoints: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """``(N, Q, T, 2)``, ``(N, P, 2)`` -> ``(N, Q, P)`` running ``min_t (dx*dx + dy*dy)`` on cache-sized blocks,
    spread over the intra-op threads (:func:`._threads.spread_blocks`; each block writes its own rows)."""
    n, q, t, _ = waypoints.shape
    p = points.shape[1]
    out = waypoints.new_empty(n, q, p)
    px, py = points[:, None, :, 0], points[:, None, :, 1]  # (N, 1, P)
    per_sample = q * p
    if per_sample <= _BLOCK_ELEMS:
        blocks = [(s0, min(n, s0 + max(1, _BLOCK_ELEMS // per_sample)), 0, q) for s0 in range(0, n, max(1, _BLOCK_ELEMS // per_sample))]
    else:
        rows = max(1, _BLOCK_ELEMS // p)
        blocks = [(s, s + 1, r0, min(q, r0 + rows)) for s in range(n) for r0 in range(0, q, rows)]
    def run(part):
        for s0, s1, r0, r1 in part:
            w = waypoints[s0:s1, r0:r1]  # (n, r, T, 2)
            best = out[s0:s1, r0:r1]
            dx = torch.empty_like(best)
            dy = torch.empty_like(best)
            for step in range(t):
                torch.sub(w[:, :, step, 0:1], px[s0:s1], out=dx).mul_(dx)
                torch.sub(w[:, :, step, 1:2], py[s0:s1], out=dy).mul_(dy)
                dx.add_(dy)
                if step == 0:
                    best.copy_(dx)
                else:
                    torch.minimum(best, dx, out=best)

    spread_blocks(run, blocks, enabled=waypoints.device.type == "cpu")
    return out


@eager_only  # data-dependent shapes and Python loops: always eager (a graph break)
def nearest_to_waypoints(waypoints: torch.Tensor, points: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` points nearest to any waypoint of each query (MTR's dynamic map collection).

    Args:
        waypoints: ``(N, Q, T, 2)`` float, T >= 1.
        points: ``(N, P, 2)`` float.
        k: points per query, ``1 <= k <= P``.

    Returns:
        ``(distances (N, Q, k), indices (N, Q, k) int64)``, ascending; the index set is exactly the top-k
        of :func:`min_waypoint_distance` (distances within a few ulps of it). No gradient.
    """
    if waypoints.dim() != 4 or waypoints.shape[-1] != 2 or points.dim() != 3 or points.shape[-1] != 2:
        raise ValueError(f"nearest_to_waypoints: waypoints must be (N, Q, T, 2) and points (N, P, 2), got "
                         f"{tuple(waypoints.shape)} and {tuple(points.shape)}")
    num_points = points.shape[1]
    if not 1 <= k <= num_points:
        raise ValueError(f"nearest_to_waypoints: k must be in [1, {num_points}] (the number of points), got {k}")
    if waypoints.shape[2] == 0:
        raise ValueError("nearest_to_waypoints: every query needs at least one waypoint (T >= 1)")
    with torch.no_grad(), torch.autocast(waypoints.device.type, enabled=False):
        waypoints, points = _common_precision(waypoints, points)
        approx = _min_squared_blocked(waypoints, points).sqrt_()
        if k == num_points:
            return smallest_k(approx, k)  # distances: >= 0
        vals, idx = smallest_k(approx, k + 1)
        tol = _SEPARATION_EPS * torch.finfo(approx.dtype).eps
        unsure = (vals[..., k] - vals[..., k - 1]) <= tol * vals[..., k]  # (N, Q)
        vals, idx = vals[..., :k].contiguous(), idx[..., :k].contiguous()
        if bool(unsure.any()):
            rows = unsure.nonzero()  # (R, 2): (sample, query)
            for s in rows[:, 0].unique().tolist():
                qs = rows[rows[:, 0] == s, 1]
                exact = min_waypoint_distance(waypoints[s:s + 1, qs], points[s:s + 1])  # (1, R_s, P)
                v, i = smallest_k(exact, k)
                vals[s, qs], idx[s, qs] = v[0], i[0]
        return vals, idx
